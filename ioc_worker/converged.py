"""The converged movement: what the predictor hands to the IOC worker (Sec. 4.3.3, Fig. 4).

When a (person, target) ProMP has converged, its mean trajectory is the demonstration
the IOC explains (eq. 8). :class:`ConvergedMovement` is that record, validated on
construction; :meth:`~ConvergedMovement.to_dict` and :meth:`~ConvergedMovement.from_dict`
give its ``converged/2`` JSON form::

    {"schema": "converged/2", "person_id": "p01", "side": "L", "target_id": 2,
     "arm": {"height_m": 1.8, "mass_kg": 100.0, "sex": "M",       # the arm model used
             "upper_arm_m": 0.31, "forearm_m": 0.29},               # (ioc_worker.anthropometry)
     "q_start": [q1, q2, q3], "q_end": [q1, q2, q3],          # rad, arm model
     "duration_s": 1.02,
     "samples": {"t": [...],                                   # s from onset, increasing
                 "shoulder": [[x, y, z], ...], "elbow": [...], "wrist": [...]},  # m, world
     "n_observations": 57, "kl_last": 0.003, "stamp": 1700000000.25}   # stamp: s

``converged/1`` is the same without ``side`` and ``arm``. It is still read, as a movement
whose arm is not known (``side`` and ``anthropometry`` None); the worker then uses its own
``arm.side`` and ``arm.*`` settings, as it did for every movement before the arm was sent.
A movement without an arm (as the predictor core builds it) is written as ``converged/1``;
:meth:`~ConvergedMovement.with_arm` attaches one.

The wire (size limit, strict parsing, schema versions) is :mod:`msg_adapters.json_messages`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.arm_model import check_side
from ioc_worker.errors import ArmModelError, ConvergedError, ConvergedUnknownKeysError
from reach_common.json_checks import (
    check_keys, finite_matrix, finite_number, finite_vector, identifier, Kind,
    non_negative_int, number_list, number_rows, require, stamp_seconds,
)

CONVERGED_SCHEMA = 'converged/2'
CONVERGED_SCHEMA_V1 = 'converged/1'
CONVERGED_SCHEMAS = (CONVERGED_SCHEMA, CONVERGED_SCHEMA_V1)
# A bound on the IOC's work per job; a ProMP mean needs far fewer samples.
MAX_SAMPLES = 10_000
_KEYS = ('schema', 'person_id', 'target_id', 'q_start', 'q_end', 'duration_s', 'samples',
         'n_observations', 'kl_last', 'stamp')
_KEYS_V2 = _KEYS + ('side', 'arm')
_SAMPLE_KEYS = ('t', 'shoulder', 'elbow', 'wrist')
_E = ConvergedError


@dataclass(frozen=True, eq=False)
class ConvergedMovement:
    """A converged ProMP mean of one (person, target), validated on creation.

    Arrays are stored as read-only float64 copies. Invalid fields raise
    :class:`~ioc_worker.errors.ConvergedError` naming the field.

    Attributes
    ----------
    person_id : str
        1-64 characters ``[A-Za-z0-9_.-]``, not starting with a dot or dash.
    target_id : int
        Target index, >= 0.
    q_start_rad, q_end_rad : numpy.ndarray, shape (3,)
        Arm-model postures of the mean's first and last sample, rad.
    duration_s : float
        Mean duration of the converged ProMP, s, > 0.
    t_s : numpy.ndarray, shape (n,)
        Sample times from the onset, s, strictly increasing, 2 <= n <= :data:`MAX_SAMPLES`.
    shoulder_m, elbow_m, wrist_m : numpy.ndarray, shape (n, 3)
        Converged mean positions, world frame, m.
    n_observations : int
        Movements the ProMP has learned from, >= 0.
    kl_last : float
        Last KL divergence between successive posteriors, nats, >= 0.
    stamp_s : float
        Time of the sample at which the convergence was found, s, >= 0.
    side : str or None
        ``'R'`` or ``'L'``: the arm the movement is of; None (``converged/1``) = not known.
    anthropometry : Anthropometry or None
        The arm model the predictor used; None exactly when ``side`` is None.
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
    side: str | None = None
    anthropometry: Anthropometry | None = None

    def __post_init__(self) -> None:
        """Validate every field; store arrays as read-only float64 copies."""
        set_ = object.__setattr__
        set_(self, 'person_id', identifier(self.person_id, 'person_id', _E))
        set_(self, 'target_id', non_negative_int(self.target_id, 'target_id', _E))
        set_(self, 'q_start_rad', finite_vector(self.q_start_rad, 'q_start', 3, _E))
        set_(self, 'q_end_rad', finite_vector(self.q_end_rad, 'q_end', 3, _E))
        set_(self, 'duration_s', finite_number(self.duration_s, 'duration_s', _E, 0.0, True))
        t = finite_vector(self.t_s, 'samples.t', None, _E)
        if not 2 <= t.shape[0] <= MAX_SAMPLES:
            raise _E(f'expected at least 2 samples in samples.t (at most {MAX_SAMPLES}), got '
                     f'{t.shape[0]}')
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            k = int(np.flatnonzero(steps <= 0.0)[0])
            raise _E(f'expected strictly increasing samples.t, got {t[k]!r} then '
                     f'{t[k + 1]!r} at samples {k} and {k + 1}')
        set_(self, 't_s', t)
        for name in ('shoulder', 'elbow', 'wrist'):
            set_(self, f'{name}_m', finite_matrix(getattr(self, f'{name}_m'),
                                                  f'samples.{name}', t.shape[0], 3, _E))
        set_(self, 'n_observations', non_negative_int(self.n_observations, 'n_observations',
                                                      _E))
        set_(self, 'kl_last', finite_number(self.kl_last, 'kl_last', _E, 0.0))
        set_(self, 'stamp_s', stamp_seconds(self.stamp_s, 'stamp', _E))
        if (self.side is None) != (self.anthropometry is None):
            raise _E(f'expected side and anthropometry both given or both None, got '
                     f'{self.side!r} and {self.anthropometry!r}')
        if self.side is not None:
            try:
                set_(self, 'side', check_side(self.side))
            except ArmModelError as exc:
                raise _E(f'invalid side: {exc}') from exc
            if not isinstance(self.anthropometry, Anthropometry):
                raise _E(f'expected anthropometry as an Anthropometry, got '
                         f'{type(self.anthropometry).__name__}')

    @property
    def schema(self) -> str:
        """``converged/2`` with an arm, ``converged/1`` without."""
        return CONVERGED_SCHEMA_V1 if self.side is None else CONVERGED_SCHEMA

    def with_arm(self, side: str, anthropometry: Anthropometry) -> ConvergedMovement:
        """Return a copy of this movement of arm ``side`` with ``anthropometry``."""
        return replace(self, side=side, anthropometry=anthropometry)

    def to_dict(self) -> dict[str, Any]:
        """Return the ``converged/2`` form (``converged/1`` without an arm) as JSON data."""
        data = {
            'schema': self.schema, 'person_id': self.person_id,
            'target_id': self.target_id, 'q_start': self.q_start_rad.tolist(),
            'q_end': self.q_end_rad.tolist(), 'duration_s': self.duration_s,
            'samples': {'t': self.t_s.tolist(), 'shoulder': self.shoulder_m.tolist(),
                        'elbow': self.elbow_m.tolist(), 'wrist': self.wrist_m.tolist()},
            'n_observations': self.n_observations, 'kl_last': self.kl_last,
            'stamp': self.stamp_s,
        }
        if self.side is not None:
            data.update(side=self.side, arm=self.anthropometry.to_dict())
        return data

    @classmethod
    def from_dict(cls, data: Any) -> ConvergedMovement:
        """Build the movement from decoded ``converged/2`` or ``converged/1`` JSON data.

        Raises
        ------
        ConvergedError
            On another schema, missing keys, wrong JSON types or any invalid field;
            :class:`~ioc_worker.errors.ConvergedUnknownKeysError` on keys the version
            does not define.
        """
        if not isinstance(data, Mapping):
            raise _E(f'expected a {CONVERGED_SCHEMA} object, got {type(data).__name__}')
        schema = data.get('schema')
        if schema not in CONVERGED_SCHEMAS:
            raise _E(f'expected schema {CONVERGED_SCHEMA!r} or {CONVERGED_SCHEMA_V1!r}, got '
                     f'{schema!r}')
        v2 = schema == CONVERGED_SCHEMA
        check_keys(data, _KEYS_V2 if v2 else _KEYS, '', _E, ConvergedUnknownKeysError)
        samples = require(data, 'samples', dict, '', _E)
        check_keys(samples, _SAMPLE_KEYS, 'samples.', _E, ConvergedUnknownKeysError)

        def get(key: str, kind: Kind, where: str = '') -> Any:
            return require(samples if where else data, key, kind, where, _E)

        def numbers(key: str, where: str = '') -> list[float]:
            return number_list(get(key, list, where), where + key, _E)

        def rows(name: str) -> list[list[float]]:
            return number_rows(get(name, list, 'samples.'), f'samples.{name}', 3, _E)

        number = (int, float)
        return cls(
            person_id=get('person_id', str), target_id=get('target_id', int),
            q_start_rad=numbers('q_start'), q_end_rad=numbers('q_end'),
            duration_s=get('duration_s', number), t_s=numbers('t', 'samples.'),
            shoulder_m=rows('shoulder'), elbow_m=rows('elbow'), wrist_m=rows('wrist'),
            n_observations=get('n_observations', int), kl_last=get('kl_last', number),
            stamp_s=get('stamp', number), side=get('side', str) if v2 else None,
            anthropometry=(Anthropometry.from_dict(get('arm', dict), 'arm', _E,
                                                   ConvergedUnknownKeysError)
                           if v2 else None))


