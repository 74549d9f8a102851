"""The full study's time against the machine's two-process ceiling.

Reads the timing of a finished ``reach_study`` run (``REPORT/study.json``) and prints its
wall time, the CPU time of its cases (what one worker would need), the speed-up of the
workers over one (CPU time / IOC wall time) and that speed-up as a share of the machine's
own ceiling, the throughput of two CPU-bound processes over one (measured here as
``bench/bench_batch_ioc.py`` does). On a machine shared with other jobs the speed-up
falls below the ceiling by their load.

Run: ``.venv/bin/python bench/bench_study.py [docs/study/study.json]``
"""

import json
from pathlib import Path
import sys

from bench_batch_ioc import parallel_ceiling


def main():
    path = Path(sys.argv[1] if len(sys.argv) > 1 else 'docs/study/study.json')
    timing = json.loads(path.read_text())['timing']
    ceiling = parallel_ceiling()
    speed_up = timing['speed_up']
    print(f'machine ceiling: 2 CPU-bound processes run at {ceiling:.2f}x the throughput of one')
    print(f'study: {timing["n_run"]} IOC cases and {timing["n_groups_run"]} GPR groups on '
          f'{timing["workers"]} workers ({timing["scheduler"]}) in {timing["total_s"]:.0f} s '
          f'(IOC {timing["ioc_s"]:.0f} s); CPU time of the cases {timing["cpu_s"]:.0f} s')
    print(f'speed-up over one worker {speed_up:.2f}x = {speed_up / ceiling:.0%} of the '
          f'machine ceiling')


if __name__ == '__main__':
    main()
