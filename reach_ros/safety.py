"""Speed-and-separation monitoring on the predicted arm (ISO/TS 15066, Sec. 5.5.4).

ISO/TS 15066 keeps the robot at least the protective separation distance from the person:

    S_p = S_h + S_r + S_s + C + Z_d + Z_r,

``S_h`` the person's travel during the robot's reaction and stopping time ``T_r + T_s``,
``S_r = v_r T_r`` the robot's travel while it reacts, ``S_s`` its stopping distance (here
``v_r T_s / 2``, a constant deceleration), ``C`` the intrusion distance and ``Z`` the
position uncertainties. Here ``S_h`` comes from the prediction instead of a worst-case
human speed: the separation that counts is the *predicted* one over the next ``T_r + T_s``,
less ``margin_sigma`` standard deviations of the predicted point nearest the robot. The
robot may then move at

    v_allowed = (S_pred - C - Z) / (T_r + T_s / 2),

and the published speed scale is ``clip(v_allowed / v_r, 0, 1)`` for the nominal speed
``v_r``: 1 while the predicted separation is at least ``S_p(v_r) = v_r (T_r + T_s / 2) + C + Z``,
0 when it is down to ``C + Z``.

The arm is the prediction's shoulder-elbow and elbow-wrist segments, ``arm_radius_m`` thick
(as :mod:`msg_adapters.occupancy`). The probability of entering the protective distance
within ``horizon_s`` is the largest per-step probability that a robot point lies within
``arm_radius_m + S_p(v_r)`` of the arm, by the occupancy's quasi-Monte Carlo draws (the
probability over the whole window is at least that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from msg_adapters.occupancy import point_occupancy
from reach_common.settings import check_settings, setting


@dataclass(frozen=True)
class SeparationConfig:
    """ISO/TS 15066 speed-and-separation terms and the monitor's own settings."""

    reaction_time_s: float = setting(0.1, 'Robot reaction time T_r', unit='s', low=0.0)
    stopping_time_s: float = setting(0.3, 'Robot stopping time T_s from the nominal speed',
                                     unit='s', low=0.0)
    robot_speed_mps: float = setting(0.25, 'Nominal tool speed v_r (speed scale 1)',
                                     unit='m/s', low=0.0, low_open=True)
    intrusion_distance_m: float = setting(0.05, 'Intrusion distance C', unit='m', low=0.0)
    uncertainty_m: float = setting(0.02, 'Position uncertainties Z_d + Z_r', unit='m',
                                   low=0.0)
    arm_radius_m: float = setting(0.06, 'Radius of the upper-arm and forearm capsules',
                                  unit='m', low=0.0)
    margin_sigma: float = setting(2.0, 'Predicted standard deviations kept off the '
                                       'separation', low=0.0)
    horizon_s: float = setting(0.5, 'Window T of the intrusion probability', unit='s',
                               low=0.0, low_open=True)
    n_samples: int = setting(512, 'Quasi-Monte Carlo draws per step of the probability',
                             low=16, high=65536)

    def __post_init__(self) -> None:
        """Check every field against its setting (raises ValueError naming it)."""
        check_settings(self, ValueError)

    @property
    def stopping_window_s(self) -> float:
        """``T_r + T_s``: how far ahead the predicted separation counts, s."""
        return self.reaction_time_s + self.stopping_time_s

    def protective_distance_m(self, speed_mps: float | None = None) -> float:
        """``S_p`` without ``S_h`` at a tool speed (default the nominal), m."""
        v = self.robot_speed_mps if speed_mps is None else speed_mps
        return (v * (self.reaction_time_s + 0.5 * self.stopping_time_s)
                + self.intrusion_distance_m + self.uncertainty_m)


@dataclass(frozen=True)
class SafetyAssessment:
    """What the monitor publishes for one prediction.

    Attributes
    ----------
    min_separation_m : float
        Smallest predicted distance from a robot point to the arm's surface over the whole
        horizon, m (negative inside the arm).
    intrusion_probability : float
        Probability of a robot point within the protective distance in ``horizon_s``.
    speed_scale : float
        Allowed over nominal tool speed, [0, 1].
    """

    min_separation_m: float
    intrusion_probability: float
    speed_scale: float


def segment_distances(points_m: NDArray[np.float64], a_m: NDArray[np.float64],
                      b_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distances (n, P) of points (P, 3) to the segments a-b of n steps (each (n, 3)), m."""
    ab = b_m - a_m                                                # (n, 3)
    ap = points_m[None, :, :] - a_m[:, None, :]                   # (n, P, 3)
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-18)
    u = np.clip((ap * ab[:, None, :]).sum(axis=2) / length2[:, None], 0.0, 1.0)
    return np.linalg.norm(ap - u[..., None] * ab[:, None, :], axis=2)


def assess_separation(t_s: ArrayLike, means_m: ArrayLike, covariances_m2: ArrayLike,
                      robot_points_m: ArrayLike, config: SeparationConfig) -> SafetyAssessment:
    """Assess one prediction against the robot's points (module docstring).

    Parameters
    ----------
    t_s : array_like, shape (n,)
        Step times after the prediction's stamp, s.
    means_m : array_like, shape (n, 3, 3)
        Shoulder, elbow, wrist means, world frame, m.
    covariances_m2 : array_like, shape (n, 3, 3, 3)
        Their covariance blocks, m^2.
    robot_points_m : array_like, shape (P, 3)
        Tool (or link) points of the robot, world frame, m.
    config : SeparationConfig
    """
    t = np.asarray(t_s, dtype=np.float64)
    means = np.asarray(means_m, dtype=np.float64)
    covs = np.asarray(covariances_m2, dtype=np.float64)
    points = np.atleast_2d(np.asarray(robot_points_m, dtype=np.float64))
    surface = np.minimum(segment_distances(points, means[:, 0], means[:, 1]),
                         segment_distances(points, means[:, 1], means[:, 2]))
    surface = surface - config.arm_radius_m                       # (n, P)
    # The spread of each step: the largest standard deviation of its three points.
    sigma = np.sqrt(np.linalg.eigvalsh(covs).max(axis=(1, 2)))
    window = t <= max(config.stopping_window_s, float(t[0]))
    clearance = float((surface[window] - config.margin_sigma * sigma[window, None]).min())
    allowed = ((clearance - config.intrusion_distance_m - config.uncertainty_m)
               / (config.reaction_time_s + 0.5 * config.stopping_time_s))
    scale = float(np.clip(allowed / config.robot_speed_mps, 0.0, 1.0))
    reach = config.arm_radius_m + config.protective_distance_m()
    probability = 0.0
    for k in np.flatnonzero(t <= max(config.horizon_s, float(t[0]))):
        if surface[k].min() - 6.0 * sigma[k] > reach - config.arm_radius_m:
            continue   # beyond 6 sigma: no draw gets there
        probability = max(probability, float(point_occupancy(
            points, means[k], covs[k], reach, config.n_samples).max()))
    return SafetyAssessment(float(surface.min()), probability, scale)
