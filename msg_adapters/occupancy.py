"""``prediction/occupancy``: the voxels the predicted arm may occupy within the horizon.

The arm is two capsules, shoulder-elbow and elbow-wrist, of radius ``radius_m``. At every
future step the occupancy probability of a voxel is the probability, under the predicted
distribution of that step, that the voxel's centre lies in the arm; the published
``probability`` is the largest over the steps, ``t_first`` the first step time (s after
``header.stamp``) at which it reaches ``threshold``. Only voxels whose probability reaches
``threshold`` are published.

How the probabilities are computed: by sampling (quasi-Monte Carlo). Per step, ``n_samples``
joint draws of (shoulder, elbow, wrist) are taken from the step's Gaussian: the shoulder
from its 3x3 block, elbow and wrist together from their 6x6 covariance, the elbow-wrist
cross-covariance included when it is given (:func:`occupancy_from_distribution`'s
``elbow_wrist_covariances_m2``; without it the blocks are taken as independent). The draws
are a scrambled Sobol sequence with a fixed seed, so the same prediction always gives the
same cloud. A voxel is tested against each draw's capsules only where that can change the
answer: the distance of a point to a segment moves by at most the largest displacement of
the segment's ends, so voxels farther than that from the mean capsule's surface are all in
or all out, exactly. The probability over the whole horizon is at least the published one
(the across-time covariance is not known here). Measured against plain Monte Carlo with
many draws (``test/test_planner_outputs.py``): within 0.02 at 2048 draws. The work is
bounded (``max_evaluations``): a wide distribution, whose uncertain band holds many voxels,
is sampled with fewer draws, so its probabilities are coarser (about 0.5 / sqrt(draws)).

The cloud (``sensor_msgs/PointCloud2``, ``height`` 1, little-endian, ``is_dense`` True,
``header.frame_id`` the world frame, ``header.stamp`` the prediction's)::

    name         datatype  offset
    x, y, z      FLOAT32   0, 4, 8     voxel centre, m
    probability  FLOAT32   12          largest per-step occupancy probability, [0, 1]
    t_first      FLOAT32   16          first step time with probability >= threshold, s

``point_step`` 20. Feeding it to MoveIt: the occupancy map monitor's
``PointCloudOctomapUpdater`` takes a PointCloud2 topic (``point_cloud_topic:
prediction/occupancy``, ``max_range`` beyond the workspace); every published point marks its
voxel occupied, so set ``occupancy.threshold`` to the probability the planner must avoid,
and the octomap resolution to ``occupancy.voxel_m``. A safety layer that reads the fields
can weigh voxels by ``probability`` and plan around ``t_first``.
"""

from __future__ import annotations

from dataclasses import dataclass
import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import norm, qmc
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters.checks import check_frame_id, check_message_type, float_array
from msg_adapters.errors import MessageError, PointCloudLayoutError
from msg_adapters.stamps import seconds_from_stamp, stamp_from_seconds

OCCUPANCY_FIELDS = ('x', 'y', 'z', 'probability', 't_first')
OCCUPANCY_POINT_STEP = 20
OCCUPANCY_DTYPE = np.dtype([(name, '<f4') for name in OCCUPANCY_FIELDS])
_SEED = 20240417
# Draws beyond this many standard deviations are as likely as 1 in 10^9 per draw.
_MAX_SIGMA = 6.0


@dataclass(frozen=True)
class Occupancy:
    """Occupied voxels of a prediction.

    Attributes
    ----------
    centres_m : numpy.ndarray, shape (n, 3)
        Voxel centres, world frame, m (on the grid ``(i + 0.5) * voxel_m``).
    probability : numpy.ndarray, shape (n,)
        Largest per-step occupancy probability, >= the threshold.
    t_first_s : numpy.ndarray, shape (n,)
        First step time at which the probability reached the threshold, s.
    """

    centres_m: NDArray[np.float64]
    probability: NDArray[np.float64]
    t_first_s: NDArray[np.float64]


@functools.lru_cache(maxsize=8)
def standard_normal_draws(n_samples: int, n_dims: int = 9) -> NDArray[np.float64]:
    """Return fixed scrambled-Sobol standard normal draws, shape (n_samples, n_dims)."""
    if n_samples < 2:
        raise MessageError(f'expected at least 2 samples, got {n_samples}')
    sobol = qmc.Sobol(n_dims, scramble=True, seed=_SEED)
    uniform = sobol.random(n_samples)
    draws = norm.ppf(np.clip(uniform, 1e-12, 1.0 - 1e-12))
    draws.flags.writeable = False
    return draws


