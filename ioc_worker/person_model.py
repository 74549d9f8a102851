"""A person's weight model of one arm and its ``person_model/2`` record (eq. 9, Sec. 4.3.3).

:class:`PersonModel` is what the IOC worker learns and the predictors use: a person id, the
arm side, a version (monotonic per person and arm), the GPR
(:class:`~ioc_worker.gpr.PersonGpr` on top of the population's
:class:`~ioc_worker.gpr.WeightGpr`) and the anthropometrics of the arm model the IOC used.
Models are kept per person and arm (:func:`model_key`): a left arm's reaches, mirrored into
the right-arm model, are another person's data as far as the GPR goes. The JSON form
``person_model/2`` (``architecture.md``) holds the personal training data, the kernel
hyperparameters, the embedded population data, the arm and a stamp::

    {"schema": "person_model/2", "person_id": "p01", "side": "L", "version": 3,
     "stamp": 12.5, "arm": {"height_m": 1.8, "mass_kg": 100.0, "sex": "M",
                            "upper_arm_m": 0.31, "forearm_m": 0.29},
     "gpr": {...}}

``person_model/1`` (no ``side``; ``arm`` holds only the two lengths) is still read, as the
right arm (the worker's default side then) of de Leva's 1.75 m, 75 kg man with the stored
lengths. Loading rebuilds the exact same predictor from the stored hyperparameters without
re-optimising them. The store of these records is :mod:`ioc_worker.model_store`.
"""

from __future__ import annotations

from functools import partial
import json
from typing import Any, Mapping

import numpy as np

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.arm_model import check_side
from ioc_worker.errors import ArmModelError, PersonModelError
from ioc_worker.gpr import (
    check_kernel_params, check_weights, COST_NAMES, MAX_TRAINING_POINTS, N_COSTS, N_INPUTS,
    PERSON_KERNEL_KEYS, PersonGpr, POPULATION_KERNEL_KEYS, posture_inputs, WeightGpr,
)
from reach_common.json_checks import (
    finite_matrix, finite_number, finite_vector, identifier, load_json, non_negative_int,
    number_rows, require, stamp_seconds,
)

SCHEMA = 'person_model/2'
SCHEMA_V1 = 'person_model/1'
SCHEMAS = (SCHEMA, SCHEMA_V1)
MAX_JSON_BYTES = 5_000_000
_E = PersonModelError


# The JSON checks, raising PersonModelError.
_require = partial(require, error=_E)
_number = partial(finite_number, error=_E)
_vector = partial(finite_vector, error=_E)


def model_key(person_id: str, side: str) -> str:
    """Return the key of a person's arm model, ``<person_id>.<side>`` (e.g. ``p01.L``).

    It names the stored file; the side is always the last two characters, so the key is
    unambiguous whatever dots the person id holds.
    """
    return f'{person_id}.{check_side(side)}'


