"""The IOC worker lifecycle node (reach_ioc_worker): converged movements in, person models out.

A thin shell over ioc_worker's IocWorkerCore (paper Sec. 4.3.3): converged -> IOC
(bi-level, DTW loss, eq. 2-8) -> the person's GPR of cost weights (eq. 9) -> models.
Parameters are declared at construction and become a frozen IocWorkerNodeConfig in
on_configure, which also creates the core (it loads the stored models and resumes the
pending jobs), the converged subscription and the publishers. on_activate republishes
every stored model, then a timer publishes each model the core updates. Any failure to
configure (a parameter, the store folder, another worker on it) is logged and published
as an ERROR status; main() then exits 1.

Topics (relative, so a namespace works):
  in   converged     std_msgs/String converged/2 (or /1), latched; accepted also while inactive
                     (persisted as a job); a bad one is logged, counted and dropped
  out  models        std_msgs/String person_model/2, latched, depth max_persons: a
                     late-joining predictor gets the latest model of every person's arm
  out  /diagnostics  queue_length, job counts, the last IOC's wall time (s), age (s) and
                     DTW (m, eq. 8), model_version.<person>.<side>, dropped.<reason>,
                     problem.<file> (skipped or quarantined files); ERROR while the
                     store cannot be written (store_error, read_only)

Threading: the IOC runs in the core's worker processes, never on the executor thread; a
callback only validates, persists the job and returns. A converged movement of a person
without a model starts that person's model from the population prior.
"""

from __future__ import annotations

import math
from pathlib import Path
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from std_msgs.msg import String

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.arm_model import ArmParams
from ioc_worker.errors import IocJobError, IocWorkerError
from ioc_worker.store_guard import StoreReadOnlyError
from ioc_worker.worker import IocWorkerCore, SUBMIT_DUPLICATE, SUBMIT_QUEUED
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    converged_from_string, drop_reason, string_from_person_model,
)
from reach_ros.node_config import IocWorkerNodeConfig
from reach_ros.node_main import run_node
from reach_ros.parameters import config_from_parameters, declare_config
from reach_ros.qos import CONVERGED_QOS, DEFAULT_QOS, models_qos

NODE_NAME = 'ioc_worker'
LOG_THROTTLE_S = 5.0
# How long main() keeps reporting a failed configuration on /diagnostics before it exits 1.
FAILURE_REPORT_S = 3.0


class LatchedHistory:
    """Which persons' models to republish so that a KEEP_LAST history holds all of them.

    ``models`` keeps the last ``depth`` messages, not the last one per person: a person
    updated ``depth`` times would push the others' models out of what a late-joining
    predictor receives. After each publication, :meth:`record` names the persons whose
    latest model is no longer among the last ``depth`` messages; republishing them keeps
    every person's latest model in the history (for at most ``depth`` persons).

    Parameters
    ----------
    depth : int
        History depth of the ``models`` publisher.
    """

    def __init__(self, depth: int) -> None:
        """Start with an empty history."""
        self.depth = max(1, int(depth))
        self._order: list[str] = []
        self._persons: set[str] = set()

    def clear(self) -> None:
        """Forget the history (a new publisher starts empty)."""
        self._order.clear()
        self._persons.clear()

    def record(self, key: str) -> list[str]:
        """Note one publication of a model (its key: person and arm); return those to republish."""
        self._order.append(key)
        self._persons.add(key)
        del self._order[:-self.depth]
        kept = set(self._order)
        return sorted(self._persons - kept)


