"""JSON messages on ``std_msgs/String`` topics: ``converged/1``, ``person_model/1``, info.

Every message is a JSON object with ``"schema": "<name>/<version>"``. Decoding checks, in
this order: the text is a ``str``/``bytes`` of at most the schema's size limit
(:data:`MAX_JSON_BYTES`, 1 MB; person models use the core's larger
:data:`ioc_worker.person_model.MAX_JSON_BYTES`), valid UTF-8 JSON without the non-standard
constants ``NaN``/``Infinity`` and without duplicate keys, a top-level object, the schema
string present and exactly the supported one (another version of the same name raises
:class:`~msg_adapters.errors.SchemaVersionError`), exactly the documented keys (a new key
means a new version) with their JSON types, finite numbers (``1e999`` parses to Inf and is
refused), consistent lengths and strictly increasing sample times. Every failure raises a
:class:`~msg_adapters.errors.JsonMessageError` (a
:class:`~msg_adapters.errors.MessageError`), so a node catches one class to log, count and
drop; :func:`drop_reason` names the kind it counts under (``oversized``,
``schema_version``, ``unknown_fields``, ``invalid_message``). Encoding validates the same
way and writes with ``allow_nan=False``; Python's float ``repr`` makes number round trips
exact.

``converged/1`` (predictor -> IOC worker)::

    {"schema": "converged/1", "person_id": "p01", "target_id": 2,
     "q_start": [q1, q2, q3], "q_end": [q1, q2, q3],          # rad, arm model
     "duration_s": 1.02,
     "samples": {"t": [...],                                   # s from onset, increasing
                 "shoulder": [[x, y, z], ...], "elbow": [...], "wrist": [...]},  # m, world
     "n_observations": 57, "kl_last": 0.003, "stamp": 1700000000.25}   # stamp: s

``prediction_info/1`` (``prediction/info``)::

    {"schema": "prediction_info/1", "person_id": "p01", "movement_id": 4 | null,
     "phase": 0.42 | null, "target_probabilities": [0.1, 0.9],   # by target index
     "model_version": 3 | null, "status": "predicting", "stamp": 1700000000.25}
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
import re
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from std_msgs.msg import String

from ioc_worker.errors import GprFitError, PersonModelError
from ioc_worker.person_model import (
    check_person_model_dict, MAX_JSON_BYTES as PERSON_MODEL_MAX_JSON_BYTES, PersonModel,
)
from msg_adapters.errors import (
    JsonMessageError, JsonSizeError, MessageError, SchemaVersionError, UnknownKeysError,
)

MAX_JSON_BYTES = 1_000_000
CONVERGED_SCHEMA = 'converged/1'
PERSON_MODEL_SCHEMA = 'person_model/1'
PREDICTION_INFO_SCHEMA = 'prediction_info/1'
_ID_PATTERN = re.compile(r'^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$')
_STATUS_PATTERN = re.compile(r'^[a-z][a-z0-9_]{0,31}$')
_CONVERGED_KEYS = ('schema', 'person_id', 'target_id', 'q_start', 'q_end', 'duration_s',
                   'samples', 'n_observations', 'kl_last', 'stamp')
_SAMPLE_KEYS = ('t', 'shoulder', 'elbow', 'wrist')
_INFO_KEYS = ('schema', 'person_id', 'movement_id', 'phase', 'target_probabilities',
              'model_version', 'status', 'stamp')
PROBABILITY_SUM_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- converged/1


@dataclass(frozen=True, eq=False)
class ConvergedMovement:
    """A converged ProMP mean of one movement (``converged/1``), validated on creation.

    Attributes
    ----------
    person_id : str
        1-64 characters ``[A-Za-z0-9_.-]``, not starting with a dot or dash.
    target_id : int
        Target index, >= 0.
    q_start_rad, q_end_rad : numpy.ndarray, shape (3,)
        Start and end postures of the arm model, rad.
    duration_s : float
        Movement duration, s, > 0.
    t_s : numpy.ndarray, shape (n,)
        Sample times from the onset, s, strictly increasing, n >= 2.
    shoulder_m, elbow_m, wrist_m : numpy.ndarray, shape (n, 3)
        Converged mean positions, world frame, m.
    n_observations : int
        Observations the ProMP was conditioned on, >= 0.
    kl_last : float
        Last KL divergence between successive posteriors, >= 0.
    stamp_s : float
        Time of convergence, s, >= 0.
    """

    person_id: str
    target_id: int
    q_start_rad: NDArray[np.float64]
    q_end_rad: NDArray[np.float64]
    duration_s: float
    t_s: NDArray[np.float64]
    shoulder_m: NDArray[np.float64]
    elbow_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]
    n_observations: int
    kl_last: float
    stamp_s: float

    def __post_init__(self) -> None:
        """Validate every field; store arrays as read-only float64 copies."""
        set_ = object.__setattr__
        set_(self, 'person_id', check_identifier(self.person_id, 'person_id'))
        set_(self, 'target_id', _non_negative_int(self.target_id, 'target_id'))
        set_(self, 'q_start_rad', _vector(self.q_start_rad, 'q_start', 3))
        set_(self, 'q_end_rad', _vector(self.q_end_rad, 'q_end', 3))
        set_(self, 'duration_s', _positive(self.duration_s, 'duration_s'))
        t = _vector(self.t_s, 'samples.t', None)
        if t.shape[0] < 2:
            raise JsonMessageError(f'expected at least 2 samples in samples.t, got {t.shape[0]}')
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            k = int(np.flatnonzero(steps <= 0.0)[0])
            raise JsonMessageError(
                f'expected strictly increasing samples.t, got {t[k]!r} then {t[k + 1]!r} at '
                f'samples {k} and {k + 1}')
        set_(self, 't_s', t)
        for name in ('shoulder', 'elbow', 'wrist'):
            rows = _matrix(getattr(self, f'{name}_m'), f'samples.{name}', t.shape[0])
            set_(self, f'{name}_m', rows)
        set_(self, 'n_observations', _non_negative_int(self.n_observations, 'n_observations'))
        set_(self, 'kl_last', _non_negative(self.kl_last, 'kl_last'))
        set_(self, 'stamp_s', _non_negative(self.stamp_s, 'stamp'))

    def to_dict(self) -> dict[str, Any]:
        """Return the ``converged/1`` message as plain JSON data."""
        return {
            'schema': CONVERGED_SCHEMA, 'person_id': self.person_id,
            'target_id': self.target_id, 'q_start': self.q_start_rad.tolist(),
            'q_end': self.q_end_rad.tolist(), 'duration_s': self.duration_s,
            'samples': {'t': self.t_s.tolist(), 'shoulder': self.shoulder_m.tolist(),
                        'elbow': self.elbow_m.tolist(), 'wrist': self.wrist_m.tolist()},
            'n_observations': self.n_observations, 'kl_last': self.kl_last,
            'stamp': self.stamp_s,
        }


def converged_movement_from_mean(person_id: str, target_id: int, q_start_rad: ArrayLike,
                                 q_end_rad: ArrayLike, t_s: ArrayLike, mean_m: ArrayLike,
                                 n_observations: int, kl_last: float, stamp_s: float,
                                 duration_s: float | None = None) -> ConvergedMovement:
    """Build a ``converged/1`` movement from a ProMP mean of shoulder, elbow and wrist.

    Parameters
    ----------
    person_id : str
        Person id.
    target_id : int
        Target index.
    q_start_rad, q_end_rad : array_like, shape (3,)
        Start and end postures of the arm model, rad.
    t_s : array_like, shape (n,)
        Sample times from the onset, s, strictly increasing.
    mean_m : array_like, shape (n, 3, 3) or (n, 9)
        Converged mean, world frame, m: points in the order shoulder, elbow, wrist (the
        second form is a ProMP rollout of the three stacked points).
    n_observations : int
        Observations the ProMP was conditioned on.
    kl_last : float
        Last KL divergence between successive posteriors.
    stamp_s : float
        Time of convergence, s.
    duration_s : float or None
        Movement duration, s; None is ``t_s[-1] - t_s[0]``.
    """
    mean = np.asarray(mean_m, dtype=np.float64) if _numeric(mean_m) else None
    if mean is not None and mean.ndim == 2 and mean.shape[1] == 9:
        mean = mean.reshape(-1, 3, 3)
    if mean is None or mean.ndim != 3 or mean.shape[1:] != (3, 3):
        shape = np.shape(mean_m) if mean is not None else type(mean_m).__name__
        raise JsonMessageError(f'expected mean_m of shape (n, 3, 3) or (n, 9), got {shape}')
    t = _vector(t_s, 'samples.t', None)
    if duration_s is None and t.shape[0]:
        duration_s = float(t[-1] - t[0])
    return ConvergedMovement(
        person_id=person_id, target_id=target_id, q_start_rad=q_start_rad,
        q_end_rad=q_end_rad, duration_s=duration_s, t_s=t, shoulder_m=mean[:, 0],
        elbow_m=mean[:, 1], wrist_m=mean[:, 2], n_observations=n_observations,
        kl_last=kl_last, stamp_s=stamp_s)


def check_converged_dict(data: Any) -> ConvergedMovement:
    """Validate decoded ``converged/1`` JSON data and build the movement.

    Raises
    ------
    JsonMessageError
        On a wrong schema, missing or unknown keys, wrong JSON types, non-finite numbers,
        inconsistent lengths or sample times not strictly increasing.
    """
    _check_schema(data, CONVERGED_SCHEMA)
    _check_keys(data, _CONVERGED_KEYS, '')
    samples = _require(data, 'samples', dict, '')
    _check_keys(samples, _SAMPLE_KEYS, 'samples.')
    return ConvergedMovement(
        person_id=_require(data, 'person_id', str, ''),
        target_id=_require(data, 'target_id', int, ''),
        q_start_rad=_number_list(_require(data, 'q_start', list, ''), 'q_start'),
        q_end_rad=_number_list(_require(data, 'q_end', list, ''), 'q_end'),
        duration_s=_require(data, 'duration_s', (int, float), ''),
        t_s=_number_list(_require(samples, 't', list, 'samples.'), 'samples.t'),
        shoulder_m=_rows(_require(samples, 'shoulder', list, 'samples.'), 'samples.shoulder'),
        elbow_m=_rows(_require(samples, 'elbow', list, 'samples.'), 'samples.elbow'),
        wrist_m=_rows(_require(samples, 'wrist', list, 'samples.'), 'samples.wrist'),
        n_observations=_require(data, 'n_observations', int, ''),
        kl_last=_require(data, 'kl_last', (int, float), ''),
        stamp_s=_require(data, 'stamp', (int, float), ''),
    )


def json_from_converged(movement: ConvergedMovement) -> str:
    """Encode a converged movement as ``converged/1`` JSON text (at most 1 MB)."""
    if not isinstance(movement, ConvergedMovement):
        raise JsonMessageError(
            f'expected a ConvergedMovement, got {type(movement).__name__}')
    return _dump(movement.to_dict(), CONVERGED_SCHEMA, MAX_JSON_BYTES)


def converged_from_json(text: str | bytes) -> ConvergedMovement:
    """Decode and validate ``converged/1`` JSON text (see the module docstring)."""
    return check_converged_dict(_load(text, MAX_JSON_BYTES))


def string_from_converged(movement: ConvergedMovement) -> String:
    """Build the ``converged`` topic's ``std_msgs/String``."""
    return String(data=json_from_converged(movement))


