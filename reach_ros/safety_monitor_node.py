"""The reach safety monitor (reach_safety_monitor): predictions in, a robot speed scale out.

An example of a planner-side consumer of the predictor's topics, with no code of this
package needed on the robot's side beyond standard messages. Per ``prediction/distribution``
it assesses the predicted arm against the robot's tool points
(:func:`reach_ros.safety.assess_separation`, ISO/TS 15066 speed-and-separation monitoring
with the person's motion taken from the prediction) and publishes:

Topics (relative, so it runs in the predictor's namespace):
  in   prediction/distribution      sensor_msgs/PointCloud2, the predictor's layout
  in   robot/points                 geometry_msgs/PoseArray, world frame: the robot's tool
                                    points (they replace ``robot.points_m``)
  out  safety/min_separation        std_msgs/Float64: least predicted arm-robot distance
                                    over the horizon, m
  out  safety/intrusion_probability std_msgs/Float64: probability of entering the protective
                                    separation distance within ``separation.horizon_s``
  out  safety/speed_scale           std_msgs/Float64 in [0, 1]: allowed over nominal speed;
                                    0 while no prediction is newer than ``stale_after_s``
                                    (wall clock) or no robot point is known

A bad message is logged (throttled), counted and dropped.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
import time

from geometry_msgs.msg import PoseArray
import numpy as np
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64

from msg_adapters import distribution_from_point_cloud
from msg_adapters.errors import MessageError
from reach_common.settings import check_settings, setting
from reach_ros.node_main import run_node
from reach_ros.parameters import config_from_parameters, declare_config
from reach_ros.qos import DEFAULT_QOS, PREDICTION_QOS
from reach_ros.safety import assess_separation, SafetyAssessment, SeparationConfig

NODE_NAME = 'reach_safety_monitor'


@dataclass(frozen=True)
class SafetyMonitorConfig:
    """The safety monitor's parameters."""

    frame_id: str = setting('world', 'World frame of the predictions and the robot points')
    robot_points_m: tuple[float, ...] = setting(
        (0.0,), 'Robot tool points x1, y1, z1, x2, ... in the world frame; [0.0] = none until '
        'robot/points', unit='m')
    stale_after_s: float = setting(0.5, 'Wall-clock age of the last prediction after which '
                                        'the speed scale is 0', unit='s', low=0.0,
                                   low_open=True)
    separation: SeparationConfig = field(default_factory=SeparationConfig)

    def __post_init__(self) -> None:
        """Check every field against its setting (raises ValueError naming it)."""
        check_settings(self, ValueError)


class SafetyMonitorNode(Node):
    """Publish separation, intrusion probability and a speed scale per prediction."""

    def __init__(self, **kwargs) -> None:
        """Declare the parameters, create the topics and the stale-prediction watchdog."""
        super().__init__(NODE_NAME, **kwargs)
        declare_config(self, SafetyMonitorConfig())
        self.config = config_from_parameters(self, SafetyMonitorConfig())
        points = np.asarray(self.config.robot_points_m, dtype=float)
        self.robot_points_m = (points.reshape(-1, 3) if points.size >= 3 and points.size % 3 == 0
                               else np.empty((0, 3)))
        self.dropped: Counter[str] = Counter()
        self.assessments: deque[tuple[float, SafetyAssessment]] = deque(maxlen=10000)
        self.latest: SafetyAssessment | None = None
        self._last_prediction_wall = -float('inf')
        self.separation_pub = self.create_publisher(Float64, 'safety/min_separation',
                                                    DEFAULT_QOS)
        self.probability_pub = self.create_publisher(Float64, 'safety/intrusion_probability',
                                                     DEFAULT_QOS)
        self.scale_pub = self.create_publisher(Float64, 'safety/speed_scale', DEFAULT_QOS)
        self.create_subscription(PointCloud2, 'prediction/distribution', self._on_prediction,
                                 PREDICTION_QOS)
        self.create_subscription(PoseArray, 'robot/points', self._on_robot_points, DEFAULT_QOS)
        self.create_timer(self.config.stale_after_s / 2.0, self._watchdog)
        self.get_logger().info(
            f'monitoring {len(self.robot_points_m)} robot point(s); protective distance '
            f'{self.config.separation.protective_distance_m():.3f} m at '
            f'{self.config.separation.robot_speed_mps} m/s')

    def _drop(self, reason: str, detail: str) -> None:
        self.dropped[reason] += 1
        self.get_logger().warning(f'dropped a message ({reason}): {detail}',
                                  throttle_duration_sec=5.0)

    def _on_robot_points(self, msg: PoseArray) -> None:
        if msg.header.frame_id != self.config.frame_id:
            self._drop('wrong_frame', f'robot/points in {msg.header.frame_id!r}, expected '
                                      f'{self.config.frame_id!r}')
            return
        points = np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses])
        if points.size == 0 or not np.all(np.isfinite(points)):
            self._drop('invalid_robot_points', 'empty or non-finite PoseArray')
            return
        self.robot_points_m = points

    def _on_prediction(self, msg: PointCloud2) -> None:
        try:
            stamp_s, frame_id, t_s, means, covs, points = distribution_from_point_cloud(msg)
        except MessageError as err:
            self._drop('invalid_prediction', str(err))
            return
        if frame_id != self.config.frame_id or points != (0, 1, 2):
            self._drop('invalid_prediction', f'frame {frame_id!r}, points {points}: expected '
                                             f'{self.config.frame_id!r} and (0, 1, 2)')
            return
        self._last_prediction_wall = time.monotonic()
        if not len(self.robot_points_m):
            self._publish(SafetyAssessment(float('inf'), 0.0, 0.0))
            return
        assessment = assess_separation(t_s, means, covs, self.robot_points_m,
                                       self.config.separation)
        self.assessments.append((stamp_s, assessment))
        self._publish(assessment)

    def _publish(self, assessment: SafetyAssessment) -> None:
        self.latest = assessment
        self.separation_pub.publish(Float64(data=assessment.min_separation_m))
        self.probability_pub.publish(Float64(data=assessment.intrusion_probability))
        self.scale_pub.publish(Float64(data=assessment.speed_scale))

    def _watchdog(self) -> None:
        """Fail safe: scale 0 while the predictions are stale."""
        if time.monotonic() - self._last_prediction_wall > self.config.stale_after_s:
            self.scale_pub.publish(Float64(data=0.0))


def main(args: list[str] | None = None) -> None:
    """Run the safety monitor until shutdown; ``--help`` says how to pass ``--ros-args``."""
    run_node(args, SafetyMonitorNode, rclpy.spin, prog=NODE_NAME, description=__doc__,
             params_file='safety_monitor.yaml')


if __name__ == '__main__':
    main()