class IocWorkerNode(LifecycleNode):
    """Lifecycle node that learns person models from converged movements (Sec. 4.3.3).

    Parameters
    ----------
    node_name : str
        Default ``'ioc_worker'``.
    **kwargs
        Passed to :class:`rclpy.lifecycle.LifecycleNode` (``context``,
        ``parameter_overrides``, ``namespace`` ...).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        """Declare the parameters; resources are created in ``on_configure``."""
        super().__init__(node_name, **kwargs)
        declare_config(self, IocWorkerNodeConfig())
        self.autostart = bool(self.get_parameter('autostart').value)
        self.config: IocWorkerNodeConfig | None = None
        self.core: IocWorkerCore | None = None
        self._models_pub = None
        self._diagnostics_pub = None
        self._converged_sub = None
        self._timers: list = []
        self._dropped: dict[str, int] = {}
        self._received = 0
        self._published = 0
        self._latest: dict = {}
        self._history = LatchedHistory(1)
        #: Why the last configuration failed ('' if it did not).
        self.configure_error = ''
        self._failure_pub = None

    def arm_params_for(self, person_id: str) -> ArmParams:
        """Return the arm of a ``converged/1`` movement: the ``arm.*`` parameters.

        A ``converged/2`` movement carries its own arm side and anthropometrics.
        """
        return self.config.arm.arm_params()

    def anthropometry_for(self, person_id: str) -> Anthropometry:
        """Return the anthropometrics of a ``converged/1`` movement: ``arm.*``."""
        return self.config.arm.anthropometry()

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read the config, create the core (load models, resume jobs) and the topics."""
        try:
            self.config = config_from_parameters(self, IocWorkerNodeConfig())
            store = Path(self.config.model_dir).expanduser()
            self.core = IocWorkerCore(store, self.config.worker_config(),
                                      arm_params_for=self.arm_params_for,
                                      anthropometry_for=self.anthropometry_for)
        except Exception as exc:  # noqa: BLE001 - every failure is logged and reported
            # A bad file or folder, not only a bad parameter: say which, never fail silently.
            self.configure_error = f'{type(exc).__name__}: {exc}'
            self.get_logger().error(f'cannot configure: {self.configure_error}')
            self.config = None
            self.publish_failure()
            return TransitionCallbackReturn.FAILURE
        self.configure_error = ''
        stats = self.core.stats()
        for name, problem in stats.problems.items():
            self.get_logger().warning(f'skipped {name}: {problem}')
        if stats.read_only:
            self.get_logger().error(f'model store read-only, jobs refused: {stats.read_only}')
        self.get_logger().info(
            f'model store {store}: {len(stats.model_versions)} model(s), '
            f'{stats.n_resumed} pending job(s) resumed')
        self._models_pub = self.create_lifecycle_publisher(
            String, 'models', models_qos(self.config.max_persons))
        self._history = LatchedHistory(models_qos(self.config.max_persons).depth)
        self._latest = {}
        self._diagnostics_pub = self.create_lifecycle_publisher(
            DiagnosticArray, '/diagnostics', DEFAULT_QOS)
        self._converged_sub = self.create_subscription(
            String, 'converged', self._on_converged, CONVERGED_QOS)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Republish every stored model, then start the publishing timers."""
        result = super().on_activate(state)
        if result != TransitionCallbackReturn.SUCCESS:
            return result
        # Drained first: models() below already holds every update made so far.
        self.core.poll()
        for model in self.core.models().values():
            self.publish_model(model)
        self._timers = [
            self.create_timer(self.config.poll_period_s, self._publish_updates),
            self.create_timer(self.config.diagnostics_period_s, self._publish_diagnostics),
        ]
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop the timers; jobs keep running and are published on the next activation."""
        self._destroy_timers()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy the topics and close the core (running IOCs finish, queued stay pending)."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, as in ``on_cleanup``."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Close the core if still open, then destroy the node."""
        self._release()
        super().destroy_node()

    def _destroy_timers(self) -> None:
        """Destroy the publishing timers."""
        for timer in self._timers:
            self.destroy_timer(timer)
        self._timers = []

    def _release(self) -> None:
        """Destroy timers, topics and the core (idempotent)."""
        self._destroy_timers()
        if self._converged_sub is not None:
            self.destroy_subscription(self._converged_sub)
            self._converged_sub = None
        for name in ('_models_pub', '_diagnostics_pub'):
            publisher = getattr(self, name)
            if publisher is not None:
                self.destroy_lifecycle_publisher(publisher)
                setattr(self, name, None)
        if self.core is not None:
            self.core.close()
            self.core = None

    # ------------------------------------------------------------------ callbacks

    def _drop(self, reason: str, text: str) -> None:
        """Count a dropped message by reason and log it, throttled."""
        self._dropped[reason] = self._dropped.get(reason, 0) + 1
        self.get_logger().warning(f'dropped a converged message ({reason}): {text}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _on_converged(self, msg: String) -> None:
        """Validate a converged movement and hand it to the core (persisted, queued)."""
        self._received += 1
        if self.core is None:
            self._drop('not_configured', 'the node is not configured')
            return
        try:
            movement = converged_from_string(msg)
        except MessageError as exc:
            self._drop(drop_reason(exc), str(exc))
            return
        try:
            status = self.core.submit(movement)
        except IocJobError as exc:
            self._drop('invalid_movement', str(exc))
            return
        except StoreReadOnlyError as exc:
            self._drop('store_read_only', str(exc))
            return
        except IocWorkerError as exc:
            self._drop('worker_error', str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - one message must not stop the worker
            self._drop('internal_error', f'{type(exc).__name__}: {exc}')
            return
        if status == SUBMIT_DUPLICATE:
            self._dropped['duplicate'] = self._dropped.get('duplicate', 0) + 1
        elif status != SUBMIT_QUEUED:
            self._drop(status, f'person {movement.person_id!r}')

    def publish_model(self, model) -> None:
        """Publish a model on ``models``, and republish any the history would lose."""
        self._latest[model.key] = model
        todo = [model]
        # Bounded: each round publishes only persons missing from the last `depth` messages.
        for _ in range(len(self._latest) + 1):
            if not todo:
                break
            evicted: list[str] = []
            for item in todo:
                try:
                    self._models_pub.publish(string_from_person_model(item))
                except MessageError as exc:
                    self._dropped['unpublishable_model'] = (
                        self._dropped.get('unpublishable_model', 0) + 1)
                    self.get_logger().error(f'cannot publish model {item.key}: {exc}',
                                            throttle_duration_sec=LOG_THROTTLE_S)
                    self._latest.pop(item.key, None)
                    continue
                self._published += 1
                evicted = self._history.record(item.key)
            todo = [self._latest[p] for p in evicted if p in self._latest]

    def _publish_updates(self) -> None:
        """Publish the models the core updated since the last call."""
        if self.core is None:
            return
        for model in self.core.poll():
            self.publish_model(model)

    def diagnostic_status(self) -> DiagnosticStatus:
        """Build the node's diagnostic status from the core's stats and the drop counts."""
        stats = self.core.stats()

        def figure(value: float) -> str:
            return 'nan' if math.isnan(value) else f'{value:.6g}'

        values = {
            'queue_length': str(stats.queue_length),
            'received': str(self._received), 'submitted': str(stats.n_submitted),
            'resumed': str(stats.n_resumed), 'applied': str(stats.n_applied),
            'failed': str(stats.n_failed), 'retried': str(stats.n_retried),
            'published': str(self._published),
            'last_ioc_wall_time_s': figure(stats.last_ioc_wall_time_s),
            'last_ioc_finished_wall_s': ('nan' if math.isnan(stats.last_applied_wall_s)
                                         else f'{stats.last_applied_wall_s:.3f}'),
            'last_ioc_age_s': figure(time.time() - stats.last_applied_wall_s),
            'last_dtw_m': figure(stats.last_dtw_m),
            'last_averaged_dtw_m': figure(stats.last_averaged_dtw_m),
            'last_latency_s': figure(stats.last_latency_s),
            'last_error': stats.last_error,
            'store_error': stats.store_error, 'store_retries': str(stats.n_store_retries),
            'read_only': stats.read_only,
            'dropped': str(sum(self._dropped.values())),
        }
        values.update({f'dropped.{k}': str(v) for k, v in sorted(self._dropped.items())})
        values.update({f'model_version.{p}': str(v)
                       for p, v in stats.model_versions.items()})
        values.update({f'problem.{k}': v for k, v in stats.problems.items()})
        warn = stats.n_failed > 0 or bool(stats.problems)
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        message = (f'{stats.queue_length} job(s) queued, {len(stats.model_versions)} '
                   f'model(s), {stats.n_failed} failed')
        if stats.read_only or stats.store_error:
            # Nothing learned is lost (results wait in memory), but nothing is stored.
            level = DiagnosticStatus.ERROR
            message = (f'model store read-only: {stats.read_only}' if stats.read_only else
                       f'model store write failed, retrying: {stats.store_error}')
        return DiagnosticStatus(
            level=level, name=f'{self.get_fully_qualified_name()}: IOC worker',
            hardware_id='', message=message,
            values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def publish_failure(self) -> None:
        """Publish an ERROR status on ``/diagnostics`` saying why configuring failed."""
        if self._failure_pub is None:
            self._failure_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                      DEFAULT_QOS)
        status = DiagnosticStatus(
            level=DiagnosticStatus.ERROR, name=f'{self.get_fully_qualified_name()}: IOC worker',
            hardware_id='', message=f'cannot configure: {self.configure_error}',
            values=[KeyValue(key='configure_error', value=self.configure_error)])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._failure_pub.publish(array)

    def _publish_diagnostics(self) -> None:
        """Publish the diagnostic status on ``/diagnostics``."""
        if self.core is None:
            return
        array = DiagnosticArray(status=[self.diagnostic_status()])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)


def spin(node: IocWorkerNode) -> None:
    """Configure and activate the node unless ``autostart`` is false, then spin it.

    With ``autostart``, a failed configuration is reported on ``/diagnostics`` for
    :data:`FAILURE_REPORT_S` and ends the process with exit code 1, so that
    ``reach_bringup`` notices (and restarts it).
    """
    if node.autostart:
        started = time.monotonic()
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            deadline = time.monotonic() + FAILURE_REPORT_S
            while time.monotonic() < deadline and node.context.ok():
                node.publish_failure()
                rclpy.spin_once(node, timeout_sec=0.5)
            raise SystemExit(1)
        node.trigger_activate()
        node.get_logger().info(f'active after {time.monotonic() - started:.2f} s')
    rclpy.spin(node)


def main(args: list[str] | None = None) -> None:
    """Run the IOC worker node until shutdown; ``--help`` says how to pass ``--ros-args``."""
    run_node(args, IocWorkerNode, spin, prog='reach_ioc_worker', description=__doc__,
             params_file='ioc_worker.yaml')


if __name__ == '__main__':
    main()