def converged_from_string(msg: String) -> ConvergedMovement:
    """Decode a ``converged`` topic's ``std_msgs/String``."""
    return converged_from_json(_string_data(msg))


# --------------------------------------------------------------------------- person_model/1


def person_model_dict_from_json(text: str | bytes) -> dict[str, Any]:
    """Decode ``person_model/1`` JSON and validate it with the core's checker.

    Cheap enough to compare ``version`` before rebuilding the GPR with
    :func:`person_model_from_json`.

    Returns
    -------
    dict
        The normalised content of :func:`ioc_worker.person_model.check_person_model_dict`
        (``person_id``, ``version``, ``stamp``, arrays, ...).

    Raises
    ------
    JsonMessageError
        Size, JSON, schema version or any :class:`PersonModelError` of the core (chained).
    """
    data = _load(text, PERSON_MODEL_MAX_JSON_BYTES)
    _check_schema(data, PERSON_MODEL_SCHEMA)
    try:
        return check_person_model_dict(data)
    except PersonModelError as exc:
        raise JsonMessageError(f'invalid {PERSON_MODEL_SCHEMA}: {exc}') from exc


def person_model_from_json(text: str | bytes) -> PersonModel:
    """Decode ``person_model/1`` JSON and rebuild the person model (core's ``from_dict``).

    Raises
    ------
    JsonMessageError
        As :func:`person_model_dict_from_json`, and when the GPR cannot be rebuilt
        (:class:`GprFitError`, chained).
    """
    data = _load(text, PERSON_MODEL_MAX_JSON_BYTES)
    _check_schema(data, PERSON_MODEL_SCHEMA)
    try:
        return PersonModel.from_dict(data)
    except (PersonModelError, GprFitError) as exc:
        raise JsonMessageError(f'invalid {PERSON_MODEL_SCHEMA}: {exc}') from exc


