"""reach_study on a real Dask cluster: a `dask scheduler` and two `dask worker` over TCP."""

import json
import os
from pathlib import Path
import socket
import subprocess
import sys
import time

import pytest

from ioc_worker.batch import CaseStore
from reach_tools import study

DASK = Path(sys.executable).with_name('dask')


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        return probe.getsockname()[1]


@pytest.fixture()
def cluster(tmp_path):
    """Start the scheduler and two single-threaded workers (no nanny: the worker is the pid)."""
    from dask.distributed import Client
    address = f'tcp://127.0.0.1:{_free_port()}'
    env = {**os.environ, 'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'}
    logs = [open(tmp_path / f'{name}.log', 'w')
            for name in ('scheduler', 'worker-1', 'worker-2')]
    processes = [subprocess.Popen(
        [str(DASK), 'scheduler', '--host', '127.0.0.1', '--port', address.rsplit(':', 1)[1],
         '--no-dashboard'], stdout=logs[0], stderr=subprocess.STDOUT, env=env)]
    try:
        for k in (1, 2):
            processes.append(subprocess.Popen(
                [str(DASK), 'worker', address, '--nthreads', '1', '--no-nanny',
                 '--no-dashboard', '--name', f'w{k}', '--local-directory', str(tmp_path)],
                stdout=logs[k], stderr=subprocess.STDOUT, env=env))
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout=5) as client:
                    if len(client.scheduler_info()['workers']) == 2:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail('the Dask cluster did not come up: '
                            + (tmp_path / 'worker-1.log').read_text()[-2000:])
            time.sleep(0.5)
        yield address, [p.pid for p in processes[1:]]
    finally:
        for process in reversed(processes):
            process.terminate()
        for process in reversed(processes):
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
        for log in logs:
            log.close()


def test_study_runs_on_a_scheduler_and_two_workers(cluster, tmp_path, capsys):
    address, worker_pids = cluster
    out = tmp_path / 'study'
    code = study.main(['--quick', '--limit', '2', '--scheduler', address, '--out', str(out),
                       '--no-progress'])
    assert code == 0
    results = CaseStore(out / 'board').results() + CaseStore(out / 'real').results()
    assert len(results) == 4 and all(r['status'] == 'ok' for r in results)
    # The cases ran in the two worker processes, not in this one; results land here.
    assert {r['worker_pid'] for r in results} == set(worker_pids)
    doc = json.loads((out / 'report' / 'study.json').read_text())
    assert doc['timing']['workers'] == 2
    assert doc['timing']['scheduler'] == address
    assert '4 to run' in capsys.readouterr().err
