"""The package builds and installs with colcon like on a full ROS 2 install."""

import os
from pathlib import Path
import shutil
import subprocess
import sys

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'human_reach_prediction'


def test_colcon_build_installs_package_scripts_and_bag(tmp_path):
    source = tmp_path / 'src' / PACKAGE
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info',
        '.pytest_cache'))
    colcon = Path(sys.executable).parent / 'colcon'
    env = dict(os.environ, COLCON_HOME=str(tmp_path / 'colcon_home'))
    result = subprocess.run(
        [str(colcon), 'build', '--packages-select', PACKAGE, '--base-paths', 'src'],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    prefix = tmp_path / 'install' / PACKAGE
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).exists()
    assert (prefix / 'share' / PACKAGE / 'package.xml').exists()
    script = prefix / 'lib' / PACKAGE / 'reach_arm_report'
    assert script.exists()
    site = next(prefix.glob('lib/python3*/site-packages'))
    # Run the installed command away from the source tree: it must find the bundled bag
    # through the ament index of the install.
    run_env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))
    report = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=run_env,
                            capture_output=True, text=True, timeout=300, check=False)
    assert report.returncode == 0, report.stderr
    assert str(prefix / 'share' / PACKAGE / 'bags') in report.stderr
    assert '4 arms, 40 movements' in report.stdout
