"""The predictor node's documented parameter file, generated from its declarations.

``python -m reach_ros.parameter_file predictor > config/predictor.yaml``; a test keeps the
file in step with the code.
"""

import sys

import rclpy

from reach_ros.parameters import parameters_yaml
from reach_ros.predictor_node import PredictorNode

PREDICTOR_YAML_HEADER = '''\
# Predictor node (reach_predictor): every parameter with its default and its meaning.
# Generated from the node's declarations; test/test_config_files.py keeps it in step:
#   .venv/bin/python -m reach_ros.parameter_file predictor > config/predictor.yaml
# All parameters are read once at start (read-only). The /**/ key applies under any
# namespace, e.g. reach_predictor --ros-args -r __ns:=/adl003/right \\
#   --params-file config/predictor.yaml
'''


def predictor_yaml() -> str:
    """Return the documented parameter file of the predictor node with its defaults."""
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    try:
        node = PredictorNode(context=context)
        try:
            return PREDICTOR_YAML_HEADER + parameters_yaml(node, '/**/reach_predictor')
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    """Print the parameter file of a node: ``python -m reach_ros.parameter_file predictor``."""
    argv = sys.argv[1:] if argv is None else argv
    if argv != ['predictor']:
        print('usage: python -m reach_ros.parameter_file predictor', file=sys.stderr)
        return 2
    sys.stdout.write(predictor_yaml())
    return 0


if __name__ == '__main__':
    sys.exit(main())
