"""Batch IOC on a Dask local cluster: speed-up of 2 workers over 1 on the same cases.

Target: >= 1.8x with 2 workers. Cluster start-up and each worker's OCP
build are excluded (a warm-up case per worker runs first). The baseline printed first is
the machine's own ceiling: the throughput of two CPU-bound processes of a plain loop
against one (on the 2-core machines here it measured 1.23x, not 2x).
"""

from multiprocessing import get_context
import time

from dask.distributed import Client, LocalCluster, wait

from ioc_worker.batch import run_case
from ioc_worker.ioc import IocConfig
from reach_eval.ioc_cases import trial_cases


def _burn(n=20_000_000):
    total = 0
    for i in range(n):
        total += i
    return total


def parallel_ceiling():
    """Return the throughput of two CPU-bound processes relative to one."""
    context = get_context('spawn')
    times = []
    for k in (1, 2):
        processes = [context.Process(target=_burn) for _ in range(k)]
        start = time.perf_counter()
        for p in processes:
            p.start()
        for p in processes:
            p.join()
        times.append(time.perf_counter() - start)
    return 2 * times[0] / times[1]


def timed_batch(n_workers, cases, config):
    env = {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'}
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=':0', env=env) as cluster, Client(cluster) as client:
        workers = list(client.scheduler_info()['workers'])
        warm = [client.submit(run_case, cases[0], config, False, workers=[w], pure=False)
                for w in workers]
        wait(warm)
        start = time.perf_counter()
        futures = [client.submit(run_case, case, config, False, pure=False) for case in cases]
        results = client.gather(futures)
        elapsed = time.perf_counter() - start
    failed = sum(r['status'] != 'ok' for r in results)
    return elapsed, failed


def main():
    ceiling = parallel_ceiling()
    print(f'machine ceiling: 2 CPU-bound processes run at {ceiling:.2f}x the throughput of one')
    cases = trial_cases(subjects=['ADL003', 'ADL005', 'ADL006', 'ADL008'], per_target_mean=True)
    config = IocConfig(parallel=False)
    one, failed_one = timed_batch(1, cases, config)
    two, failed_two = timed_batch(2, cases, config)
    print(f'{len(cases)} per-target mean cases: 1 worker {one:.1f} s, 2 workers {two:.1f} s, '
          f'speed-up {one / two:.2f}x (target >= 1.8x); failed cases: {failed_one}, '
          f'{failed_two}; {one / two / ceiling:.0%} of the machine ceiling')


if __name__ == '__main__':
    main()
