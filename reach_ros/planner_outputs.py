"""The predictor node's planner outputs: trajectories, occupancy, elbow-wrist covariance.

Topics (relative, beside ``prediction/distribution``; layouts in :mod:`msg_adapters.planner`
and :mod:`msg_adapters.occupancy`):
  out  prediction/trajectory              trajectory_msgs/MultiDOFJointTrajectory
  out  prediction/joint_trajectory        trajectory_msgs/JointTrajectory of q1..q3
  out  prediction/occupancy               sensor_msgs/PointCloud2 x, y, z, probability, t_first
  out  prediction/elbow_wrist_covariance  sensor_msgs/PointCloud2, only when the predictor
                                          core gives the elbow-wrist covariance
                                          (``elbow_wrist_covariances_m2`` of its output)

The trajectories go out with the paths (the node's secondary topics, at most every
``secondary.min_period_s``). The occupancy is sampled on its own thread, at most every
``occupancy.min_period_s`` and one at a time: a prediction that arrives while one is being
computed is skipped, so the pose callbacks never wait for it.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Executor, Future, ThreadPoolExecutor
import os
import threading
import time
from typing import Any, Callable

import numpy as np
from sensor_msgs.msg import PointCloud2
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory

from msg_adapters.errors import MessageError
from msg_adapters.occupancy import occupancy_from_distribution, point_cloud_from_occupancy
from msg_adapters.planner import (
    point_cloud_from_elbow_wrist_covariance, serialized_joint_trajectory_from_prediction,
    serialized_multi_dof_trajectory_from_prediction,
)
from reach_ros.qos import PREDICTION_QOS

# The output field of the predictor core that holds the elbow-wrist covariance, if any.
ELBOW_WRIST_FIELD = 'elbow_wrist_covariances_m2'


def lower_thread_priority(nice: int) -> None:
    """Lower the calling thread's scheduling priority by ``nice`` (Linux: per thread)."""
    if nice > 0:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice))
        except OSError:
            return   # not permitted: normal priority