def json_from_person_model(model: PersonModel) -> str:
    """Encode a person model as ``person_model/1`` JSON text (the core's ``to_json``)."""
    if not isinstance(model, PersonModel):
        raise JsonMessageError(f'expected a PersonModel, got {type(model).__name__}')
    text = model.to_json()
    size = len(text.encode('utf-8'))
    if size > PERSON_MODEL_MAX_JSON_BYTES:
        raise JsonMessageError(
            f'expected a {PERSON_MODEL_SCHEMA} of at most {PERSON_MODEL_MAX_JSON_BYTES} bytes, '
            f'got {size}')
    return text


def string_from_person_model(model: PersonModel) -> String:
    """Build the ``models`` topic's ``std_msgs/String``."""
    return String(data=json_from_person_model(model))


def person_model_from_string(msg: String) -> PersonModel:
    """Decode a ``models`` topic's ``std_msgs/String`` into a person model."""
    return person_model_from_json(_string_data(msg))


# --------------------------------------------------------------------------- prediction/info


@dataclass(frozen=True)
class PredictionInfo:
    """Summary of the current prediction of one person (``prediction_info/1``).

    Attributes
    ----------
    person_id : str
        Person (same pattern as ``converged/1``).
    movement_id : int or None
        Running movement number, >= 0; None between movements.
    phase : float or None
        Estimated phase in [0, 1]; None when not predicting.
    target_probabilities : tuple of float
        Posterior probability per target index, each in [0, 1], summing to 1 (+-1e-6);
        empty when there are no targets.
    model_version : int or None
        Version of the person model in use; None for the population model.
    status : str
        Short lower-case word, e.g. ``'idle'``, ``'predicting'``, ``'converged'``
        (``[a-z][a-z0-9_]{0,31}``).
    stamp_s : float
        Time of the newest observation used, s.
    """

    person_id: str
    movement_id: int | None
    phase: float | None
    target_probabilities: tuple[float, ...]
    model_version: int | None
    status: str
    stamp_s: float

    def __post_init__(self) -> None:
        """Validate every field; store numbers as plain Python types."""
        set_ = object.__setattr__
        set_(self, 'person_id', check_identifier(self.person_id, 'person_id'))
        set_(self, 'movement_id', _optional(_non_negative_int, self.movement_id,
                                            'movement_id'))
        phase = _optional(_non_negative, self.phase, 'phase')
        if phase is not None and phase > 1.0:
            raise JsonMessageError(f'expected phase in [0, 1] or null, got {phase!r}')
        set_(self, 'phase', phase)
        probs = tuple(_vector(self.target_probabilities, 'target_probabilities', None).tolist())
        if any(not 0.0 <= p <= 1.0 for p in probs):
            raise JsonMessageError(
                f'expected target_probabilities in [0, 1], got {list(probs)}')
        if probs and abs(math.fsum(probs) - 1.0) > PROBABILITY_SUM_TOLERANCE:
            raise JsonMessageError(
                f'expected target_probabilities summing to 1 (+-{PROBABILITY_SUM_TOLERANCE:g})'
                f', got a sum of {math.fsum(probs)!r}')
        set_(self, 'target_probabilities', probs)
        set_(self, 'model_version', _optional(_non_negative_int, self.model_version,
                                              'model_version'))
        if not isinstance(self.status, str) or not _STATUS_PATTERN.match(self.status):
            raise JsonMessageError(
                f'expected status matching {_STATUS_PATTERN.pattern}, got {self.status!r}')
        set_(self, 'stamp_s', _non_negative(self.stamp_s, 'stamp'))

    def to_dict(self) -> dict[str, Any]:
        """Return the ``prediction_info/1`` message as plain JSON data."""
        return {
            'schema': PREDICTION_INFO_SCHEMA, 'person_id': self.person_id,
            'movement_id': self.movement_id, 'phase': self.phase,
            'target_probabilities': list(self.target_probabilities),
            'model_version': self.model_version, 'status': self.status,
            'stamp': self.stamp_s,
        }


