"""The QoS table of the package's topics (``architecture.md``), the one place it is written.

Profiles of the nodes' publishers and subscriptions as named constants, the topic table
(relative name -> profile and message type) and the rules the tools use to pick a
profile per topic.

QoS compatibility, in short (DDS request/offer rules): a RELIABLE publisher serves both
RELIABLE and BEST_EFFORT subscriptions, a BEST_EFFORT publisher only BEST_EFFORT ones; a
TRANSIENT_LOCAL publisher serves both durabilities, a VOLATILE publisher only VOLATILE
subscriptions. Hence the replay publishers offer RELIABLE (and TRANSIENT_LOCAL on the
latched topics), and the recorder requests no more than every discovered publisher offers.
"""

from collections.abc import Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

CLOCK_TOPIC = '/clock'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'


def _profile(depth: int, reliable: bool = True, latched: bool = False) -> QoSProfile:
    """Return a KEEP_LAST profile: RELIABLE or BEST_EFFORT, TRANSIENT_LOCAL or VOLATILE."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# Subscription profiles of the architecture table (what our nodes use). Poses: BEST_EFFORT
# connects to reliable and best-effort drivers; depth 100 outlasts a 100 ms stall at 750 Hz.
POSE_QOS = _profile(100, reliable=False)
TARGETS_QOS = _profile(1, latched=True)
PREDICTION_QOS = _profile(2)
INFO_QOS = _profile(10)
CONVERGED_QOS = _profile(100, latched=True)
MODELS_QOS = _profile(100, latched=True)
# Also /diagnostics' profile (rclpy's default: depth 10).
DEFAULT_QOS = _profile(10)
# The other arm inputs (skeleton, joint_states, /tf) are sensor data, as the poses.
INPUT_QOS = POSE_QOS
# tf2's static broadcaster: RELIABLE, TRANSIENT_LOCAL.
TF_STATIC_QOS = _profile(100, latched=True)


def models_qos(max_persons: int) -> QoSProfile:
    """Return the ``models`` QoS: RELIABLE, TRANSIENT_LOCAL, one slot per person."""
    return _profile(max(1, int(max_persons)), latched=True)


# Tool profiles: deep, so a 100 ms stall does not overflow a queue at replay rates.
TOOL_DEPTH = 1000
CLOCK_QOS = _profile(100)

# Relative topic names (the tail of a resolved name) -> table profile and message type.
_POSE_TAILS = ('shoulder/pose', 'elbow/pose', 'wrist/pose')
_TABLE: tuple[tuple[str, QoSProfile, str], ...] = (
    ('shoulder/pose', POSE_QOS, 'geometry_msgs/msg/PoseStamped'),
    ('elbow/pose', POSE_QOS, 'geometry_msgs/msg/PoseStamped'),
    ('wrist/pose', POSE_QOS, 'geometry_msgs/msg/PoseStamped'),
    ('targets', TARGETS_QOS, 'geometry_msgs/msg/PoseArray'),
    ('prediction/distribution', PREDICTION_QOS, 'sensor_msgs/msg/PointCloud2'),
    ('prediction/wrist_path', PREDICTION_QOS, 'nav_msgs/msg/Path'),
    ('prediction/elbow_path', PREDICTION_QOS, 'nav_msgs/msg/Path'),
    ('prediction/markers', PREDICTION_QOS, 'visualization_msgs/msg/MarkerArray'),
    ('prediction/info', INFO_QOS, 'std_msgs/msg/String'),
    ('prediction/trajectory', PREDICTION_QOS, 'trajectory_msgs/msg/MultiDOFJointTrajectory'),
    ('prediction/joint_trajectory', PREDICTION_QOS, 'trajectory_msgs/msg/JointTrajectory'),
    ('prediction/occupancy', PREDICTION_QOS, 'sensor_msgs/msg/PointCloud2'),
    ('prediction/elbow_wrist_covariance', PREDICTION_QOS, 'sensor_msgs/msg/PointCloud2'),
    ('skeleton', INPUT_QOS, 'geometry_msgs/msg/PoseArray'),
    ('joint_states', INPUT_QOS, 'sensor_msgs/msg/JointState'),
    ('converged', CONVERGED_QOS, 'std_msgs/msg/String'),
    ('models', MODELS_QOS, 'std_msgs/msg/String'),
)
# Output topics of the predictor and worker, relative (resolved in the tool's namespace).
PREDICTION_TOPICS: dict[str, str] = {tail: type_name for tail, _, type_name in _TABLE
                                     if tail.startswith('prediction/')
                                     or tail in ('converged', 'models')}


def table_qos_for_topic(topic: str) -> QoSProfile | None:
    """Return the architecture table's profile of a topic by its name's tail, or None."""
    name = topic.rstrip('/')
    for tail, profile, _ in _TABLE:
        if name == tail or name.endswith('/' + tail):
            return profile
    return None


def is_pose_topic(topic: str) -> bool:
    """Return True for a shoulder, elbow or wrist pose topic of the table."""
    return any(topic == t or topic.endswith('/' + t) for t in _POSE_TAILS)


def replay_qos_for_topic(topic: str) -> QoSProfile:
    """Return the profile a replay publisher offers on ``topic``.

    RELIABLE with depth :data:`TOOL_DEPTH`, so RELIABLE and BEST_EFFORT subscriptions both
    connect; TRANSIENT_LOCAL on the table's latched topics (``targets``, ``converged``,
    ``models``) so their TRANSIENT_LOCAL subscriptions connect too, VOLATILE elsewhere so a
    late subscriber does not get a burst of stale poses.
    """
    table = table_qos_for_topic(topic)
    return _profile(TOOL_DEPTH, latched=(
        table is not None and table.durability == DurabilityPolicy.TRANSIENT_LOCAL))


def subscription_qos_for_topic(topic: str, offered: Sequence[QoSProfile] = (),
                               depth: int = TOOL_DEPTH) -> QoSProfile:
    """Return the profile a tool subscription requests on ``topic``.

    Starts from the table (pose topics BEST_EFFORT, predictions RELIABLE, ``converged`` /
    ``models`` / ``targets`` RELIABLE + TRANSIENT_LOCAL; other topics RELIABLE, VOLATILE)
    and requests no more than the discovered publishers offer, so it always matches them:
    RELIABLE only if every publisher is RELIABLE (for pose topics: only if there are
    publishers and all are RELIABLE, which makes recording of a reliable source lossless),
    TRANSIENT_LOCAL only if the table says so and every publisher offers it.

    Parameters
    ----------
    topic : str
        Resolved topic name.
    offered : sequence of QoSProfile
        Profiles of the publishers found on the topic (may be empty).
    depth : int
        History depth (at least the table's).

    """
    table = table_qos_for_topic(topic) or DEFAULT_QOS
    reliable_pubs = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    if is_pose_topic(topic):
        reliable = bool(offered) and reliable_pubs
    else:
        reliable = table.reliability == ReliabilityPolicy.RELIABLE and reliable_pubs
    latched = (table.durability == DurabilityPolicy.TRANSIENT_LOCAL
               and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered))
    return _profile(max(depth, table.depth), reliable=reliable, latched=latched)


def describe_qos(profile: QoSProfile) -> str:
    """Return a short text like ``RELIABLE/VOLATILE/depth 1000``."""
    return (f'{profile.reliability.name}/{profile.durability.name}/'
            f'depth {profile.depth}')