def check_person_model_dict(data: Any) -> dict[str, Any]:
    """Validate a decoded ``person_model/2`` (or ``/1``) message; return the content.

    Checks the schema string, required keys and their types, finite numbers, consistent
    shapes, outputs on the simplex and the training-set size limit.

    Parameters
    ----------
    data : Any
        The decoded JSON.

    Returns
    -------
    dict
        ``person_id`` (str), ``side`` ('R' or 'L'), ``key`` (:func:`model_key`),
        ``version`` (int), ``stamp`` (float), ``anthropometry`` (Anthropometry),
        ``upper_arm_m``, ``forearm_m`` (float), ``inputs_rad`` (n, 6), ``outputs`` (n, 5),
        ``kernel``, ``weight_floor``, ``input_offset_rad`` (6,), ``input_scale_rad`` (6,) and
        ``population`` (``prior_weights`` (5,), ``inputs_rad``, ``outputs``, ``kernel``).

    Raises
    ------
    PersonModelError
        Stating what was expected and what was found.
    """
    if not isinstance(data, Mapping):
        raise PersonModelError(f'expected a JSON object, got {type(data).__name__}')
    schema = data.get('schema')
    if schema not in SCHEMAS:
        if isinstance(schema, str) and schema.startswith('person_model/'):
            raise PersonModelError(f'unsupported schema version {schema!r}: this code reads '
                                   f'{SCHEMA!r} and {SCHEMA_V1!r} only')
        raise PersonModelError(f'expected schema {SCHEMA!r}, got {schema!r}')
    v2 = schema == SCHEMA
    person_id = identifier(_require(data, 'person_id', str, ''), 'person_id', _E)
    version = non_negative_int(_require(data, 'version', int, ''), 'version', _E)
    stamp = stamp_seconds(_require(data, 'stamp', (int, float), ''), 'stamp', _E)
    out: dict[str, Any] = {'person_id': person_id, 'version': version, 'stamp': stamp}
    arm = _require(data, 'arm', dict, '')
    for key in ('upper_arm_m', 'forearm_m'):
        value = _number(_require(arm, key, (int, float), 'arm.'), f'arm.{key}')
        if not 0.0 < value < 2.0:
            raise PersonModelError(f'expected arm.{key} in (0, 2) m, got {value}')
        out[key] = value
    if v2:
        try:
            out['side'] = check_side(_require(data, 'side', str, ''))
        except ArmModelError as exc:
            raise PersonModelError(f'invalid side: {exc}') from exc
        out['anthropometry'] = Anthropometry.from_dict(arm, 'arm', _E)
    else:
        out['side'] = 'R'
        out['anthropometry'] = _default_anthropometry(out['upper_arm_m'], out['forearm_m'])
    out['key'] = model_key(person_id, out['side'])
    gpr = _require(data, 'gpr', dict, '')
    names = _require(gpr, 'cost_names', list, 'gpr.')
    if tuple(names) != COST_NAMES:
        raise PersonModelError(f'expected gpr.cost_names {list(COST_NAMES)}, got {names}')
    out['weight_floor'] = _number(_require(gpr, 'weight_floor', (int, float), 'gpr.'),
                                  'gpr.weight_floor')
    if not 0.0 < out['weight_floor'] < 1.0 / N_COSTS:
        raise PersonModelError(
            f'expected gpr.weight_floor in (0, {1.0 / N_COSTS}), got {out["weight_floor"]}')
    for key in ('input_offset_rad', 'input_scale_rad'):
        out[key] = _vector(_require(gpr, key, list, 'gpr.'), f'gpr.{key}', N_INPUTS)
    if np.any(out['input_scale_rad'] <= 0.0):
        raise PersonModelError(f'expected gpr.input_scale_rad > 0, got '
                               f'{out["input_scale_rad"].tolist()}')
    out['inputs_rad'], out['outputs'] = _check_data_block(gpr, 'gpr.')
    out['kernel'] = check_kernel_params(_require(gpr, 'kernel', dict, 'gpr.'),
                                        PERSON_KERNEL_KEYS, 'gpr.kernel')
    pop = _require(gpr, 'population', dict, 'gpr.')
    prior = _vector(_require(pop, 'prior_weights', list, 'gpr.population.'),
                    'gpr.population.prior_weights', N_COSTS)
    pop_x, pop_a = _check_data_block(pop, 'gpr.population.')
    out['population'] = {
        'prior_weights': _check_simplex(prior[None], 'gpr.population.prior_weights')[0],
        'inputs_rad': pop_x, 'outputs': pop_a,
        'kernel': check_kernel_params(_require(pop, 'kernel', dict, 'gpr.population.'),
                                      POPULATION_KERNEL_KEYS, 'gpr.population.kernel'),
    }
    return out


def _default_anthropometry(upper_arm_m: float, forearm_m: float) -> Anthropometry:
    """Return de Leva's 1.75 m, 75 kg man with these lengths (a record without a body)."""
    try:
        return Anthropometry.from_body(upper_arm_m=upper_arm_m, forearm_m=forearm_m)
    except ArmModelError as exc:
        raise PersonModelError(f'invalid arm lengths: {exc}') from exc


def _check_simplex(a: np.ndarray, where: str) -> np.ndarray:
    """Check rows of ``a`` are on the simplex, naming ``where`` in the error."""
    try:
        return check_weights(a)
    except PersonModelError as exc:
        raise PersonModelError(f'{where}: {exc}') from exc