def _cholesky(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lower Cholesky factor of a PSD matrix (eigen-decomposition if it is singular)."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(cov)
        return vectors * np.sqrt(np.clip(values, 0.0, None))


def _distance2(v: NDArray[np.float64], a: NDArray[np.float64],
               b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared distances of points v (V, 3) to segments a-b (S, 3): shape (V, S)."""
    ab = b - a
    l2 = np.maximum(np.einsum('sd,sd->s', ab, ab), 1e-18)
    va = v @ ab.T - np.einsum('sd,sd->s', a, ab)[None, :]
    w2 = (np.einsum('vd,vd->v', v, v)[:, None] - 2.0 * (v @ a.T)
          + np.einsum('sd,sd->s', a, a)[None, :])
    u = np.clip(va / l2, 0.0, 1.0)
    return w2 - 2.0 * u * va + u * u * l2


def _mean_distance(v: NDArray[np.float64], a: NDArray[np.float64],
                   b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distances of points v (V, 3) to one segment a-b, shape (V,)."""
    return np.sqrt(np.maximum(_distance2(v, a[None], b[None])[:, 0], 0.0))


def _draw_arm(mean: NDArray[np.float64], cov: NDArray[np.float64],
              elbow_wrist: NDArray[np.float64] | None,
              draws: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    """Shoulder, elbow and wrist draws (each (S, 3)) of one step's Gaussian."""
    shoulder = mean[0] + draws[:, 0:3] @ _cholesky(cov[0]).T
    if elbow_wrist is None:
        elbow = mean[1] + draws[:, 3:6] @ _cholesky(cov[1]).T
        wrist = mean[2] + draws[:, 6:9] @ _cholesky(cov[2]).T
    else:
        joint = mean[1:].reshape(6) + draws[:, 3:9] @ _cholesky(elbow_wrist).T
        elbow, wrist = joint[:, 0:3], joint[:, 3:6]
    return [shoulder, elbow, wrist]


def step_occupancy(mean_m: NDArray[np.float64], covariance_m2: NDArray[np.float64],
                   radius_m: float, voxel_m: float, n_samples: int = 2048,
                   elbow_wrist_covariance_m2: NDArray[np.float64] | None = None,
                   max_evaluations: int | None = None
                   ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Occupancy probabilities of the voxels near the arm at one step (module docstring).

    Parameters
    ----------
    mean_m : numpy.ndarray, shape (3, 3)
        Shoulder, elbow, wrist means, m.
    covariance_m2 : numpy.ndarray, shape (3, 3, 3)
        Their covariance blocks, m^2.
    radius_m, voxel_m : float
        Capsule radius and voxel edge, m.
    n_samples : int
        Quasi-Monte Carlo draws.
    elbow_wrist_covariance_m2 : numpy.ndarray, shape (6, 6), optional
        Joint covariance of elbow and wrist.
    max_evaluations : int, optional
        Bound on voxel-draw tests: where the uncertain band holds more voxels than
        ``max_evaluations / n_samples``, the first power of two of draws that fits is used
        (at least 16; still exact outside the band).

    Returns
    -------
    voxels : numpy.ndarray, shape (V, 3), int
        Voxel indices (centre ``(index + 0.5) * voxel_m``); every voxel with a non-zero
        probability is among them.
    probability : numpy.ndarray, shape (V,)
    """
    draws = standard_normal_draws(int(n_samples))
    points = _draw_arm(mean_m, covariance_m2, elbow_wrist_covariance_m2, draws)
    # Largest displacement of a drawn end from its mean, per segment: a point's distance
    # to a segment changes by at most that much, so beyond it all draws agree.
    ends = [float(np.sqrt(((p - m) ** 2).sum(axis=1).max())) for p, m in zip(points, mean_m)]
    shifts = (max(ends[0], ends[1]), max(ends[1], ends[2]))
    reach = radius_m + max(shifts)
    low = np.floor((mean_m.min(axis=0) - reach) / voxel_m).astype(np.int64)
    high = np.floor((mean_m.max(axis=0) + reach) / voxel_m).astype(np.int64)
    axes = [np.arange(low[i], high[i] + 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)
    centres = (grid + 0.5) * voxel_m
    dists = [_mean_distance(centres, mean_m[j], mean_m[j + 1]) for j in (0, 1)]
    near = (dists[0] <= radius_m + shifts[0]) | (dists[1] <= radius_m + shifts[1])
    grid, centres = grid[near], centres[near]
    dists = [d[near] for d in dists]
    sure = (dists[0] <= radius_m - shifts[0]) | (dists[1] <= radius_m - shifts[1])
    bands = [np.flatnonzero(~sure & (np.abs(dists[j] - radius_m) < shifts[j])) for j in (0, 1)]
    n = draws.shape[0]
    work = sum(b.size for b in bands)
    if max_evaluations is not None and work * n > max_evaluations:
        # A prefix of a Sobol sequence of 2^m points is itself balanced.
        n = max(16, 2 ** int(np.log2(max(max_evaluations // max(work, 1), 1))))
        n = min(n, draws.shape[0])
    inside = np.zeros((grid.shape[0], n), dtype=bool)
    inside[sure] = True
    r2 = radius_m * radius_m
    for j, band in zip((0, 1), bands):
        if band.size:
            inside[band] |= _distance2(centres[band], points[j][:n], points[j + 1][:n]) < r2
    return grid, inside.mean(axis=1)


def point_occupancy(points_m: ArrayLike, mean_m: NDArray[np.float64],
                    covariance_m2: NDArray[np.float64], radius_m: float,
                    n_samples: int = 2048,
                    elbow_wrist_covariance_m2: NDArray[np.float64] | None = None
                    ) -> NDArray[np.float64]:
    """Probability that each point (P, 3) lies in the arm's capsules at one step.

    The same draws as :func:`step_occupancy`, at arbitrary points instead of voxel centres.
    """
    draws = standard_normal_draws(int(n_samples))
    arm = _draw_arm(mean_m, covariance_m2, elbow_wrist_covariance_m2, draws)
    v = np.atleast_2d(np.asarray(points_m, dtype=np.float64))
    r2 = radius_m * radius_m
    inside = (_distance2(v, arm[0], arm[1]) < r2) | (_distance2(v, arm[1], arm[2]) < r2)
    return inside.mean(axis=1)


def occupancy_from_distribution(t_s: ArrayLike, means_m: ArrayLike, covariances_m2: ArrayLike,
                                radius_m: float, voxel_m: float, threshold: float,
                                n_samples: int = 2048,
                                elbow_wrist_covariances_m2: ArrayLike | None = None,
                                step_stride: int = 1,
                                max_evaluations: int | None = None) -> Occupancy:
    """Return the voxels the predicted arm may occupy (module docstring: the method).

    Parameters
    ----------
    t_s : array_like, shape (n_steps,)
        Step times after the prediction's stamp, s.
    means_m : array_like, shape (n_steps, 3, 3)
        Shoulder, elbow, wrist means, m.
    covariances_m2 : array_like, shape (n_steps, 3, 3, 3)
        Their 3x3 covariance blocks, m^2.
    radius_m, voxel_m : float
        Capsule radius and voxel edge, m, > 0.
    threshold : float
        Least published probability, in (0, 1].
    n_samples : int
        Quasi-Monte Carlo draws per step.
    elbow_wrist_covariances_m2 : array_like, shape (n_steps, 6, 6), optional
        Joint covariance of (elbow, wrist) per step, cross-covariance included; its diagonal
        blocks replace those of ``covariances_m2``.
    step_stride : int
        Use every n-th step (and always the last).
    max_evaluations : int, optional
        Bound on the voxel-draw tests of the whole cloud, shared by the steps
        (:func:`step_occupancy`).

    Returns
    -------
    Occupancy
        Sorted by voxel index.
    """
    t = float_array(t_s, 't_s').reshape(-1)
    means = float_array(means_m, 'means_m')
    covs = float_array(covariances_m2, 'covariances_m2')
    if means.shape != (t.size, 3, 3) or covs.shape != (t.size, 3, 3, 3):
        raise MessageError(f'expected means (n, 3, 3) and covariances (n, 3, 3, 3) for '
                           f'{t.size} steps, got {means.shape} and {covs.shape}')
    joint = None
    if elbow_wrist_covariances_m2 is not None:
        joint = float_array(elbow_wrist_covariances_m2, 'elbow_wrist_covariances_m2')
        if joint.shape != (t.size, 6, 6):
            raise MessageError(f'expected elbow_wrist_covariances_m2 of shape ({t.size}, 6, '
                               f'6), got {joint.shape}')
    if not (radius_m > 0.0 and voxel_m > 0.0 and 0.0 < threshold <= 1.0 and step_stride >= 1):
        raise MessageError(f'expected radius_m, voxel_m > 0, threshold in (0, 1] and '
                           f'step_stride >= 1, got {radius_m}, {voxel_m}, {threshold}, '
                           f'{step_stride}')
    steps = list(range(0, t.size, step_stride))
    if steps[-1] != t.size - 1:
        steps.append(t.size - 1)
    found: list[tuple[NDArray[np.int64], NDArray[np.float64], float]] = []
    previous = None
    for k in steps:
        key = (means[k].tobytes(), covs[k].tobytes(), None if joint is None else
               joint[k].tobytes())
        if key != previous:
            # A held posture (fallback, resting) repeats one step: computed once.
            grid, prob = step_occupancy(
                means[k], covs[k], radius_m, voxel_m, n_samples,
                None if joint is None else joint[k],
                None if max_evaluations is None else max(1, max_evaluations // len(steps)))
            keep = prob >= threshold
            grid, prob = grid[keep], prob[keep]
            previous = key
        found.append((grid, prob, float(t[k])))
    if not any(g.shape[0] for g, _, _ in found):
        empty = np.empty((0, 3))
        return Occupancy(empty, np.empty(0), np.empty(0))
    grids = np.concatenate([g for g, _, _ in found])
    probs = np.concatenate([p for _, p, _ in found])
    times = np.concatenate([np.full(p.shape, tk) for _, p, tk in found])
    # Steps in time order: a voxel's first row is its first step over the threshold.
    voxels, first, inverse = np.unique(grids, axis=0, return_index=True, return_inverse=True)
    best = np.zeros(voxels.shape[0])
    np.maximum.at(best, inverse.reshape(-1), probs)
    return Occupancy((voxels + 0.5) * voxel_m, best, times[first])


def _occupancy_fields() -> list[PointField]:
    return [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
            for i, name in enumerate(OCCUPANCY_FIELDS)]


def point_cloud_from_occupancy(stamp_s: float, frame_id: str,
                               occupancy: Occupancy) -> PointCloud2:
    """Build the ``prediction/occupancy`` PointCloud2 (layout in the module docstring)."""
    n = occupancy.probability.shape[0]
    records = np.empty(n, dtype=OCCUPANCY_DTYPE)
    for i, name in enumerate('xyz'):
        records[name] = occupancy.centres_m[:, i]
    records['probability'] = occupancy.probability
    records['t_first'] = occupancy.t_first_s
    msg = PointCloud2(
        header=Header(stamp=stamp_from_seconds(stamp_s), frame_id=check_frame_id(frame_id)),
        height=1, width=n, fields=_occupancy_fields(), is_bigendian=False,
        point_step=OCCUPANCY_POINT_STEP, row_step=OCCUPANCY_POINT_STEP * n, is_dense=True)
    msg.data = records.tobytes()
    return msg


def occupancy_from_point_cloud(msg: PointCloud2) -> tuple[float, str, Occupancy]:
    """Read a ``prediction/occupancy`` cloud: (stamp s, frame id, occupancy).

    Raises
    ------
    PointCloudLayoutError
        On other fields, offsets, types or sizes.
    """
    check_message_type(msg, PointCloud2, 'sensor_msgs/msg/PointCloud2')
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    expected = [(f.name, f.offset, f.datatype, f.count) for f in _occupancy_fields()]
    if fields != expected or msg.point_step != OCCUPANCY_POINT_STEP or msg.is_bigendian:
        raise PointCloudLayoutError(f'expected the occupancy layout {expected} with '
                                    f'point_step {OCCUPANCY_POINT_STEP}, got {fields} and '
                                    f'{msg.point_step}')
    n = msg.width * msg.height
    data = bytes(msg.data)
    if len(data) != n * OCCUPANCY_POINT_STEP:
        raise PointCloudLayoutError(f'expected {n * OCCUPANCY_POINT_STEP} bytes of data, got '
                                    f'{len(data)}')
    records = np.frombuffer(data, dtype=OCCUPANCY_DTYPE)
    centres = np.stack([records[c].astype(np.float64) for c in 'xyz'], axis=1)
    return (seconds_from_stamp(msg.header.stamp), msg.header.frame_id,
            Occupancy(centres, records['probability'].astype(np.float64),
                      records['t_first'].astype(np.float64)))
