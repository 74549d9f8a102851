"""Every console script answers ``--help`` at once and starts nothing.

The scripts are read from setup.py. Each runs in a subprocess with an empty HOME and an
empty working folder: it must exit 0, print a usage line that names it, create no file in
either folder (no ROS log folder, no model store) and return within seconds.
"""

import ast
import os
from pathlib import Path
import subprocess
import sys
import time

import pytest

REPO = Path(__file__).resolve().parents[1]
LIMIT_S = 10.0


def console_scripts():
    """Return the console script names of setup.py's ``entry_points``."""
    for node in ast.walk(ast.parse((REPO / 'setup.py').read_text())):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            entry_points = ast.literal_eval(node.value)
            return [line.split('=')[0].strip() for line in entry_points['console_scripts']]
    raise AssertionError('setup.py declares no entry_points')


def test_setup_declares_the_nodes_and_tools():
    assert {'reach_predictor', 'reach_ioc_worker', 'reach_bringup'} <= set(console_scripts())


@pytest.mark.parametrize('script', console_scripts())
def test_help_exits_0_and_creates_nothing(script, tmp_path):
    home, cwd = tmp_path / 'home', tmp_path / 'cwd'
    home.mkdir()
    cwd.mkdir()
    env = dict(os.environ, HOME=str(home))
    env.pop('ROS_LOG_DIR', None)
    started = time.monotonic()
    result = subprocess.run([str(Path(sys.executable).with_name(script)), '--help'],
                            cwd=cwd, env=env, capture_output=True, text=True,
                            timeout=6 * LIMIT_S)
    elapsed_s = time.monotonic() - started
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f'usage: {script} '), result.stdout[:200]
    assert list(home.iterdir()) == [] and list(cwd.iterdir()) == []
    assert elapsed_s < LIMIT_S, f'{script} --help took {elapsed_s:.1f} s'