def _training_matrix(block: Mapping[str, Any], key: str, where: str,
                     n_cols: int) -> np.ndarray:
    """Return ``block[key]``, rows of ``n_cols`` finite numbers, as an (n, n_cols) array."""
    rows = _require(block, key, list, where)
    if len(rows) > MAX_TRAINING_POINTS:
        raise _E(f'expected at most {MAX_TRAINING_POINTS} training points in {where}{key}, '
                 f'got {len(rows)}')
    name = f'{where}{key}'
    return finite_matrix(number_rows(rows, name, n_cols, _E), name, None, n_cols, _E)


def _check_data_block(block: Mapping[str, Any], where: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``inputs_rad`` (n, 6) and ``outputs`` (n, 5, on the simplex) of a block."""
    x = _training_matrix(block, 'inputs_rad', where, N_INPUTS)
    a = _training_matrix(block, 'outputs', where, N_COSTS)
    if x.shape[0] != a.shape[0]:
        raise PersonModelError(
            f'expected as many {where}inputs_rad as {where}outputs rows, got {x.shape[0]} '
            f'and {a.shape[0]}')
    return x, _check_simplex(a, f'{where}outputs')


class PersonModel:
    """A person's weight model of one arm and its stored record (``person_model/2``).

    Immutable by convention: :meth:`update` returns a new model with version + 1 and
    leaves this one untouched, so a predictor may keep using a model while the IOC worker
    builds its successor.

    Parameters
    ----------
    person_id : str
        1-64 characters ``[A-Za-z0-9_.-]``, not starting with a dot or dash (it names the
        stored file).
    version : int
        Monotonic per person; 0 is the model without personal data.
    gpr : PersonGpr
        Fitted person GPR (it holds the population model and the personal data).
    upper_arm_m, forearm_m : float
        Arm segment lengths, m.
    stamp : float
        Time of the last update, s.
    side : str
        ``'R'`` or ``'L'``: the arm whose reaches the model learned from.
    anthropometry : Anthropometry or None
        Body and lengths of the arm model the IOC used; None is de Leva's 1.75 m, 75 kg
        man with ``upper_arm_m`` and ``forearm_m``.
    """

    def __init__(self, person_id: str, version: int, gpr: PersonGpr, upper_arm_m: float,
                 forearm_m: float, stamp: float, side: str = 'R',
                 anthropometry: Anthropometry | None = None) -> None:
        """Store the fields (see the class docstring)."""
        self.person_id = person_id
        self.version = version
        self.gpr = gpr
        self.upper_arm_m = upper_arm_m
        self.forearm_m = forearm_m
        self.stamp = stamp
        self.side = side
        self.anthropometry = (_default_anthropometry(upper_arm_m, forearm_m)
                              if anthropometry is None else anthropometry)

    @property
    def key(self) -> str:
        """The model's key, ``<person_id>.<side>`` (:func:`model_key`)."""
        return model_key(self.person_id, self.side)

    @classmethod
    def new(cls, person_id: str, population: WeightGpr, upper_arm_m: float,
            forearm_m: float, stamp: float = 0.0, side: str = 'R',
            anthropometry: Anthropometry | None = None) -> PersonModel:
        """Start a person's arm at version 0 with no personal data (the population's)."""
        gpr = PersonGpr(population).fit(np.empty((0, N_INPUTS)), np.empty((0, N_COSTS)))
        model = cls(person_id, 0, gpr, float(upper_arm_m), float(forearm_m), float(stamp),
                    side, anthropometry)
        check_person_model_dict(model.to_dict())
        return model

    @property
    def population(self) -> WeightGpr:
        """The fitted population model this person's model builds on."""
        return self.gpr.population

    @property
    def inputs_rad(self) -> np.ndarray:
        """Personal training inputs ``[q_s, q_e]``, shape (n, 6), rad."""
        return self.gpr.x_train_rad_

    @property
    def outputs(self) -> np.ndarray:
        """Personal IOC weight vectors, shape (n, 5), on the simplex."""
        return self.gpr.alpha_train_

    def predict(self, q_start_rad: Any, q_end_rad: Any, return_cov: bool = False):
        """Predict alpha* for start/end postures (eq. 9); see :meth:`PersonGpr.predict`.

        Parameters
        ----------
        q_start_rad, q_end_rad : array_like, shape (3,) or (m, 3)
            Start and end joint angles, rad.
        return_cov : bool
            Also return the (m, 5, 5) delta-method covariance on the simplex.

        Returns
        -------
        numpy.ndarray, shape (m, 5), and with ``return_cov`` shape (m, 5, 5)
            Mean weights (rows on the simplex) and covariance.
        """
        return self.gpr.predict(posture_inputs(q_start_rad, q_end_rad), return_cov)

    def update(self, q_start_rad: Any, q_end_rad: Any, alpha: Any,
               stamp: float) -> PersonModel:
        """Add one IOC result and refit the person GP (Sec. 4.3.3).

        Parameters
        ----------
        q_start_rad, q_end_rad : array_like, shape (3,)
            Start and end postures of the reach, rad.
        alpha : array_like, shape (5,)
            Its IOC weight vector on the simplex.
        stamp : float
            Time of the update, s.

        Returns
        -------
        PersonModel
            A new model with version + 1; this one is unchanged.
        """
        x_new = posture_inputs(q_start_rad, q_end_rad)
        a_new = check_weights(np.atleast_2d(np.asarray(alpha, dtype=float)))
        if x_new.shape[0] != 1 or a_new.shape[0] != 1:
            raise PersonModelError(
                f'expected one IOC result (3,), (3,), (5,), got {x_new.shape[0]} postures '
                f'and {a_new.shape[0]} weight vectors')
        # The same settings from the prior kernel on; optimize=None: the usual rule (fit from
        # min_points_to_optimize results on), also for a loaded model whose stored kernel
        # was held fixed when it was rebuilt.
        settings = {**self.gpr.get_params(deep=False), 'kernel': None, 'optimize': None}
        gpr = PersonGpr(**settings).fit(np.vstack([self.inputs_rad, x_new]),
                                        np.vstack([self.outputs, a_new]))
        return PersonModel(self.person_id, self.version + 1, gpr, self.upper_arm_m,
                           self.forearm_m, _number(stamp, 'stamp'), self.side,
                           self.anthropometry)

    def to_dict(self) -> dict[str, Any]:
        """Return the ``person_model/2`` message as plain data."""
        pop = self.gpr.population
        return {
            'schema': SCHEMA,
            'person_id': self.person_id,
            'side': self.side,
            'version': int(self.version),
            'stamp': float(self.stamp),
            'arm': {**self.anthropometry.to_dict(), 'upper_arm_m': float(self.upper_arm_m),
                    'forearm_m': float(self.forearm_m)},
            'gpr': {
                'cost_names': list(COST_NAMES),
                'weight_floor': float(pop.weight_floor),
                'input_offset_rad': pop.input_offset_.tolist(),
                'input_scale_rad': pop.input_scale_.tolist(),
                'inputs_rad': self.inputs_rad.tolist(),
                'outputs': self.outputs.tolist(),
                'kernel': dict(self.gpr.kernel_params_),
                'population': pop.to_dict(),
            },
        }

    def to_json(self) -> str:
        """Serialise to JSON text (float repr round-trips exactly)."""
        return json.dumps(self.to_dict(), allow_nan=False, separators=(',', ':'))

    @classmethod
    def from_dict(cls, data: Any) -> PersonModel:
        """Rebuild a model from a ``person_model/2`` (or ``/1``) message, without re-optimising.

        Both GPs are refitted with the stored hyperparameters held fixed, which reproduces
        the stored predictor exactly.
        """
        content = check_person_model_dict(data)
        pop_data = content['population']
        population = WeightGpr(
            kernel=pop_data['kernel'], optimize=False, prior_weights=pop_data['prior_weights'],
            weight_floor=content['weight_floor'],
            input_offset_rad=content['input_offset_rad'],
            input_scale_rad=content['input_scale_rad'],
        ).fit(pop_data['inputs_rad'], pop_data['outputs'])
        gpr = PersonGpr(population, kernel=content['kernel'], optimize=False).fit(
            content['inputs_rad'], content['outputs'])
        return cls(content['person_id'], content['version'], gpr, content['upper_arm_m'],
                   content['forearm_m'], content['stamp'], content['side'],
                   content['anthropometry'])

    @classmethod
    def from_json(cls, text: str | bytes) -> PersonModel:
        """Parse and validate JSON text (at most :data:`MAX_JSON_BYTES`), then rebuild."""
        return cls.from_dict(load_json(text, MAX_JSON_BYTES, _E))
