"""Console script ``reach_bringup``: the predictor node(s) and the IOC worker in one command.

There is no ``ros2 launch`` on PyPI; each node runs as its own process with the ``config/``
parameter files: one predictor per person namespace, the IOC worker in the root namespace.
Predictors' ``converged`` / ``models`` are remapped to ``/converged`` / ``/models`` so one
worker serves every person. SIGINT/SIGTERM stops all. A node that exits is restarted with
backoff, as launch's ``respawn=True`` does (1 s, doubling up to 30 s; back to 1 s after a
minute of running), and reported; the others go on. With ``--no-respawn``, one node's exit
stops the others and the exit code says which failed. The nodes die with this process
(``PR_SET_PDEATHSIG``), so a kill -9 of it leaves no orphan.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from reach_common.processes import die_with_parent

PACKAGE = 'human_reach_prediction'
# Restart backoff of a node that exited: first, largest, and how long a node must run for
# the next restart to wait only the first again (s).
RESTART_FIRST_S = 1.0
RESTART_MAX_S = 30.0
RESTART_STABLE_S = 60.0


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
    parser.add_argument('--no-respawn', action='store_true',
                        help='stop every node when one exits (default: restart it, with '
                             'backoff)')
    parser.add_argument('--use-sim-time', action='store_true',
                        help='nodes follow /clock (set this when replaying a bag)')
    parser.add_argument('--predictor-arg', action='append', default=[],
                        help='extra --ros-args item for every predictor, e.g. '
                             '--predictor-arg=-p --predictor-arg=prediction.n_steps:=30')
    return parser


@dataclass
class ManagedNode:
    """One node process under bringup, with its restart history."""

    label: str
    command: list[str]
    process: subprocess.Popen | None = None
    started_s: float = 0.0
    restart_at_s: float | None = None
    backoff_s: float = 0.0
    restarts: int = 0


def _start(node: ManagedNode, env: dict[str, str]) -> None:
    """Start a node's process; it gets SIGTERM (a clean stop) when bringup dies."""
    parent = os.getpid()
    node.process = subprocess.Popen(
        node.command, env=env,
        preexec_fn=lambda: die_with_parent(parent, signal.SIGTERM))
    node.started_s = time.monotonic()
    node.restart_at_s = None
    print(f'{node.label}: pid {node.process.pid}', file=sys.stderr, flush=True)


def _schedule_restart(node: ManagedNode, code: int) -> None:
    """Note a node's exit and when it restarts (backoff doubling, reset when it ran long)."""
    now = time.monotonic()
    ran_s = now - node.started_s
    node.backoff_s = (RESTART_FIRST_S if ran_s >= RESTART_STABLE_S or not node.backoff_s
                      else min(2.0 * node.backoff_s, RESTART_MAX_S))
    node.restarts += 1
    node.process = None
    node.restart_at_s = now + node.backoff_s
    print(f'{node.label} exited with code {code} after {ran_s:.1f} s; restarting in '
          f'{node.backoff_s:.0f} s (restart {node.restarts})', file=sys.stderr, flush=True)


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
    nodes = [ManagedNode(label, command) for label, command in commands]
    stopping = False

    def stop(signum=None, frame=None):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get('OPENBLAS_NUM_THREADS', '1'))
    for node in nodes:
        print(f'starting {node.label}: {" ".join(node.command[1:])}', file=sys.stderr)
        _start(node, env)
    failed = None
    while not stopping:
        for node in nodes:
            if node.process is None:
                if time.monotonic() >= node.restart_at_s:
                    _start(node, env)
                continue
            code = node.process.poll()
            if code is None:
                continue
            if args.no_respawn:
                failed = (node.label, code)
                stopping = True
                break
            _schedule_restart(node, code)
        time.sleep(0.2)
    if failed:
        print(f'{failed[0]} exited with code {failed[1]}; stopping the others',
              file=sys.stderr)
    running = [node for node in nodes if node.process is not None]
    for node in running:
        if node.process.poll() is None:
            node.process.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 20.0
    killed = False
    for node in running:
        try:
            node.process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f'{node.label} did not stop in time; killing it', file=sys.stderr)
            node.process.kill()
            node.process.wait()
            killed = True
    restarted = [f'{node.label} {node.restarts}' for node in nodes if node.restarts]
    if restarted:
        print(f'restarts: {", ".join(restarted)}', file=sys.stderr)
    # A node that had to be killed did not stop cleanly: a failure too.
    return 1 if killed or (failed and failed[1] not in (0, -signal.SIGINT)) else 0


if __name__ == '__main__':
    sys.exit(main())
