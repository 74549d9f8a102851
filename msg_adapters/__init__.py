"""The only code that knows both ROS messages and numpy arrays (and bags).

Every decoder validates and raises a :class:`~msg_adapters.errors.MessageError` subclass,
so a node catches one class to log, count and drop a bad message. Modules:

- :mod:`~msg_adapters.stamps`: ``builtin_interfaces/Time`` <-> ns <-> s
- :mod:`~msg_adapters.poses`: ``geometry_msgs/PoseStamped`` samples (also serialized)
- :mod:`~msg_adapters.point_cloud`: the ``prediction/distribution`` PointCloud2 layout
- :mod:`~msg_adapters.paths`, :mod:`~msg_adapters.markers`: ``nav_msgs/Path`` and
  ``visualization_msgs/MarkerArray`` of a prediction
- :mod:`~msg_adapters.json_messages`: ``converged/1``, ``person_model/1``,
  ``prediction_info/1`` on ``std_msgs/String``
- :mod:`~msg_adapters.bag_io`: pose bags (rosbag2, MCAP or sqlite3)
- :mod:`~msg_adapters.checks`, :mod:`~msg_adapters.cdr`: the shared array checks and the
  serialized-message templates behind them
"""

from msg_adapters.bag_io import (
    BagSummary, COMPRESSIONS, jazzy_typestore, PoseStream, read_pose_bag, STORAGES,
    write_pose_bag,
)
from msg_adapters.checks import (
    check_covariances, check_distribution, COVARIANCE_REL_TOL, POINT_NAMES,
)
from msg_adapters.errors import (
    BagError, BagNotFoundError, JsonMessageError, JsonSizeError, MessageError,
    PointCloudLayoutError, SchemaVersionError, StampError, UnknownKeysError,
)
from msg_adapters.json_messages import (
    converged_from_json, converged_from_string, drop_reason, json_from_converged,
    json_from_person_model, json_from_prediction_info, person_model_dict_from_json,
    person_model_from_json, person_model_from_string, prediction_info_from_json,
    prediction_info_from_string, PredictionInfo, string_from_converged,
    string_from_person_model, string_from_prediction_info,
)
from msg_adapters.markers import (
    CHI2_3_95, chi2_3_quantile, delete_all_marker_array, ellipsoid_from_covariance,
    marker_array_from_distribution, MIN_ELLIPSOID_DIAMETER_M, quaternion_from_rotation_matrix,
    serialized_marker_array_from_distribution,
)
from msg_adapters.paths import (
    path_from_trajectory, serialized_path_from_trajectory, trajectory_from_path,
)
from msg_adapters.point_cloud import (
    check_distribution_layout, DISTRIBUTION_DTYPE, distribution_from_point_cloud,
    point_cloud_from_distribution, serialized_point_cloud_from_distribution,
)
from msg_adapters.poses import (
    pose_sample_from_serialized, pose_stamped_from_position, position_from_pose_stamped,
)
from msg_adapters.stamps import (
    nanoseconds_from_seconds, nanoseconds_from_stamp, seconds_from_nanoseconds,
    seconds_from_stamp, stamp_from_nanoseconds, stamp_from_seconds,
)

__all__ = [
    'BagError', 'BagNotFoundError', 'BagSummary', 'CHI2_3_95', 'check_covariances',
    'check_distribution', 'check_distribution_layout', 'chi2_3_quantile', 'COMPRESSIONS',
    'converged_from_json', 'converged_from_string', 'COVARIANCE_REL_TOL',
    'delete_all_marker_array', 'DISTRIBUTION_DTYPE', 'distribution_from_point_cloud',
    'drop_reason', 'ellipsoid_from_covariance', 'jazzy_typestore', 'json_from_converged',
    'json_from_person_model', 'json_from_prediction_info', 'JsonMessageError',
    'JsonSizeError', 'marker_array_from_distribution', 'MessageError',
    'MIN_ELLIPSOID_DIAMETER_M', 'nanoseconds_from_seconds', 'nanoseconds_from_stamp',
    'path_from_trajectory', 'person_model_dict_from_json', 'person_model_from_json',
    'person_model_from_string', 'point_cloud_from_distribution', 'POINT_NAMES',
    'PointCloudLayoutError', 'pose_sample_from_serialized', 'pose_stamped_from_position',
    'PoseStream', 'position_from_pose_stamped', 'prediction_info_from_json',
    'prediction_info_from_string', 'PredictionInfo', 'quaternion_from_rotation_matrix',
    'read_pose_bag', 'SchemaVersionError', 'seconds_from_nanoseconds', 'seconds_from_stamp',
    'serialized_marker_array_from_distribution', 'serialized_path_from_trajectory',
    'serialized_point_cloud_from_distribution', 'stamp_from_nanoseconds',
    'stamp_from_seconds', 'StampError', 'STORAGES', 'string_from_converged',
    'string_from_person_model', 'string_from_prediction_info', 'trajectory_from_path',
    'UnknownKeysError', 'write_pose_bag',
]