def converged_movement_from_mean(person_id: str, target_id: int, q_start_rad: ArrayLike,
                                 q_end_rad: ArrayLike, t_s: ArrayLike, mean_m: ArrayLike,
                                 n_observations: int, kl_last: float, stamp_s: float,
                                 duration_s: float | None = None, side: str | None = None,
                                 anthropometry: Anthropometry | None = None
                                 ) -> ConvergedMovement:
    """Build a converged movement from a ProMP mean of shoulder, elbow and wrist.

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
    mean_m : array_like, shape (n, 9)
        Mean, world frame, m: a ProMP rollout of shoulder, elbow and wrist, stacked.
    n_observations : int
        Movements the ProMP has learned from.
    kl_last : float
        Last KL divergence between successive posteriors, nats.
    stamp_s : float
        Time of convergence, s.
    duration_s : float or None
        Movement duration, s; None is ``t_s[-1] - t_s[0]``.
    side, anthropometry : str, Anthropometry or None
        The arm (see :class:`ConvergedMovement`); None writes ``converged/1``.

    Raises
    ------
    ConvergedError
        On a mean of another shape or any invalid field.
    """
    mean = finite_matrix(mean_m, 'mean_m', None, 9, _E)
    t = finite_vector(t_s, 'samples.t', None, _E)
    if duration_s is None and t.shape[0]:
        duration_s = float(t[-1] - t[0])
    return ConvergedMovement(
        person_id=person_id, target_id=target_id, q_start_rad=q_start_rad,
        q_end_rad=q_end_rad, duration_s=duration_s, t_s=t, shoulder_m=mean[:, 0:3],
        elbow_m=mean[:, 3:6], wrist_m=mean[:, 6:9], n_observations=n_observations,
        kl_last=kl_last, stamp_s=stamp_s, side=side, anthropometry=anthropometry)