def check_prediction_info_dict(data: Any) -> PredictionInfo:
    """Validate decoded ``prediction_info/1`` JSON data and build the info."""
    _check_schema(data, PREDICTION_INFO_SCHEMA)
    _check_keys(data, _INFO_KEYS, '')
    return PredictionInfo(
        person_id=_require(data, 'person_id', str, ''),
        movement_id=_require(data, 'movement_id', (int, type(None)), ''),
        phase=_require(data, 'phase', (int, float, type(None)), ''),
        target_probabilities=_number_list(_require(data, 'target_probabilities', list, ''),
                                          'target_probabilities'),
        model_version=_require(data, 'model_version', (int, type(None)), ''),
        status=_require(data, 'status', str, ''),
        stamp_s=_require(data, 'stamp', (int, float), ''),
    )


def json_from_prediction_info(info: PredictionInfo) -> str:
    """Encode prediction info as ``prediction_info/1`` JSON text."""
    if not isinstance(info, PredictionInfo):
        raise JsonMessageError(f'expected a PredictionInfo, got {type(info).__name__}')
    return _dump(info.to_dict(), PREDICTION_INFO_SCHEMA, MAX_JSON_BYTES)


def prediction_info_from_json(text: str | bytes) -> PredictionInfo:
    """Decode and validate ``prediction_info/1`` JSON text (for echo tools and tests)."""
    return check_prediction_info_dict(_load(text, MAX_JSON_BYTES))


