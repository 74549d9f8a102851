"""Highest input rate the predictor node holds without losing input samples.

One predictor node process (as in ``bench_node_latency.py``); the feeder process is run
once per step with the bundled bag's ADL003 right-arm poses resampled to 250, 500, 1000
and 2000 Hz per topic (three topics, wall-clock stamps, real movement speed), for
``--step-s`` each. Per step: frames the feeder sent, pose messages the node received,
samples it assembled and pushed through the core (``/diagnostics`` deltas), predictions
published and coalesced samples, the node's CPU share and the stamp -> distribution
latency at the listener. A step is held when every frame sent reached the core.

Run: ``.venv/bin/python bench/bench_node_rate.py [--rates 250 500 1000 2000]
[--step-s 15] [--executor events|single]``.
"""

from __future__ import annotations

import argparse
import time

from node_bench_common import (
    bench_environment, diag_int, feed, JOINTS, Listener, NAMESPACE, node_and_listener,
    percentiles_ms, start_node,
)


def settled(listener: Listener, timeout_s: float = 10.0) -> dict[str, str]:
    """Spin until the node's sample count stops changing; return its diagnostics."""
    last, end = None, time.monotonic() + timeout_s
    while time.monotonic() < end:
        listener.spin_for(1.2)
        now = listener.diagnostics.get('core.samples')
        if now == last:
            break
        last = now
    return dict(listener.diagnostics)


def main() -> None:
    import psutil
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--rates', type=float, nargs='+', default=[250, 500, 1000, 2000])
    parser.add_argument('--step-s', type=float, default=15.0)
    parser.add_argument('--executor', default='events', choices=('events', 'single'))
    args = parser.parse_args()
    env = bench_environment(f', executor {args.executor}')
    node = start_node(env, args.executor, NAMESPACE)
    rows = []
    with node_and_listener(node, NAMESPACE) as listener:
        if listener is None:
            print('the node did not come up')
            return
        proc = psutil.Process(node.pid)
        for rate in args.rates:
            before = settled(listener)
            listener.reset()
            cpu0, wall0 = sum(proc.cpu_times()[:2]), time.monotonic()
            summary = feed(env, listener, rate, args.step_s, NAMESPACE)
            cpu1, wall1 = sum(proc.cpu_times()[:2]), time.monotonic()
            after = settled(listener)

            def delta(key: str) -> int:
                return diag_int(after, key) - diag_int(before, key)

            sent = summary.get('frames_sent', 0)
            row = {
                'rate': rate, 'sent': sent, 'skipped': summary.get('skipped_frames', 0),
                'feeder_hz': summary.get('rate_hz', 0.0),
                'received': min(delta(f'received.{j}') for j in JOINTS),
                'assembled': delta('core.samples'), 'predictions': delta('predictions'),
                'coalesced': delta('samples_coalesced'), 'cpu': (cpu1 - cpu0) / (wall1 - wall0),
                'latency': percentiles_ms(listener.latencies_ns)}
            row['lost'] = sent - row['assembled']
            rows.append(row)
            lat = row['latency']
            print(f"{rate:6.0f} Hz/topic: sent {sent} frames ({row['feeder_hz']:.0f}/s incl. "
                  f"gaps, {row['skipped']} skipped by a late feeder), node received "
                  f"{row['received']} (min over topics), assembled {row['assembled']}, lost "
                  f"{row['lost']}; predictions {row['predictions']}, coalesced "
                  f"{row['coalesced']}; CPU {100 * row['cpu']:.0f} %; latency p50 "
                  f"{lat.get('p50', float('nan')):.2f} ms, p99 {lat.get('p99', float('nan')):.2f}"
                  f' ms', flush=True)
    held = [r['rate'] for r in rows if r['lost'] <= 0]
    print(f'held without input loss: {held or "none"} Hz per topic; highest '
          f'{max(held) if held else "none"}')


if __name__ == '__main__':
    main()
