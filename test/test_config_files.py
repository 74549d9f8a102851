"""The parameter files in config/ match the nodes and load with --params-file."""

from pathlib import Path

import rclpy

from reach_ros.parameter_file import predictor_yaml
from reach_ros.predictor_node import PredictorNode

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def test_predictor_yaml_documents_every_parameter():
    assert (CONFIG / 'predictor.yaml').read_text() == predictor_yaml(), (
        'config/predictor.yaml is out of date: regenerate it with '
        '.venv/bin/python -m reach_ros.parameter_file predictor > config/predictor.yaml')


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
