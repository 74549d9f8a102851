"""The anthropometrics of one arm, as carried by ``converged/2`` and ``person_model/2``.

The IOC explains a reach with the arm model of the person who made it (paper Sec. 3.1):
de Leva's tables scaled by body height and mass, with the segment lengths actually used.
:class:`Anthropometry` is that record; :meth:`~Anthropometry.arm_params` rebuilds the
same :class:`~ioc_worker.arm_model.ArmParams` the predictor used, so the worker needs no
per-person parameters of its own. JSON form::

    {"height_m": 1.8, "mass_kg": 100.0, "sex": "M",
     "upper_arm_m": 0.3108, "forearm_m": 0.2903}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams
from ioc_worker.errors import ArmModelError
from reach_common.json_checks import check_keys, finite_number, require

ANTHROPOMETRY_KEYS = ('height_m', 'mass_kg', 'sex', 'upper_arm_m', 'forearm_m')


@dataclass(frozen=True)
class Anthropometry:
    """Body height, mass, table and the segment lengths of one arm model.

    Attributes
    ----------
    height_m, mass_kg : float
        Body height (m) and mass (kg) that scale de Leva's segment masses and inertias.
    sex : str
        ``'M'`` or ``'F'``: which of de Leva's tables.
    upper_arm_m, forearm_m : float
        Shoulder-elbow and elbow-wrist lengths the model used, m (measured, or from the
        height).

    Raises
    ------
    ArmModelError
        On an implausible value (the arm model's own checks).
    """

    height_m: float
    mass_kg: float
    sex: str
    upper_arm_m: float
    forearm_m: float

    def __post_init__(self) -> None:
        """Check the values by building the arm model once."""
        self.arm_params()

    @classmethod
    def from_body(cls, height_m: float = 1.75, mass_kg: float = 75.0, sex: str = 'M',
                  upper_arm_m: float | None = None,
                  forearm_m: float | None = None) -> Anthropometry:
        """Return the record of a body; lengths None are taken from the height."""
        params = arm_params_from_anthropometry(height_m, mass_kg, sex, upper_arm_m=upper_arm_m,
                                               forearm_m=forearm_m)
        upper, fore = params.lengths_m
        return cls(float(height_m), float(mass_kg), str(sex), float(upper), float(fore))

    def arm_params(self) -> ArmParams:
        """Return the arm model of this record (de Leva, with these lengths)."""
        return arm_params_from_anthropometry(self.height_m, self.mass_kg, self.sex,
                                             upper_arm_m=self.upper_arm_m,
                                             forearm_m=self.forearm_m)

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form (see the module docstring)."""
        return {'height_m': self.height_m, 'mass_kg': self.mass_kg, 'sex': self.sex,
                'upper_arm_m': self.upper_arm_m, 'forearm_m': self.forearm_m}

    @classmethod
    def from_dict(cls, data: Any, where: str, error: type[ValueError],
                  unknown_error: type[ValueError] | None = None) -> Anthropometry:
        """Build the record from its decoded JSON object at ``where``, raising ``error``.

        ``unknown_error`` (default ``error``) is raised on keys the form does not define.
        """
        if not isinstance(data, Mapping):
            raise error(f'expected an object in {where}, got {type(data).__name__}')
        check_keys(data, ANTHROPOMETRY_KEYS, f'{where}.', error, unknown_error or error)
        number = (int, float)
        values = {key: finite_number(require(data, key, number, f'{where}.', error),
                                     f'{where}.{key}', error)
                  for key in ANTHROPOMETRY_KEYS if key != 'sex'}
        try:
            return cls(sex=require(data, 'sex', str, f'{where}.', error), **values)
        except ArmModelError as exc:
            raise error(f'invalid {where}: {exc}') from exc