def string_from_prediction_info(info: PredictionInfo) -> String:
    """Build the ``prediction/info`` topic's ``std_msgs/String``."""
    return String(data=json_from_prediction_info(info))


def prediction_info_from_string(msg: String) -> PredictionInfo:
    """Decode a ``prediction/info`` topic's ``std_msgs/String``."""
    return prediction_info_from_json(_string_data(msg))


# --------------------------------------------------------------------------- shared checks


def drop_reason(error: MessageError) -> str:
    """Return the short reason a node counts a refused JSON message under.

    ``'oversized'`` (:class:`JsonSizeError`), ``'schema_version'``
    (:class:`SchemaVersionError`: another version of the schema, e.g. an older
    ``converged/0``), ``'unknown_fields'`` (:class:`UnknownKeysError`), else
    ``'invalid_message'`` (malformed JSON, wrong types, non-finite numbers, ...).
    """
    if isinstance(error, JsonSizeError):
        return 'oversized'
    if isinstance(error, SchemaVersionError):
        return 'schema_version'
    if isinstance(error, UnknownKeysError):
        return 'unknown_fields'
    return 'invalid_message'


def check_identifier(value: Any, name: str) -> str:
    """Validate an id string: 1-64 characters ``[A-Za-z0-9_.-]``, no leading dot or dash."""
    if not isinstance(value, str) or not _ID_PATTERN.match(value):
        raise JsonMessageError(
            f'expected {name} of 1-64 characters [A-Za-z0-9_.-] not starting with a dot or '
            f'dash, got {value!r}')
    return value


def _string_data(msg: String) -> str:
    """Return the ``data`` of a ``std_msgs/String``."""
    if not isinstance(msg, String):
        raise JsonMessageError(f'expected a std_msgs/String, got {type(msg).__name__}')
    return msg.data


