"""Apply the arm model's observation transform to recorded movements and summarise it.

For one person and arm: joint-angle ranges against the model's limits, how far the
observed arms are from the model (residual, out-of-plane angle) and the measured segment
lengths (Sec. 3.2.3, steps 1-3).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np

from ioc_worker.arm_model import (
    ArmParams, observe_joint_angles, relative_end_effector, within_limits,
)

JOINT_NAMES = ('q1 shoulder pitch', 'q2 shoulder yaw', 'q3 elbow')


@dataclass(frozen=True)
class ObservedArmSummary:
    """Figures of the observation transform over all movements of one person's arm.

    Attributes
    ----------
    label : str
        E.g. ``'ADL003 R'``.
    side : str
        ``'R'`` or ``'L'``.
    n_movements, n_samples, n_singular : int
        Movements (trials) and samples transformed; samples where q1 was not observable.
    q_min_deg, q_max_deg : list of float, length 3
        Observed joint-angle range.
    limit_min_deg, limit_max_deg : list of float, length 3
        The model's joint limits.
    fraction_within_limits : list of float, length 3
        Share of samples inside the limits, per joint.
    residual_mm_median, residual_mm_p95, residual_mm_max : float
        RMS distance of observed elbow and wrist from the model posture.
    out_of_plane_deg_median, out_of_plane_deg_p95 : float
        Angle of the observed arm plane from the model's nearest arm plane.
    upper_arm_m_mean, upper_arm_m_sd, forearm_m_mean, forearm_m_sd : float
        Measured segment lengths (per-sample |shoulder-elbow| and |elbow-wrist|).
    wrist_travel_m_median : float
        Median per-movement path length of the relative end-effector trajectory drawn
        with the model's lengths, t_obs = delta(q_obs).
    """

    label: str
    side: str
    n_movements: int
    n_samples: int
    n_singular: int
    q_min_deg: list[float]
    q_max_deg: list[float]
    limit_min_deg: list[float]
    limit_max_deg: list[float]
    fraction_within_limits: list[float]
    residual_mm_median: float
    residual_mm_p95: float
    residual_mm_max: float
    out_of_plane_deg_median: float
    out_of_plane_deg_p95: float
    upper_arm_m_mean: float
    upper_arm_m_sd: float
    forearm_m_mean: float
    forearm_m_sd: float
    wrist_travel_m_median: float

    def to_dict(self) -> dict:
        """Return the summary as a JSON-ready dict."""
        return asdict(self)


def summarize_observed_arm(
    movements: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    side: str,
    params: ArmParams,
    label: str,
) -> ObservedArmSummary:
    """Transform each movement with G and summarise ranges, residuals and lengths.

    Parameters
    ----------
    movements : iterable of (shoulder_m, elbow_m, wrist_m)
        Each an array of shape (n_i, 3), world frame, finite samples only. Each movement
        is transformed on its own so that the straight-arm branch choice of G follows
        the movement's continuity.
    side : {'R', 'L'}
    params : ArmParams
        Model limits and the model lengths for the relative end-effector trajectory.
    label : str

    Returns
    -------
    ObservedArmSummary
    """
    q_parts, residual_parts, plane_parts, upper_parts, fore_parts = [], [], [], [], []
    travel, n_singular = [], 0
    for shoulder, elbow, wrist in movements:
        if len(shoulder) == 0:
            continue
        obs = observe_joint_angles(shoulder, elbow, wrist, side=side)
        q_parts.append(obs.q_rad)
        residual_parts.append(obs.residual_m)
        plane_parts.append(obs.out_of_plane_rad)
        upper_parts.append(obs.upper_arm_m)
        fore_parts.append(obs.forearm_m)
        n_singular += int(obs.singular.sum())
        t_obs = relative_end_effector(obs.q_rad, params)
        travel.append(float(np.sum(np.linalg.norm(np.diff(t_obs, axis=0), axis=1))))
    if not q_parts:
        msg = f'{label}: no samples to summarise'
        raise ValueError(msg)
    q = np.concatenate(q_parts)
    residual_mm = 1000.0 * np.concatenate(residual_parts)
    plane_deg = np.degrees(np.concatenate(plane_parts))
    upper = np.concatenate(upper_parts)
    fore = np.concatenate(fore_parts)
    inside = within_limits(q, params)
    return ObservedArmSummary(
        label=label,
        side=side,
        n_movements=len(q_parts),
        n_samples=int(len(q)),
        n_singular=n_singular,
        q_min_deg=np.degrees(q.min(axis=0)).round(2).tolist(),
        q_max_deg=np.degrees(q.max(axis=0)).round(2).tolist(),
        limit_min_deg=np.degrees(params.q_min_rad).round(2).tolist(),
        limit_max_deg=np.degrees(params.q_max_rad).round(2).tolist(),
        fraction_within_limits=inside.mean(axis=0).round(4).tolist(),
        residual_mm_median=round(float(np.median(residual_mm)), 2),
        residual_mm_p95=round(float(np.percentile(residual_mm, 95)), 2),
        residual_mm_max=round(float(residual_mm.max()), 2),
        out_of_plane_deg_median=round(float(np.median(plane_deg)), 2),
        out_of_plane_deg_p95=round(float(np.percentile(plane_deg, 95)), 2),
        upper_arm_m_mean=round(float(upper.mean()), 4),
        upper_arm_m_sd=round(float(upper.std()), 4),
        forearm_m_mean=round(float(fore.mean()), 4),
        forearm_m_sd=round(float(fore.std()), 4),
        wrist_travel_m_median=round(float(np.median(travel)), 4),
    )


def format_summary_table(summaries: Iterable[ObservedArmSummary]) -> str:
    """Render summaries as a fixed-width text table (one row per person and arm)."""
    header = (f'{"arm":<14} {"moves":>5} {"samples":>7}  '
              f'{"q1 range deg":>14} {"q2 range deg":>14} {"q3 range deg":>14}  '
              f'{"in limits %":>11}  {"resid mm p50/p95":>16}  {"plane deg p50":>13}  '
              f'{"upper arm m":>11} {"forearm m":>15}')
    lines = [header, '-' * len(header)]
    summaries = list(summaries)
    for s in summaries:
        ranges = [f'{lo:6.1f}..{hi:6.1f}' for lo, hi in zip(s.q_min_deg, s.q_max_deg)]
        inside = 100.0 * min(s.fraction_within_limits)
        lines.append(
            f'{s.label:<14} {s.n_movements:>5} {s.n_samples:>7}  '
            f'{ranges[0]:>14} {ranges[1]:>14} {ranges[2]:>14}  {inside:>11.1f}  '
            f'{s.residual_mm_median:>7.1f}/{s.residual_mm_p95:<8.1f}  '
            f'{s.out_of_plane_deg_median:>13.1f}  {s.upper_arm_m_mean:>11.4f} '
            f'{s.forearm_m_mean:>7.4f}+-{s.forearm_m_sd:.4f}')
    if summaries:
        limits = ', '.join(f'{name} [{lo:.0f}, {hi:.0f}]' for name, lo, hi in zip(
            JOINT_NAMES, summaries[0].limit_min_deg, summaries[0].limit_max_deg))
        lines.append(f'model joint limits (deg): {limits}')
    return '\n'.join(lines)
