"""Style checks as tests: flake8 with the ROS 2 Python style, and pure cores stay pure."""

import json
from pathlib import Path
import subprocess
import sys

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ('reach_common', 'ioc_worker', 'hybrid_predictor', 'msg_adapters', 'reach_ros',
            'reach_eval', 'reach_tools')
PURE_PACKAGES = ('reach_common', 'ioc_worker', 'hybrid_predictor', 'reach_eval')


def test_flake8_ros2_style():
    """Flake8 with ament's settings (setup.cfg): 99 columns, quotes, imports, docstrings."""
    result = subprocess.run(
        [sys.executable, '-m', 'flake8', '--config', str(REPO / 'setup.cfg'),
         *PACKAGES, 'test', 'bench', 'setup.py'],
        cwd=REPO, capture_output=True, text=True, check=False)
    assert result.returncode == 0, f'flake8 found problems:\n{result.stdout}{result.stderr}'


def pure_modules():
    modules = []
    for package in PURE_PACKAGES:
        for path in sorted((REPO / package).rglob('*.py')):
            relative = path.relative_to(REPO).with_suffix('')
            parts = list(relative.parts)
            if parts[-1] == '__init__':
                parts.pop()
            modules.append('.'.join(parts))
    return modules


def test_pure_cores_import_without_ros():
    """Every core module imports in a fresh interpreter without rclpy or any *_msgs."""
    modules = pure_modules()
    assert 'ioc_worker.arm_model' in modules
    script = (
        'import importlib, json, sys\n'
        f'for name in {modules!r}:\n'
        '    importlib.import_module(name)\n'
        'bad = sorted(m for m in sys.modules if m == "rclpy" or m.startswith("rclpy.")\n'
        '             or m.split(".")[0].endswith("_msgs") or m.startswith("rosidl"))\n'
        'print(json.dumps(bad))\n'
    )
    result = subprocess.run([sys.executable, '-c', script], cwd=REPO, capture_output=True,
                            text=True, check=False)
    assert result.returncode == 0, result.stderr
    offending = json.loads(result.stdout.strip().splitlines()[-1])
    assert offending == [], f'pure cores pulled in ROS modules: {offending}'
