"""Fields of frozen config dataclasses that carry their own description and valid range.

One declaration gives a setting its default, its one-line description (with its unit) and
its valid range, and the same declaration serves three readers: the config's validation
(:func:`check_settings`), the ROS parameter descriptors of the nodes (range included) and
the generated parameter files. Example::

    @dataclass(frozen=True)
    class SegmentationConfig:
        onset_speed_mps: float = setting(0.1, 'Wrist speed that starts a movement',
                                         unit='m/s', low=0.0, low_open=True)

        def __post_init__(self):
            check_settings(self, SegmentationError, 'segmentation.')
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

_KEY = 'setting'


@dataclasses.dataclass(frozen=True)
class Setting:
    """What a config field accepts.

    Attributes
    ----------
    description : str
        One line, without unit or range (both are appended by :meth:`summary`).
    unit : str
        SI unit of the value ('' for none).
    low, high : float or None
        Bounds of a number; None: unbounded on that side.
    low_open, high_open : bool
        The bound itself is excluded.
    choices : tuple or None
        The allowed values of a string (or of every item of a tuple of strings).
    optional : bool
        None is also accepted (it means the feature is off or a default applies).
    allow_inf : bool
        Infinity is accepted within the bounds (it means no limit).

    """

    description: str
    unit: str = ''
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple | None = None
    optional: bool = False
    allow_inf: bool = False

    def range_text(self) -> str:
        """Return the valid range as text, e.g. ``'> 0'``, ``'[0, 1]'``; '' if none."""
        if self.choices is not None:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        if self.low is not None and self.high is not None:
            return (f'{"(" if self.low_open else "["}{self.low:g}, {self.high:g}'
                    f'{")" if self.high_open else "]"}')
        if self.low is not None:
            return f'{">" if self.low_open else ">="} {self.low:g}'
        if self.high is not None:
            return f'{"<" if self.high_open else "<="} {self.high:g}'
        return ''

    def summary(self) -> str:
        """Return the one-line description with its unit and range."""
        parts = [self.description] + [p for p in (self.unit, self.range_text()) if p]
        return ', '.join(parts)

    def problem(self, value: Any) -> str | None:
        """Return what is wrong with ``value`` for this setting, or None."""
        values = value if isinstance(value, tuple) else (value,)
        for item in values:
            if self.choices is not None:
                if item not in self.choices:
                    return f'expected {self.range_text()}'
                continue
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                if self.low is None and self.high is None:
                    continue
                return f'expected a number {self.range_text()}'
            if math.isnan(item) or (math.isinf(item) and not self.allow_inf):
                return 'expected a finite number'
            if self.low is not None and (item < self.low or (self.low_open
                                                             and item == self.low)):
                return f'expected {self.range_text()}'
            if self.high is not None and (item > self.high or (self.high_open
                                                               and item == self.high)):
                return f'expected {self.range_text()}'
        return None


def setting(default: Any = dataclasses.MISSING, description: str = '', *, unit: str = '',
            low: float | None = None, high: float | None = None, low_open: bool = False,
            high_open: bool = False, choices: tuple | None = None, optional: bool = False,
            allow_inf: bool = False, default_factory: Any = dataclasses.MISSING) -> Any:
    """Return a dataclass field whose metadata holds its :class:`Setting`."""
    meta = {_KEY: Setting(description, unit, low, high, low_open, high_open,
                          None if choices is None else tuple(choices), optional, allow_inf)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def setting_of(field: dataclasses.Field) -> Setting | None:
    """Return a field's :class:`Setting`, or None for a plain field."""
    return field.metadata.get(_KEY)


def check_settings(config: Any, error: type[Exception], prefix: str = '') -> None:
    """Check every field of ``config`` against its type and :class:`Setting`.

    A field's type is that of its default: a bool stays a bool, an int an int (a float
    field also takes an int), a tuple a tuple. Raises ``error`` naming the first bad field
    as ``prefix + name``.
    """
    defaults = _defaults(type(config))
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        name = f'{prefix}{field.name}'
        spec = setting_of(field)
        if value is None and spec is not None and spec.optional:
            continue
        default = defaults.get(field.name, dataclasses.MISSING)
        problem = _type_problem(value, default)
        if problem is None and spec is not None:
            problem = spec.problem(value)
        if problem is not None:
            msg = f'{name}: {problem}, got {value!r}'
            raise error(msg)


def _defaults(cls: type) -> dict[str, Any]:
    out = {}
    for field in dataclasses.fields(cls):
        if field.default is not dataclasses.MISSING:
            out[field.name] = field.default
        elif field.default_factory is not dataclasses.MISSING:
            out[field.name] = field.default_factory()
    return out


def _type_problem(value: Any, default: Any) -> str | None:
    if default is dataclasses.MISSING or default is None:
        return None
    if dataclasses.is_dataclass(default):
        return None if isinstance(value, type(default)) else \
            f'expected a {type(default).__name__}'
    if isinstance(default, bool):
        return None if isinstance(value, bool) else 'expected a bool'
    if isinstance(default, int):
        return None if isinstance(value, int) and not isinstance(value, bool) else \
            'expected an integer'
    if isinstance(default, float):
        return None if isinstance(value, (int, float)) and not isinstance(value, bool) else \
            'expected a number'
    if isinstance(default, str):
        return None if isinstance(value, str) else 'expected a string'
    if isinstance(default, tuple):
        return None if isinstance(value, tuple) else 'expected a tuple'
    return None
