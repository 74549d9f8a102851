"""Console script ``reach_bringup``: the predictor node(s) and the IOC worker in one command.

There is no ``ros2 launch`` on PyPI; each node runs as its own process with the ``config/``
parameter files: one predictor per person namespace, the IOC worker in the root namespace.
Predictors' ``converged`` / ``models`` are remapped to ``/converged`` / ``/models`` so one
worker serves every person. SIGINT/SIGTERM stops all; if one node exits, the others are
stopped and the exit code says which failed.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

PACKAGE = 'human_reach_prediction'


def config_dir() -> Path:
    """Return the folder of the parameter files: source tree first, then the install."""
    in_source = Path(__file__).resolve().parents[1] / 'config'
    if (in_source / 'predictor.yaml').exists():
        return in_source
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory(PACKAGE)) / 'config'
        if share.exists():
            return share
    except (ImportError, LookupError, OSError, ValueError):
        pass
    share = Path(sys.prefix) / 'share' / PACKAGE / 'config'
    if share.exists():
        return share
    msg = f'parameter files not found (looked in {in_source} and the {PACKAGE} share folder)'
    raise FileNotFoundError(msg)


def node_commands(namespaces: list[str], model_dir: Path | None, config: Path,
                  with_worker: bool, extra_predictor: list[str],
                  use_sim_time: bool) -> list[tuple[str, list[str]]]:
    """Return (label, argv) of every node process to start."""
    python = sys.executable
    sim = ['-p', f'use_sim_time:={"true" if use_sim_time else "false"}']
    commands = []
    for namespace in namespaces:
        namespace = '/' + namespace.strip('/')
        commands.append((f'predictor {namespace}', [
            python, '-m', 'reach_ros.predictor_node', '--ros-args', '-r', f'__ns:={namespace}',
            '--params-file', str(config / 'predictor.yaml'), *sim,
            '-r', 'converged:=/converged', '-r', 'models:=/models', *extra_predictor]))
    if with_worker:
        worker = [python, '-m', 'reach_ros.ioc_worker_node', '--ros-args',
                  '--params-file', str(config / 'ioc_worker.yaml'), *sim]
        if model_dir is not None:
            worker += ['-p', f'model_dir:={model_dir}']
        commands.append(('ioc_worker', worker))
    return commands


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_bringup',
        description='Start one predictor node per person namespace and the IOC worker node '
                    'with the config/ parameter files; Ctrl-C stops them all.')
    parser.add_argument('--namespaces', nargs='+', default=['/adl003/right'],
                        help='one predictor per namespace (person[/arm]); its topics are '
                             '<ns>/shoulder/pose, <ns>/prediction/... (default '
                             '/adl003/right, an arm of the bundled bag)')
    parser.add_argument('--model-dir', type=Path, default=None,
                        help="IOC worker's person-model folder (default: the parameter "
                             "file's, ~/.local/share/human_reach_prediction/person_models)")
    parser.add_argument('--no-ioc-worker', action='store_true',
                        help='start the predictors only')
    parser.add_argument('--use-sim-time', action='store_true',
                        help='nodes follow /clock (set this when replaying a bag)')
    parser.add_argument('--predictor-arg', action='append', default=[],
                        help='extra --ros-args item for every predictor, e.g. '
                             '--predictor-arg=-p --predictor-arg=prediction.n_steps:=30')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Start the nodes and wait; return 0 on a clean stop, 1 if a node failed or was killed."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_dir()
    except FileNotFoundError as err:
        parser.error(str(err))
    commands = node_commands(args.namespaces, args.model_dir, config,
                             not args.no_ioc_worker, args.predictor_arg, args.use_sim_time)
    processes = []
    stopping = False

    def stop(signum=None, frame=None):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get('OPENBLAS_NUM_THREADS', '1'))
    for label, command in commands:
        print(f'starting {label}: {" ".join(command[1:])}', file=sys.stderr)
        processes.append((label, subprocess.Popen(command, env=env)))
    failed = None
    while not stopping:
        for label, process in processes:
            if process.poll() is not None:
                failed = (label, process.returncode)
                stopping = True
                break
        time.sleep(0.2)
    if failed:
        print(f'{failed[0]} exited with code {failed[1]}; stopping the others',
              file=sys.stderr)
    for _, process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 20.0
    killed = False
    for label, process in processes:
        try:
            process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f'{label} did not stop in time; killing it', file=sys.stderr)
            process.kill()
            process.wait()
            killed = True
    # A node that had to be killed did not stop cleanly: a failure too.
    return 1 if killed or (failed and failed[1] not in (0, -signal.SIGINT)) else 0


if __name__ == '__main__':
    sys.exit(main())
