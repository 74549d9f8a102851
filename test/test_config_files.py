"""The parameter files in config/ match the nodes and load with --params-file."""

from pathlib import Path

import pytest
import rclpy

from reach_ros.ioc_worker_node import IocWorkerNode
from reach_ros.parameter_file import node_yaml
from reach_ros.predictor_node import PredictorNode

CONFIG = Path(__file__).resolve().parents[1] / 'config'


@pytest.mark.parametrize('kind', ['predictor', 'ioc_worker'])
def test_parameter_file_documents_every_parameter(kind):
    assert (CONFIG / f'{kind}.yaml').read_text() == node_yaml(kind), (
        f'config/{kind}.yaml is out of date: regenerate it with '
        f'.venv/bin/python -m reach_ros.parameter_file {kind} > config/{kind}.yaml')


def test_predictor_yaml_loads_under_a_namespace():
    context = rclpy.Context()
    rclpy.init(context=context, args=[
        '--ros-args', '-r', '__ns:=/human1/left', '--params-file',
        str(CONFIG / 'predictor.yaml'), '-p', 'prediction.n_steps:=20'])
    try:
        node = PredictorNode(context=context)
        try:
            assert node.person_id == 'human1' and node.side == 'L'
            assert node.core.config.prediction.n_steps == 20
            assert node.get_parameter('segmentation.onset_speed_mps').value > 0
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_ioc_worker_yaml_loads_and_describes_ranges():
    context = rclpy.Context()
    rclpy.init(context=context, args=[
        '--ros-args', '--params-file', str(CONFIG / 'ioc_worker.yaml'),
        '-p', 'ioc.n_intervals:=20'])
    try:
        node = IocWorkerNode(context=context)
        try:
            assert node.get_parameter('ioc.n_intervals').value == 20
            workers = node.describe_parameter('workers')
            assert workers.read_only and workers.integer_range[0].to_value == 64
            assert '\n' not in workers.description
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
