"""Domain error classes of the package.

Every class here derives from :class:`ValueError`: the input (a file, a bag, an argument) is
not what the code expects. Messages state what was expected and what was found.
"""


class DatasetError(ValueError):
    """A dataset file or folder is missing, malformed or inconsistent."""


class BagError(ValueError):
    """A rosbag2 bag cannot be written or read as requested."""


class BagNotFoundError(BagError, FileNotFoundError):
    """A rosbag2 bag that should be read does not exist."""


class ArmModelError(ValueError):
    """Arm-model parameters or an observed arm posture are invalid."""
