"""The realtime minimum-jerk quintic (hybrid_predictor.minimum_jerk)."""

import numpy as np
import pytest

from hybrid_predictor.errors import MinimumJerkError
from hybrid_predictor.minimum_jerk import quintic, quintic_from_velocity


def test_minimum_jerk_from_state_is_the_baseline_quintic():
    rng = np.random.default_rng(5)
    start, velocity, end = rng.normal(size=(3, 9))
    elapsed = np.linspace(-0.1, 1.4, 40)
    expected = quintic(start, velocity, np.zeros(9), end, 1.2, elapsed)
    np.testing.assert_allclose(quintic_from_velocity(start, velocity, end, 1.2, elapsed),
                               expected, rtol=0, atol=1e-12)
    with pytest.raises(MinimumJerkError, match='positive duration'):
        quintic_from_velocity(start, velocity, end, 0.0, elapsed)
