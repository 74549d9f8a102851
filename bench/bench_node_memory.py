"""Resident memory of the predictor node over a replay loop (default 10 minutes).

The predictor node (``python -m reach_ros.predictor_node``, namespace ``/adl003/right``) and
``reach_replay BAG --loop --topics '/adl003/right/*'`` (the bundled bag, real speed, an
80 s pass: every loop jumps back in time, the node resets its transient state and keeps
the learned models) run as separate processes on a private ``ROS_DOMAIN_ID``. The node's
RSS is sampled every ``--interval-s`` (psutil); printed: the series, the slope over the
last 8 minutes (least squares, MB/min) and the node's diagnostics at the end (resets,
movements, updates, seeds, drops).

Run: ``.venv/bin/python bench/bench_node_memory.py [--duration-s 600] [--interval-s 10]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import subprocess
import sys
import time

from node_bench_common import (
    BAG, bench_environment, diag_int, node_and_listener, ROOT, start_node, stop_process,
)
import numpy as np

NAMESPACE = '/adl003/right'


def main() -> None:
    import psutil
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration-s', type=float, default=600.0)
    parser.add_argument('--interval-s', type=float, default=10.0)
    parser.add_argument('--executor', default='events', choices=('events', 'single'))
    parser.add_argument('--fit-last-s', type=float, default=480.0)
    args = parser.parse_args()
    env = bench_environment()
    node = start_node(env, args.executor, NAMESPACE)
    with node_and_listener(node, NAMESPACE) as listener:
        if listener is None:
            print('the node did not come up')
            return
        replay = subprocess.Popen(
            [str(Path(sys.executable).parent / 'reach_replay'), str(BAG), '--loop',
             '--topics', f'{NAMESPACE}/*', '--wait-for-subscribers', '1',
             '--progress-interval-s', '0', '--no-clock'],
            env=env, cwd=str(ROOT), stdout=subprocess.DEVNULL)
        try:
            proc = psutil.Process(node.pid)
            start = time.monotonic()
            times, rss = [], []
            while time.monotonic() - start < args.duration_s:
                times.append(time.monotonic() - start)
                rss.append(proc.memory_info().rss / 2**20)
                d = listener.diagnostics
                print(f'  t = {times[-1]:6.1f} s  RSS {rss[-1]:7.1f} MB  resets '
                      f'{diag_int(d, "core.reset:time_backwards")}  movements '
                      f'{diag_int(d, "core.movements_ended")}  predictions '
                      f'{diag_int(d, "predictions")}', flush=True)
                listener.spin_for(args.interval_s)
            diag = dict(listener.diagnostics)
        finally:
            stop_process(replay)
    t, m = np.asarray(times), np.asarray(rss)
    last = t >= t[-1] - args.fit_last_s
    slope = float(np.polyfit(t[last] / 60.0, m[last], 1)[0]) if last.sum() >= 2 else float('nan')
    print(f'RSS: first {m[0]:.1f} MB, max {m.max():.1f} MB, last {m[-1]:.1f} MB; slope over '
          f'the last {args.fit_last_s:.0f} s: {slope:+.3f} MB/min')
    keys = sorted(k for k in diag if k.startswith(('core.', 'dropped.', 'received.'))
                  or k in ('predictions', 'samples_coalesced'))
    print('diagnostics at the end: ' + ', '.join(f'{k}={diag[k]}' for k in keys))


if __name__ == '__main__':
    main()
