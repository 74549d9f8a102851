"""Faults injected into real node processes: what is kept, what the diagnostics say.

The IOC worker node runs as its own process (``fault_injection.py``: the real node with
one fault patched into its file system calls), one after the other on one model store,
fed one real converged reach over DDS:

1. kill -9 while its IOC runs: the job stays pending, the pool's processes die with it;
2. killed between a model's temp file and its rename: nothing half-written is read back;
3. a full disk for two model writes: ERROR in /diagnostics, the result kept and retried,
   then stored; a converged message stamped 1e300 s is counted, the worker lives;
4. a second worker on the same folder refuses to start, says why and exits 1;
5. a read-only model folder at start: the stored model is still served, ERROR says why,
   nothing in the folder changes.

Then a predictor process killed with SIGKILL: its seed worker dies with it.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from ioc_worker_params import converged_from_trial
import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String

from ioc_worker.person_model import PersonModel
from reach_ros.qos import CONVERGED_QOS, models_qos

RUNNER = Path(__file__).resolve().parent / 'fault_injection.py'
WORKER_ARGS = ['-p', 'ioc.n_intervals:=20', '-p', 'ioc.radii:=[0.3]', '-p', 'max_persons:=4',
               '-p', 'poll_period_s:=0.05', '-p', 'diagnostics_period_s:=0.2',
               '-p', 'arm.height_m:=1.8', '-p', 'arm.mass_kg:=100.0',
               '-p', 'arm.upper_arm_m:=0.3108', '-p', 'arm.forearm_m:=0.2903']
TIMEOUT_S = 60.0


def wait_until(condition, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def descendants(pid):
    """Return the pids of every live descendant of ``pid`` (from /proc)."""
    parents = {}
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                stat = Path(f'/proc/{entry}/stat').read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(')') + 2:].split()
            if fields[0] != 'Z':
                parents.setdefault(int(fields[1]), []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        found += children
        todo += children
    return found


def alive(pid):
    try:
        state = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return False
    return state[state.rindex(')') + 2] != 'Z'


class Probe:
    """A probe node on its own context: /diagnostics and /models in, /converged out."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('fault_probe', context=self.context)
        self.lock = threading.Lock()
        self.statuses = []
        self.models = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      100)
        self.node.create_subscription(String, '/models', self._on_model, models_qos(4))
        self.converged = self.node.create_publisher(String, '/converged', CONVERGED_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_diagnostics(self, msg):
        with self.lock:
            self.statuses += [(time.monotonic(), s.level, s.message,
                               {kv.key: kv.value for kv in s.values})
                              for s in msg.status if 'IOC worker' in s.name]

    def _on_model(self, msg):
        with self.lock:
            self.models.append(json.loads(msg.data))

    def status_since(self, since, check):
        """Return whether a worker status received after ``since`` satisfies ``check``."""
        with self.lock:
            return any(t > since and check(level, message, values)
                       for t, level, message, values in self.statuses)

    def close(self):
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5.0)