def _reject_constant(name: str) -> None:
    """Refuse the non-standard JSON constants NaN, Infinity and -Infinity."""
    raise JsonMessageError(f'expected finite numbers, got the JSON constant {name}')


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """Build a JSON object, refusing duplicate keys."""
    data: dict[str, Any] = {}
    for key, value in pairs:
        if key in data:
            raise JsonMessageError(f'expected unique keys in every JSON object, got {key!r} '
                                   'twice')
        data[key] = value
    return data


def _load(text: str | bytes, max_bytes: int) -> Any:
    """Parse UTF-8 JSON text of at most ``max_bytes`` bytes, strictly."""
    if isinstance(text, (bytes, bytearray)):
        if len(text) > max_bytes:
            raise JsonSizeError(
                f'expected a JSON message of at most {max_bytes} bytes, got {len(text)}')
        try:
            text = bytes(text).decode('utf-8')
        except UnicodeDecodeError as exc:
            raise JsonMessageError(f'expected UTF-8 JSON text, got: {exc}') from exc
    elif not isinstance(text, str):
        raise JsonMessageError(f'expected JSON text (str or bytes), got {type(text).__name__}')
    # Every character is at least one UTF-8 byte: long strings fail without encoding them.
    size = len(text) if len(text) > max_bytes else len(text.encode('utf-8', 'surrogatepass'))
    if size > max_bytes:
        raise JsonSizeError(f'expected a JSON message of at most {max_bytes} bytes, got '
                            f'{size}')
    try:
        return json.loads(text, parse_constant=_reject_constant,
                          object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise JsonMessageError(f'expected valid JSON, got: {exc}') from exc
    except RecursionError:
        raise JsonMessageError('expected JSON of a sane nesting depth, got one too deep'
                               ) from None


def _dump(data: dict[str, Any], schema: str, max_bytes: int) -> str:
    """Serialise validated data compactly; refuse NaN and messages over ``max_bytes``."""
    try:
        text = json.dumps(data, allow_nan=False, separators=(',', ':'))
    except ValueError as exc:
        raise JsonMessageError(f'expected finite numbers in {schema}, got: {exc}') from exc
    size = len(text.encode('utf-8'))
    if size > max_bytes:
        raise JsonMessageError(f'expected a {schema} message of at most {max_bytes} bytes, '
                               f'got {size} (fewer samples?)')
    return text


def _check_schema(data: Any, schema: str) -> None:
    """Check a decoded message is an object with exactly the supported schema string."""
    if not isinstance(data, dict):
        raise JsonMessageError(f'expected a JSON object, got {_json_type(data)}')
    if 'schema' not in data:
        raise JsonMessageError(f"expected key 'schema' ({schema!r}), got keys {sorted(data)}")
    found = data['schema']
    if found == schema:
        return
    name = schema.split('/')[0]
    if isinstance(found, str) and found.split('/')[0] == name:
        raise SchemaVersionError(
            f'unsupported schema version {found!r}: this code reads {schema!r} only')
    raise JsonMessageError(f'expected schema {schema!r}, got {found!r}')


def _check_keys(data: Mapping[str, Any], keys: Sequence[str], where: str) -> None:
    """Check an object has exactly ``keys``: name the missing and the unknown ones."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise JsonMessageError(f'missing key(s) {[where + k for k in missing]}')
    unknown = sorted(set(data) - set(keys))
    if unknown:
        raise UnknownKeysError(
            f'unknown key(s) {[where + k for k in unknown]}; expected only {list(keys)}')


def _json_type(value: Any) -> str:
    """Name the JSON type of a decoded value."""
    if value is None:
        return 'null'
    if isinstance(value, bool):
        return 'boolean'
    if isinstance(value, (int, float)):
        return 'number'
    return {str: 'string', list: 'array', dict: 'object'}.get(type(value), type(value).__name__)


def _type_names(kind: type | tuple[type, ...]) -> str:
    """Name the JSON types of a Python type or tuple of types."""
    names = {str: 'string', int: 'integer', float: 'number', list: 'array', dict: 'object',
             type(None): 'null'}
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if int in kinds and float in kinds:
        kinds = tuple(k for k in kinds if k is not int)
    return ' or '.join(names[k] for k in kinds)


def _require(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...],
             where: str) -> Any:
    """Return ``data[key]`` if it has the JSON type ``kind`` (bool is never a number)."""
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise JsonMessageError(
            f'expected {where}{key} of JSON type {_type_names(kind)}, got {_json_type(value)}')
    return value


def _is_number(value: Any) -> bool:
    """Return True for JSON numbers (int or float, not bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number_list(values: list[Any], name: str) -> list[float]:
    """Check every element of a JSON array is a number; return the array."""
    for i, value in enumerate(values):
        if not _is_number(value):
            raise JsonMessageError(
                f'expected {name}[{i}] of JSON type number, got {_json_type(value)}')
    return values


def _rows(values: list[Any], name: str) -> list[list[float]]:
    """Check a JSON array of arrays of three numbers; return it."""
    for i, row in enumerate(values):
        if not isinstance(row, list) or len(row) != 3:
            shown = f'an array of {len(row)}' if isinstance(row, list) else _json_type(row)
            raise JsonMessageError(f'expected {name}[{i}] as an array of 3 numbers, got '
                                   f'{shown}')
        _number_list(row, f'{name}[{i}]')
    return values


def _vector(value: ArrayLike, name: str, length: int | None) -> NDArray[np.float64]:
    """Return a finite float64 vector (of ``length`` if given), read-only."""
    arr = np.array(value, dtype=np.float64) if _numeric(value) else None
    if arr is None or arr.ndim != 1 or (length is not None and arr.shape[0] != length):
        shape = np.shape(value) if arr is not None else type(value).__name__
        raise JsonMessageError(f'expected {name} as {length or "n"} finite numbers, got '
                               f'{shape}')
    _finite(arr, name)
    arr.setflags(write=False)
    return arr


def _matrix(value: ArrayLike, name: str, n_rows: int) -> NDArray[np.float64]:
    """Return a finite float64 (n_rows, 3) array, read-only."""
    arr = np.array(value, dtype=np.float64) if _numeric(value) else None
    if arr is None or arr.shape != (n_rows, 3):
        shape = np.shape(value) if arr is not None else type(value).__name__
        raise JsonMessageError(
            f'expected {name} of shape ({n_rows}, 3) (one row per sample time), got {shape}')
    _finite(arr, name)
    arr.setflags(write=False)
    return arr


def _numeric(value: Any) -> bool:
    """Return True if ``value`` converts to a numeric (not bool or string) array."""
    try:
        kind = np.asarray(value).dtype.kind
    except (ValueError, TypeError):
        return False
    return kind in 'iuf'


def _finite(arr: NDArray[np.float64], name: str) -> None:
    """Raise if ``arr`` holds NaN or Inf (e.g. ``1e999`` in the JSON)."""
    if not np.all(np.isfinite(arr)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise JsonMessageError(f'expected finite {name}, got {arr[index]} at index {index}')


def _scalar(value: Any, name: str) -> float:
    """Return a finite real number as float."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise JsonMessageError(f'expected {name} as a number, got {type(value).__name__}')
    number = float(value)
    if not math.isfinite(number):
        raise JsonMessageError(f'expected finite {name}, got {number!r}')
    return number


def _non_negative(value: Any, name: str) -> float:
    """Return a finite number >= 0 as float."""
    number = _scalar(value, name)
    if number < 0.0:
        raise JsonMessageError(f'expected {name} >= 0, got {number!r}')
    return number


def _positive(value: Any, name: str) -> float:
    """Return a finite number > 0 as float."""
    number = _scalar(value, name)
    if number <= 0.0:
        raise JsonMessageError(f'expected {name} > 0, got {number!r}')
    return number


def _non_negative_int(value: Any, name: str) -> int:
    """Return an integer >= 0 as int (bool refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise JsonMessageError(f'expected {name} as an integer, got {type(value).__name__}')
    if value < 0:
        raise JsonMessageError(f'expected {name} >= 0, got {value}')
    return int(value)


def _optional(check: Callable[[Any, str], Any], value: Any, name: str) -> Any:
    """Apply ``check`` unless ``value`` is None."""
    return None if value is None else check(value, name)
