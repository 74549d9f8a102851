"""The long fuzz run: every target of test/fuzz_targets.py with many more examples.

``.venv/bin/python bench/bench_fuzz.py --examples 100000`` runs each target (the decoders
of msg_adapters, PointCloud2 included; the converged and person_model validators; pose
streams through the assembler and the predictor core) with that many random examples
(``--targets`` picks some, ``--seed`` fixes the run) and prints, per target, the examples
run, the time, the rate, and the first failing input with its error, if any. The CI run
(test/test_fuzz.py) uses the same strategies and checks with a few hundred examples; an
input found failing here becomes an ``@example`` there.
"""

import argparse
import importlib
from pathlib import Path
import sys
import time
import traceback

from hypothesis import given, HealthCheck, seed, settings
from threadpoolctl import threadpool_limits

TEST_DIR = Path(__file__).resolve().parents[1] / 'test'


def run_target(name, strategy, check, examples, run_seed):
    """Run one target; return (examples run, seconds, failure text or '')."""
    count = [0]

    def counted(value):
        count[0] += 1
        check(value)
    test = settings(max_examples=examples, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))(given(strategy)(counted))
    started = time.perf_counter()
    failure = ''
    try:
        seed(run_seed)(test)()
    except Exception as exc:  # noqa: BLE001 - a bench reports the failure and goes on
        failure = ''.join(traceback.format_exception(exc))[-3000:]
    return count[0], time.perf_counter() - started, failure


def main(argv=None):
    """Run the targets and print one line per target (and any failure in full)."""
    # The shared targets live beside the tests.
    sys.path.insert(0, str(TEST_DIR))
    table = importlib.import_module('fuzz_targets').targets()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--examples', type=int, default=20_000,
                        help='random examples per target (default 20000)')
    parser.add_argument('--targets', nargs='+', choices=sorted(table), default=sorted(table))
    parser.add_argument('--seed', type=int, default=0, help='random seed of the run')
    args = parser.parse_args(argv)
    failures = 0
    print(f'{"target":<22} {"examples":>9} {"s":>8} {"ex/s":>8}  result')
    with threadpool_limits(1):
        for name in args.targets:
            strategy, check = table[name]
            count, seconds, failure = run_target(name, strategy, check, args.examples,
                                                 args.seed)
            print(f'{name:<22} {count:>9} {seconds:>8.1f} {count / seconds:>8.0f}  '
                  f'{"FAILED" if failure else "ok"}', flush=True)
            if failure:
                failures += 1
                print(failure, flush=True)
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