class PlannerOutputs:
    """Publishers and timing of the planner outputs of one predictor node.

    Parameters
    ----------
    node : PredictorNode
        Gives ``config``, ``frame_id``, ``side``, the logger and ``create_publisher``.
    executor : concurrent.futures.Executor, optional
        Runs the occupancy sampling; default one thread ``occupancy.thread_nice`` below
        the node's. Shut down by :meth:`close`.
    """

    def __init__(self, node: Any, executor: Executor | None = None) -> None:
        """Create the publishers."""
        self.node = node
        self.executor = executor or ThreadPoolExecutor(
            max_workers=1, thread_name_prefix='occupancy', initializer=lower_thread_priority,
            initargs=(node.config.occupancy.thread_nice,))
        self.trajectory_pub = node.create_publisher(
            MultiDOFJointTrajectory, 'prediction/trajectory', PREDICTION_QOS)
        self.joint_trajectory_pub = node.create_publisher(
            JointTrajectory, 'prediction/joint_trajectory', PREDICTION_QOS)
        self.occupancy_pub = node.create_publisher(PointCloud2, 'prediction/occupancy',
                                                   PREDICTION_QOS)
        self.covariance_pub = node.create_publisher(
            PointCloud2, 'prediction/elbow_wrist_covariance', PREDICTION_QOS)
        self._lock = threading.Lock()
        self._busy = False
        self._last_occupancy_s = -float('inf')
        self.errors = 0
        self.occupancy_published = 0
        self.trajectories_published = 0
        #: Wall-clock seconds per publication: trajectories (build + publish, executor
        #: thread), occupancy sampling and its publication (occupancy thread).
        self.trajectory_s: deque[float] = deque(maxlen=2000)
        self.occupancy_compute_s: deque[float] = deque(maxlen=2000)
        self.occupancy_publish_s: deque[float] = deque(maxlen=2000)

    def secondary(self, output: Any) -> list[Callable[[], None]]:
        """Return the publications that go out with the paths of one prediction."""
        if not self.node.config.planner.trajectories:
            return []
        tasks = [lambda: self._publish_trajectories(output)]
        joint = getattr(output, ELBOW_WRIST_FIELD, None)
        if joint is not None:
            tasks.append(lambda: self._publish(lambda: self.covariance_pub.publish(
                point_cloud_from_elbow_wrist_covariance(output.stamp_s, self.node.frame_id,
                                                        output.t_s, joint))))
        return tasks

    def _publish(self, publish: Callable[[], None]) -> None:
        try:
            publish()
        except MessageError as err:
            self.errors += 1
            self.node.get_logger().warning(f'planner output not published: {err}',
                                           throttle_duration_sec=5.0)

    def _publish_trajectories(self, output: Any) -> None:
        started = time.perf_counter()
        frame, side = self.node.frame_id, self.node.side

        def publish() -> None:
            self.trajectory_pub.publish(serialized_multi_dof_trajectory_from_prediction(
                output.stamp_s, frame, output.t_s, output.means_m))
            self.joint_trajectory_pub.publish(serialized_joint_trajectory_from_prediction(
                output.stamp_s, frame, output.t_s, output.means_m, side))
            self.trajectories_published += 1
        self._publish(publish)
        self.trajectory_s.append(time.perf_counter() - started)

    @property
    def occupancy_running(self) -> bool:
        """Whether an occupancy cloud is being computed."""
        with self._lock:
            return self._busy

    def offer_occupancy(self, output: Any) -> bool:
        """Start the occupancy of this prediction if it is due and none is running."""
        settings = self.node.config.occupancy
        if not settings.enabled:
            return False
        now = time.monotonic()
        with self._lock:
            if self._busy or now - self._last_occupancy_s < settings.min_period_s:
                return False
            self._busy = True
            self._last_occupancy_s = now
        try:
            future = self.executor.submit(self._occupancy, output)
        except RuntimeError:   # shut down
            with self._lock:
                self._busy = False
            return False
        future.add_done_callback(self._done)
        return True

    def _occupancy(self, output: Any) -> None:
        settings = self.node.config.occupancy
        started = time.perf_counter()
        occupancy = occupancy_from_distribution(
            output.t_s, output.means_m, output.covariances_m2, settings.radius_m,
            settings.voxel_m, settings.threshold, settings.n_samples,
            getattr(output, ELBOW_WRIST_FIELD, None), settings.step_stride,
            settings.max_evaluations)
        computed = time.perf_counter()
        self.occupancy_pub.publish(point_cloud_from_occupancy(output.stamp_s,
                                                              self.node.frame_id, occupancy))
        self.occupancy_compute_s.append(computed - started)
        self.occupancy_publish_s.append(time.perf_counter() - computed)
        self.occupancy_published += 1

    def _done(self, future: Future) -> None:
        with self._lock:
            self._busy = False
        error = None if future.cancelled() else future.exception()
        if error is not None:
            self.errors += 1
            self.node.get_logger().warning(f'occupancy not published: {error}',
                                           throttle_duration_sec=5.0)

    def diagnostic_values(self) -> dict[str, str]:
        """Return the ``/diagnostics`` values: publication costs (ms) and counts."""
        values = {'planner.trajectories_published': str(self.trajectories_published),
                  'planner.occupancy_published': str(self.occupancy_published),
                  'planner.errors': str(self.errors)}
        for name, window in (('trajectory_ms', self.trajectory_s),
                             ('occupancy_compute_ms', self.occupancy_compute_s),
                             ('occupancy_publish_ms', self.occupancy_publish_s)):
            if window:
                ms = np.array(window) * 1e3
                values[f'planner.{name}.p50'] = f'{np.percentile(ms, 50):.3f}'
                values[f'planner.{name}.p99'] = f'{np.percentile(ms, 99):.3f}'
        return values

    def close(self) -> None:
        """Cancel a waiting occupancy; wait for a running one."""
        self.executor.shutdown(wait=True, cancel_futures=True)
