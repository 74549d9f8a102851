"""The nodes' documented parameter files, generated from their declarations.

``python -m reach_ros.parameter_file predictor > config/predictor.yaml`` (and
``ioc_worker > config/ioc_worker.yaml``); a test keeps the files in step with the code.
"""

import sys

import rclpy

from reach_ros.ioc_worker_node import IocWorkerNode
from reach_ros.parameters import parameters_yaml
from reach_ros.predictor_node import PredictorNode

# Node kind -> (node class, console script, parameter file's key).
NODES = {
    'predictor': (PredictorNode, 'reach_predictor', '/**/reach_predictor'),
    'ioc_worker': (IocWorkerNode, 'reach_ioc_worker', '/**/ioc_worker'),
}

HEADER = '''\
# {script}: every parameter with its default and its meaning.
# Generated from the node's declarations; test/test_config_files.py keeps it in step:
#   .venv/bin/python -m reach_ros.parameter_file {kind} > config/{kind}.yaml
# All parameters are read once at start (read-only). The /**/ key applies under any
# namespace, e.g. {script} --ros-args -r __ns:=/adl003/right \\
#   --params-file config/{kind}.yaml
'''


def node_yaml(kind: str) -> str:
    """Return the documented parameter file of a node (``'predictor'``, ``'ioc_worker'``)."""
    node_class, script, key = NODES[kind]
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    try:
        node = node_class(context=context)
        try:
            return HEADER.format(script=script, kind=kind) + parameters_yaml(node, key)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    """Print a node's parameter file: ``python -m reach_ros.parameter_file predictor``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] not in NODES:
        print(f'usage: python -m reach_ros.parameter_file {{{",".join(NODES)}}}',
              file=sys.stderr)
        return 2
    sys.stdout.write(node_yaml(argv[0]))
    return 0


if __name__ == '__main__':
    sys.exit(main())
