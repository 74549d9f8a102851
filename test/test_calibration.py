"""The covariance scale learned from earlier innovations (hybrid_predictor.calibration)."""

import numpy as np
import pytest
from scipy.stats import chi2

from hybrid_predictor.calibration import CovarianceCalibrator
from hybrid_predictor.errors import PhaseEstimationError


def test_calibration_scale_moves_the_fraction_inside_towards_the_nominal_level():
    # Predictions whose covariance is 4x too wide (true errors 1 cm std, predicted 2 cm):
    # after a few movements the learned scale is near 1/4 and the fraction inside the
    # 50 % ellipsoid goes from about 0.98 to about 0.5, the 95 % one to about 0.95.
    rng = np.random.default_rng(5)
    true_std, predicted_cov = 0.01, (0.02 ** 2) * np.eye(3)
    calibrator = CovarianceCalibrator(level=0.5, prior_count=0.5)
    inside = []
    for _ in range(6):
        errors = true_std * rng.normal(size=(80, 3))
        scale = calibrator.scale()
        d2_scaled = np.sum(errors ** 2, axis=1) / (scale * predicted_cov[0, 0])
        inside.append((np.mean(d2_scaled <= chi2.ppf(0.5, 3)),
                       np.mean(d2_scaled <= chi2.ppf(0.95, 3))))
        calibrator.add(scale * d2_scaled)  # the unscaled distances
    assert calibrator.scale() == pytest.approx(0.25, rel=0.15)
    assert inside[0][0] > 0.9
    assert abs(np.mean([i[0] for i in inside[2:]]) - 0.5) < 0.08
    assert abs(np.mean([i[1] for i in inside[2:]]) - 0.95) < 0.04
    assert calibrator.add([1.0, 2.0]) is None  # too few points: ignored
    with pytest.raises(PhaseEstimationError, match='level'):
        CovarianceCalibrator(level=1.0)
    with pytest.raises(PhaseEstimationError, match='non-negative'):
        calibrator.add(-np.ones(10))
