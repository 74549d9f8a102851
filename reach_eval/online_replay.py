"""Replay observed arms through the online predictor core, as the predictor node runs it.

Without ROS: the samples whose three joints share a stamp, in stamp order, go one by one
into one :class:`~hybrid_predictor.core.PredictorCore` per namespace with
``t_s = stamp_ns * 1e-9``, the node's default arm (1.75 m, 75 kg, 'M'), the person id
and side from the namespace, and no targets configured. Seeds are computed when asked for
but delivered ``seed_delay_s`` of bag time later, as the node's seed thread delivers them
while the bag plays on. Every prediction is kept as a
:class:`~reach_eval.recordings.RecordedPrediction`, so that
:func:`reach_eval.online_scoring.accuracy` scores it as it scores the node's.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.config import PredictorConfig
from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry
from reach_eval.recordings import ObservedArm, RecordedPrediction


class BagTimeExecutor(Executor):
    """Run a task at submit; its future is done only ``delay_s`` of bag time later."""

    def __init__(self, delay_s: float) -> None:
        """Start with no pending task, before any bag time."""
        self.delay_s = delay_s
        self.now_s = -np.inf
        self._pending: list[tuple[float, Future, Any, BaseException | None]] = []

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        """Run ``fn`` now; deliver its result (or error) at ``now + delay_s``."""
        future: Future = Future()
        try:
            result, error = fn(*args, **kwargs), None
        except Exception as err:  # noqa: B902 - delivered through the future
            result, error = None, err
        self._pending.append((self.now_s + self.delay_s, future, result, error))
        return future

    def advance(self, now_s: float) -> None:
        """Set the bag time to ``now_s``, s; deliver what is due."""
        self.now_s = now_s
        keep = []
        for due, future, result, error in self._pending:
            if due > now_s:
                keep.append((due, future, result, error))
            elif error is not None:
                future.set_exception(error)
            else:
                future.set_result(result)
        self._pending = keep


@dataclass
class ReplayedArm:
    """What one namespace's core produced.

    Attributes
    ----------
    predictions : list of RecordedPrediction
        In stamp order, shoulder, elbow and wrist (point ids 0, 1, 2).
    probabilities : dict of int to numpy.ndarray
        Per prediction stamp (ns), the target probabilities, shape (n_targets,).
    core : PredictorCore
        The closed core (its discovered targets stay readable).
    cost_s : numpy.ndarray, shape (n,)
        Wall time of each ``push_sample`` that returned a prediction, s.

    """

    predictions: list[RecordedPrediction]
    probabilities: dict[int, NDArray[np.float64]]
    core: PredictorCore
    cost_s: NDArray[np.float64]


def replay_arm(arm_obs: ObservedArm, config: PredictorConfig | None = None,
               seed_delay_s: float = 1.0) -> ReplayedArm:
    """Push every sample of one namespace through a new core; return what it predicted."""
    parts = arm_obs.namespace.strip('/').split('/')
    side = 'L' if parts[-1].lower() in ('left', 'l') else 'R'
    arm = arm_params_from_anthropometry(1.75, 75.0, 'M')
    executor = BagTimeExecutor(seed_delay_s)
    core = PredictorCore(parts[0], side, arm, PredictorConfig() if config is None else config,
                         executor=executor)
    recorded, probabilities, costs = [], {}, []
    for stamp, joints in zip(arm_obs.stamps_ns, arm_obs.joints_m):
        t = int(stamp) * 1e-9
        executor.advance(t)
        started = time.perf_counter()
        out = core.push_sample(t, joints[0], joints[1], joints[2])
        if out is None:
            continue
        costs.append(time.perf_counter() - started)
        recorded.append(RecordedPrediction(int(stamp), 0, out.t_s.copy(), out.means_m.copy(),
                                           out.covariances_m2.copy(), (0, 1, 2)))
        probabilities[int(stamp)] = out.target_probabilities.copy()
    core.close()
    return ReplayedArm(recorded, probabilities, core, np.asarray(costs))
