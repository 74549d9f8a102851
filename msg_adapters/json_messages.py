"""JSON messages on ``std_msgs/String`` topics: ``converged/2``, ``person_model/2``, info.

Every message is a JSON object with ``"schema": "<name>/<version>"``. This module does the
wire part: the text is a ``str``/``bytes`` of at most the schema's size limit
(:data:`MAX_JSON_BYTES`, 1 MB; person models use the core's larger
:data:`ioc_worker.person_model.MAX_JSON_BYTES`), valid UTF-8 JSON without the non-standard
constants ``NaN``/``Infinity`` and without duplicate keys, a top-level object, the schema
string present and exactly the supported one (another version of the same name raises
:class:`~msg_adapters.errors.SchemaVersionError`). The content is checked by the record it
becomes (keys, JSON types, finite numbers, shapes): the cores' ``ConvergedMovement`` and
``PersonModel``, and :class:`PredictionInfo` here. Every failure raises a
:class:`~msg_adapters.errors.JsonMessageError` (the core's error chained), so a node catches
one class to log, count and drop; :func:`drop_reason` names the kind it counts under
(``oversized``, ``schema_version``, ``unknown_fields``, ``invalid_message``). Encoding
writes with ``allow_nan=False``; Python's float ``repr`` makes number round trips exact.

``converged/2`` (predictor -> IOC worker) is documented in :mod:`ioc_worker.converged`;
``converged/1`` (no arm side, no anthropometrics) is still read, by the rule given there.
``person_model/2`` is documented in :mod:`ioc_worker.person_model`; ``person_model/1`` is
still read (as a right arm).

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
from typing import Any

from std_msgs.msg import String

from ioc_worker.converged import CONVERGED_SCHEMA, CONVERGED_SCHEMAS, ConvergedMovement
from ioc_worker.errors import (
    ConvergedError, ConvergedUnknownKeysError, GprFitError, PersonModelError,
)
from ioc_worker.person_model import (
    check_person_model_dict, MAX_JSON_BYTES as PERSON_MODEL_MAX_JSON_BYTES, PersonModel,
    SCHEMA as PERSON_MODEL_SCHEMA, SCHEMAS as PERSON_MODEL_SCHEMAS,
)
from msg_adapters.errors import (
    JsonMessageError, JsonSizeError, MessageError, SchemaVersionError, UnknownKeysError,
)
from reach_common.json_checks import (
    check_keys, finite_number, finite_vector, identifier, json_type, load_json,
    non_negative_int, number_list, require, stamp_seconds,
)

MAX_JSON_BYTES = 1_000_000
PREDICTION_INFO_SCHEMA = 'prediction_info/1'
# Matched in full: ``$`` would let a trailing newline through.
_STATUS_PATTERN = re.compile(r'[a-z][a-z0-9_]{0,31}')
_INFO_KEYS = ('schema', 'person_id', 'movement_id', 'phase', 'target_probabilities',
              'model_version', 'status', 'stamp')
PROBABILITY_SUM_TOLERANCE = 1e-6
_E = JsonMessageError


# --------------------------------------------------------------------------- converged/1


def json_from_converged(movement: ConvergedMovement) -> str:
    """Encode a converged movement as ``converged/2`` JSON text (at most 1 MB).

    A movement without an arm (``side`` None) is written as ``converged/1``.
    """
    if not isinstance(movement, ConvergedMovement):
        raise JsonMessageError(
            f'expected a ConvergedMovement, got {type(movement).__name__}')
    return _dump(movement.to_dict(), movement.schema, MAX_JSON_BYTES)


def converged_from_json(text: str | bytes) -> ConvergedMovement:
    """Decode ``converged/2`` (or ``converged/1``) JSON text and build the core's record.

    Raises
    ------
    JsonMessageError
        Size, JSON or schema version, or any :class:`ConvergedError` of the core (chained;
        unknown keys as :class:`UnknownKeysError`).
    """
    data = load_json(text, MAX_JSON_BYTES, _E, JsonSizeError)
    _check_schema(data, CONVERGED_SCHEMAS)
    try:
        return ConvergedMovement.from_dict(data)
    except ConvergedUnknownKeysError as exc:
        raise UnknownKeysError(f'invalid {CONVERGED_SCHEMA}: {exc}') from exc
    except ConvergedError as exc:
        raise JsonMessageError(f'invalid {CONVERGED_SCHEMA}: {exc}') from exc


def string_from_converged(movement: ConvergedMovement) -> String:
    """Build the ``converged`` topic's ``std_msgs/String``."""
    return String(data=json_from_converged(movement))


def converged_from_string(msg: String) -> ConvergedMovement:
    """Decode a ``converged`` topic's ``std_msgs/String``."""
    return converged_from_json(_string_data(msg))


