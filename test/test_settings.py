"""Config fields with their own description and range (reach_common.settings)."""

from dataclasses import dataclass

import pytest

from reach_common.settings import check_settings, setting, setting_of


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class Example:
    speed_mps: float = setting(0.1, 'Speed that starts a movement', unit='m/s', low=0.0,
                               low_open=True)
    share: float = setting(0.5, 'Share of the prior', low=0.0, high=1.0)
    count: int = setting(3, 'Samples of the filter', low=1)
    kind: str = setting('fast', 'Estimator', choices=('fast', 'slow'))
    enabled: bool = True

    def __post_init__(self):
        check_settings(self, ConfigError, 'example.')


def test_summary_gives_unit_and_range():
    fields = {f.name: setting_of(f) for f in Example.__dataclass_fields__.values()}
    assert fields['speed_mps'].summary() == 'Speed that starts a movement, m/s, > 0'
    assert fields['share'].summary() == 'Share of the prior, [0, 1]'
    assert fields['count'].summary() == 'Samples of the filter, >= 1'
    assert fields['kind'].summary() == "Estimator, one of 'fast', 'slow'"
    assert fields['enabled'] is None


@pytest.mark.parametrize('changes, match', [
    ({'speed_mps': 0.0}, r'example.speed_mps: expected > 0, got 0.0'),
    ({'speed_mps': float('nan')}, 'expected a finite number'),
    ({'share': 1.5}, r'example.share: expected \[0, 1\]'),
    ({'count': 2.0}, 'example.count: expected an integer'),
    ({'count': True}, 'example.count: expected an integer'),
    ({'kind': 'medium'}, "expected one of 'fast', 'slow'"),
    ({'enabled': 1}, 'example.enabled: expected a bool'),
])
def test_bad_values_are_refused_by_name(changes, match):
    with pytest.raises(ConfigError, match=match):
        Example(**changes)


def test_good_values_pass():
    assert Example(speed_mps=2, share=1.0, count=1, kind='slow').speed_mps == 2


@dataclass(frozen=True)
class Limits:
    tol: float = setting(1e-4, 'Tolerance (None: the default)', low=0.0, low_open=True,
                         optional=True)
    limit: float = setting(float('inf'), 'Bound (inf: none)', low=0.0, allow_inf=True)

    def __post_init__(self):
        check_settings(self, ConfigError, 'limits.')


def test_optional_takes_none_and_allow_inf_takes_infinity_but_never_nan():
    assert Limits(tol=None).tol is None
    assert Limits(limit=2.0).limit == 2.0
    with pytest.raises(ConfigError, match='limits.tol: expected > 0'):
        Limits(tol=0.0)
    with pytest.raises(ConfigError, match='limits.limit: expected a finite number'):
        Limits(limit=float('nan'))
    with pytest.raises(ConfigError, match='limits.limit: expected >= 0'):
        Limits(limit=float('-inf'))
    with pytest.raises(ConfigError, match='speed_mps: expected a finite number'):
        Example(speed_mps=float('inf'))