class Worker:
    """One IOC worker node process with a fault; its output is collected."""

    def __init__(self, fault, store):
        self.started = time.monotonic()
        self.process = subprocess.Popen(
            [sys.executable, str(RUNNER), fault, str(store), '--ros-args', '-p',
             f'model_dir:={store}', *WORKER_ARGS],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output = []
        self.reader = threading.Thread(target=lambda: self.output.extend(self.process.stdout),
                                       daemon=True)
        self.reader.start()

    @property
    def pid(self):
        return self.process.pid

    def text(self):
        return ''.join(self.output)

    def wait(self, timeout_s=TIMEOUT_S):
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise AssertionError(f'the worker did not exit:\n{self.text()}') from None
        self.reader.join(timeout=5.0)
        return self.process.returncode

    def stop(self):
        """SIGINT, as bringup stops it; return the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        return self.wait(30.0)


def files_of(store):
    return {str(p.relative_to(store)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in store.rglob('*') if p.is_file()}


def test_worker_faults_lose_nothing(tmp_path, adl003):
    _, trials = adl003
    store = tmp_path / 'models'
    movement = converged_from_trial(trials[0], person_id='faulty', stamp=100.0)
    probe = Probe()
    workers = []
    try:
        # 1. kill -9 while the IOC runs.
        first = Worker('none', store)
        workers.append(first)
        probe.converged.publish(String(data=json.dumps(movement)))  # latched
        assert wait_until(lambda: list(store.glob('pending/faulty*.json'))
                          and descendants(first.pid), TIMEOUT_S), first.text()
        children = descendants(first.pid)
        os.kill(first.pid, signal.SIGKILL)
        assert first.wait() == -signal.SIGKILL
        # Its pool processes (and their resource tracker) do not outlive it.
        assert wait_until(lambda: not any(alive(p) for p in children), 10.0), children
        pending = list(store.glob('pending/faulty*.json'))
        assert len(pending) == 1 and not list(store.glob('faulty*.json'))

        # 2. Killed between the model's temp file and its rename.
        second = Worker('kill_before_rename', store)
        workers.append(second)
        assert second.wait() == -signal.SIGKILL, second.text()
        assert list(store.glob('.faulty*.json.*.tmp')) and not list(store.glob('faulty*.json'))
        assert list(store.glob('pending/faulty*.json')) == pending

        # 3. A full disk for two model writes, then room again.
        third = Worker('enospc=2', store)
        workers.append(third)
        assert wait_until(lambda: probe.status_since(third.started, lambda level, _, v: (
            level == DiagnosticStatus.ERROR and 'No space left' in v.get('store_error', ''))),
            TIMEOUT_S), third.text()
        assert wait_until(lambda: list(store.glob('faulty*.json')), TIMEOUT_S), third.text()
        model_path, = store.glob('faulty*.json')
        model = PersonModel.from_json(model_path.read_bytes())
        # Applied once, from the one job; the temp files of the cut writes are gone.
        assert model.inputs_rad.shape == (1, 6) and model.version >= 1
        assert not list(store.rglob('*.tmp')) and not list(store.glob('pending/*.json'))
        since = time.monotonic()
        assert wait_until(lambda: probe.status_since(since, lambda level, _, v: (
            level == DiagnosticStatus.OK and v['store_error'] == ''
            and int(v['store_retries']) == 2)), 10.0), probe.statuses[-1]
        assert wait_until(lambda: any(m['version'] == model.version for m in probe.models),
                          10.0)
        # One message stamped 1e300 s: refused by the message validator, counted and dropped,
        # the worker goes on.
        probe.converged.publish(String(data=json.dumps({**movement, 'stamp': 1e300})))
        since = time.monotonic()
        assert wait_until(lambda: probe.status_since(since, lambda _, __, v: (
            v.get('dropped.invalid_message') == '1')), 10.0), third.text()

        # 4. A second worker on the folder refuses to start, and says why.
        since = time.monotonic()
        fourth = Worker('none', store)
        workers.append(fourth)
        assert fourth.wait() == 1, fourth.text()
        assert f'in use by another IOC worker (pid {third.pid}' in fourth.text()
        assert probe.status_since(since, lambda level, message, _: (
            level == DiagnosticStatus.ERROR and 'cannot configure' in message))
        assert third.process.poll() is None
        assert third.stop() == 0, third.text()

        # 5. A read-only folder at start: the model is served, ERROR says why.
        before = files_of(store)
        served = len(probe.models)
        fifth = Worker('read_only', store)
        workers.append(fifth)
        assert wait_until(lambda: probe.status_since(fifth.started, lambda level, _, v: (
            level == DiagnosticStatus.ERROR and 'Read-only' in v.get('read_only', ''))),
            TIMEOUT_S), fifth.text()
        assert wait_until(lambda: len(probe.models) > served, 10.0)
        assert probe.models[-1]['version'] == model.version
        assert fifth.stop() == 0, fifth.text()
        assert files_of(store) == before
    finally:
        for worker in workers:
            if worker.process.poll() is None:
                worker.process.kill()
                worker.process.wait()
        probe.close()


def test_a_killed_predictor_leaves_no_seed_worker():
    process = subprocess.Popen(
        [sys.executable, '-m', 'reach_ros.predictor_node', '--ros-args', '-r',
         '__ns:=/orphan/right', '-p', 'seed_executor:=process'],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_until(lambda: descendants(process.pid), TIMEOUT_S)
        time.sleep(1.0)  # the seed worker's own helpers, if any
        children = descendants(process.pid)
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10.0)
        assert wait_until(lambda: not any(alive(p) for p in children), 10.0), children
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