# --------------------------------------------------------------------------- person_model/1


def person_model_dict_from_json(text: str | bytes) -> dict[str, Any]:
    """Decode ``person_model/2`` (or ``/1``) JSON and validate it with the core's checker.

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
    data = load_json(text, PERSON_MODEL_MAX_JSON_BYTES, _E, JsonSizeError)
    _check_schema(data, PERSON_MODEL_SCHEMAS)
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
    data = load_json(text, PERSON_MODEL_MAX_JSON_BYTES, _E, JsonSizeError)
    _check_schema(data, PERSON_MODEL_SCHEMAS)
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
        set_(self, 'person_id', identifier(self.person_id, 'person_id', _E))
        set_(self, 'movement_id', None if self.movement_id is None else
             non_negative_int(self.movement_id, 'movement_id', _E))
        phase = None if self.phase is None else finite_number(self.phase, 'phase', _E, 0.0)
        if phase is not None and phase > 1.0:
            raise JsonMessageError(f'expected phase in [0, 1] or null, got {phase!r}')
        set_(self, 'phase', phase)
        probs = tuple(finite_vector(self.target_probabilities, 'target_probabilities', None,
                                    _E).tolist())
        if any(not 0.0 <= p <= 1.0 for p in probs):
            raise JsonMessageError(
                f'expected target_probabilities in [0, 1], got {list(probs)}')
        if probs and abs(math.fsum(probs) - 1.0) > PROBABILITY_SUM_TOLERANCE:
            raise JsonMessageError(
                f'expected target_probabilities summing to 1 (+-{PROBABILITY_SUM_TOLERANCE:g})'
                f', got a sum of {math.fsum(probs)!r}')
        set_(self, 'target_probabilities', probs)
        set_(self, 'model_version', None if self.model_version is None else
             non_negative_int(self.model_version, 'model_version', _E))
        if not isinstance(self.status, str) or not _STATUS_PATTERN.fullmatch(self.status):
            raise JsonMessageError(
                f'expected status matching {_STATUS_PATTERN.pattern}, got {self.status!r}')
        set_(self, 'stamp_s', stamp_seconds(self.stamp_s, 'stamp', _E))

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
    _check_schema(data, (PREDICTION_INFO_SCHEMA,))
    check_keys(data, _INFO_KEYS, '', _E, UnknownKeysError)
    return PredictionInfo(
        person_id=require(data, 'person_id', str, '', _E),
        movement_id=require(data, 'movement_id', (int, type(None)), '', _E),
        phase=require(data, 'phase', (int, float, type(None)), '', _E),
        target_probabilities=number_list(require(data, 'target_probabilities', list, '', _E),
                                         'target_probabilities', _E),
        model_version=require(data, 'model_version', (int, type(None)), '', _E),
        status=require(data, 'status', str, '', _E),
        stamp_s=require(data, 'stamp', (int, float), '', _E),
    )


def json_from_prediction_info(info: PredictionInfo) -> str:
    """Encode prediction info as ``prediction_info/1`` JSON text."""
    if not isinstance(info, PredictionInfo):
        raise JsonMessageError(f'expected a PredictionInfo, got {type(info).__name__}')
    return _dump(info.to_dict(), PREDICTION_INFO_SCHEMA, MAX_JSON_BYTES)


def prediction_info_from_json(text: str | bytes) -> PredictionInfo:
    """Decode and validate ``prediction_info/1`` JSON text (for echo tools and tests)."""
    return check_prediction_info_dict(load_json(text, MAX_JSON_BYTES, _E, JsonSizeError))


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


def _string_data(msg: String) -> str:
    """Return the ``data`` of a ``std_msgs/String``."""
    if not isinstance(msg, String):
        raise JsonMessageError(f'expected a std_msgs/String, got {type(msg).__name__}')
    return msg.data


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


def _check_schema(data: Any, schemas: tuple[str, ...]) -> None:
    """Check a decoded message is an object with one of the supported schema strings."""
    schema = ' or '.join(repr(s) for s in schemas)
    if not isinstance(data, dict):
        raise JsonMessageError(f'expected a JSON object, got {json_type(data)}')
    if 'schema' not in data:
        raise JsonMessageError(f"expected key 'schema' ({schema}), got keys {sorted(data)}")
    found = data['schema']
    if found in schemas:
        return
    name = schemas[0].split('/')[0]
    if isinstance(found, str) and found.split('/')[0] == name:
        raise SchemaVersionError(
            f'unsupported schema version {found!r}: this code reads {schema} only')
    raise JsonMessageError(f'expected schema {schema}, got {found!r}')
