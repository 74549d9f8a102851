"""IOC worker lifecycle node: ``converged`` -> IOC -> person GPR -> ``models`` (Sec. 4.3.3).

A thin shell over :class:`ioc_worker.worker.IocWorkerCore`: parameters become a frozen
:class:`IocWorkerNodeConfig` in ``on_configure``, which also creates the core (it loads the
stored models and resumes pending jobs), the ``converged`` subscription and the publishers.
``on_activate`` republishes every stored model on the latched ``models`` topic, then a
timer publishes each model the core updates. The IOC runs in the core's worker processes,
never on the executor thread; a callback only validates, persists the job and returns.

Topics (relative names, so a namespace per person works):

- ``converged`` (in): std_msgs/String ``converged/1``, RELIABLE, TRANSIENT_LOCAL, depth
  100. Accepted also while inactive (persisted as a job; nothing learned is lost); a bad
  message is logged (throttled), counted by reason in the diagnostics and dropped.
- ``models`` (out): std_msgs/String ``person_model/1``, RELIABLE, TRANSIENT_LOCAL, depth
  ``max_persons``: a late-joining predictor gets the latest model of every person (models
  the KEEP_LAST history would drop are republished, see :class:`LatchedHistory`).
- ``/diagnostics`` (out): diagnostic_msgs/DiagnosticArray once per
  ``diagnostics_period_s``: ``queue_length`` (jobs accepted, not yet applied or failed),
  the last applied IOC's ``last_ioc_wall_time_s`` (its duration), ``last_ioc_finished_wall_s``
  (Unix time) and ``last_ioc_age_s`` (seconds since), its DTW ``last_dtw_m`` (eq. 8) and
  ``last_averaged_dtw_m``, job counts, ``model_version.<person>`` and
  ``dropped.<reason>``. Drop reasons of ``converged``: ``oversized``, ``schema_version``
  (another version, e.g. an older ``converged/0``), ``unknown_fields``,
  ``invalid_message`` (malformed JSON, types, non-finite numbers;
  :func:`msg_adapters.json_messages.drop_reason`), ``invalid_movement`` (refused by the
  core), ``duplicate``, ``too_many_persons``. A ``converged`` of a person without a model
  is a new person: the core starts the model from the population prior (version 0, so
  the first update is version 1).

Run: ``python -m reach_ros.ioc_worker_node --ros-args -p model_dir:=/path/to/models``.

Measured on the 2-core test machine (one worker process, ADL003 reaches of 50 samples):
``converged`` -> ``models`` took 6-10 s for the first job (process spawn, imports, OCP
build from the compiled cache) and 2-3.4 s warm with the tests' coarse IOC (20 intervals,
one radius); with the defaults (50 intervals, three radii one after another) one job's IOC
took 17-45 s while other work loaded the machine (averaged DTW 1.7-2.4 cm).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from pathlib import Path
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
)
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import QoSProfile
from std_msgs.msg import String

from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams
from ioc_worker.errors import ArmModelError, IocJobError, IocWorkerError
from ioc_worker.ioc import IocConfig
from ioc_worker.ocp import OcpConfig
from ioc_worker.worker import (
    IocWorkerConfig, IocWorkerCore, SUBMIT_DUPLICATE, SUBMIT_QUEUED,
)
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    converged_from_string, drop_reason, string_from_person_model,
)
from reach_ros.qos import CONVERGED_QOS, models_qos
from reach_ros.shutdown import cut_off_by_shutdown, RCLError

NODE_NAME = 'ioc_worker'
DEFAULT_MODEL_DIR = '~/.local/share/human_reach_prediction/person_models'
LOG_THROTTLE_S = 5.0


@dataclass(frozen=True)
class IocWorkerNodeConfig:
    """Settings of the IOC worker node, read once from its parameters.

    Attributes
    ----------
    model_dir : str
        Model store folder (``~`` expanded).
    worker : IocWorkerConfig
        Core settings (IOC, processes, max persons, side, population).
    arm : dict
        Keyword arguments of :func:`arm_params_from_anthropometry` for every person.
    poll_period_s, diagnostics_period_s : float
        Periods of the model-publishing and the diagnostics timers.
    """

    model_dir: str
    worker: IocWorkerConfig
    arm: dict
    poll_period_s: float
    diagnostics_period_s: float


def _descriptor(description: str, kind: int, low: float | None = None,
                high: float | None = None, integer: bool = False) -> ParameterDescriptor:
    """Build a read-only parameter descriptor with an optional range."""
    descriptor = ParameterDescriptor(description=description, type=kind, read_only=True)
    if low is not None and integer:
        descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high),
                                                 step=1)]
    elif low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(low),
                                                              to_value=float(high))]
    return descriptor


_STRING = ParameterType.PARAMETER_STRING
_INT = ParameterType.PARAMETER_INTEGER
_DOUBLE = ParameterType.PARAMETER_DOUBLE
_BOOL = ParameterType.PARAMETER_BOOL
_DOUBLES = ParameterType.PARAMETER_DOUBLE_ARRAY

# name: (default, descriptor); declared once, in this order.
PARAMETERS = {
    'model_dir': (DEFAULT_MODEL_DIR, _descriptor(
        'Person model store: <person>.json, pending/, failed/, ledger/', _STRING)),
    'max_persons': (64, _descriptor(
        'Persons with a model; also the depth of the latched models topic', _INT, 1, 10000,
        integer=True)),
    'workers': (1, _descriptor('IOC worker processes (one IOC each)', _INT, 1, 64,
                               integer=True)),
    'worker_nice': (10, _descriptor(
        'Niceness added to the IOC worker processes (0 = same priority as this node): an IOC '
        'must not take a core from the realtime predictor beside it', _INT, 0, 19,
        integer=True)),
    'population_model_path': ('', _descriptor(
        'JSON of the population GPR (person_model/1 or WeightGpr data); empty: the '
        "paper's IOC start weights", _STRING)),
    'autostart': (True, _descriptor('main(): configure and activate at start', _BOOL)),
    'poll_period_s': (0.2, _descriptor('Period of publishing updated models, s', _DOUBLE,
                                       0.01, 10.0)),
    'diagnostics_period_s': (1.0, _descriptor('Period of /diagnostics, s', _DOUBLE, 0.1,
                                              60.0)),
    'arm.side': ('R', _descriptor("Observed arm, 'R' or 'L' (left is mirrored)", _STRING)),
    'arm.height_m': (1.75, _descriptor('Body height of the persons, m', _DOUBLE, 1.0, 2.5)),
    'arm.mass_kg': (75.0, _descriptor('Body mass of the persons, kg', _DOUBLE, 20.0, 250.0)),
    'arm.sex': ('M', _descriptor("de Leva table, 'M' or 'F'", _STRING)),
    'arm.upper_arm_m': (0.0, _descriptor(
        'Shoulder-elbow length, m; 0: from the height', _DOUBLE, 0.0, 1.0)),
    'arm.forearm_m': (0.0, _descriptor('Elbow-wrist length, m; 0: from the height', _DOUBLE,
                                       0.0, 1.0)),
    'ioc.n_intervals': (50, _descriptor('OCP shooting intervals', _INT, 5, 400,
                                        integer=True)),
    'ioc.codegen': (True, _descriptor('Compile the OCP to C (cached on disk)', _BOOL)),
    'ioc.radii': ([0.15, 0.3, 0.45], _descriptor(
        'Initial trust-region radii, one upper-level run each (paper: 0.15, 0.3, 0.45)',
        _DOUBLES)),
    'ioc.max_ocp_per_run': (150, _descriptor('Lower-level solves per run', _INT, 10, 10000,
                                             integer=True)),
}


def converged_qos() -> QoSProfile:
    """Return the ``converged`` QoS (architecture.md): RELIABLE, TRANSIENT_LOCAL, 100."""
    return CONVERGED_QOS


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

    def record(self, person_id: str) -> list[str]:
        """Note one publication; return the persons to republish (sorted)."""
        self._order.append(person_id)
        self._persons.add(person_id)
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
        for name, (default, descriptor) in PARAMETERS.items():
            self.declare_parameter(name, default, descriptor)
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

    # ------------------------------------------------------------------ configuration

    def read_config(self) -> IocWorkerNodeConfig:
        """Turn the parameters into the frozen config (raises IocWorkerError if invalid)."""
        value = {name: self.get_parameter(name).value for name in PARAMETERS}
        ioc = IocConfig(parallel=False, radii=tuple(float(r) for r in value['ioc.radii']),
                        max_ocp_per_run=int(value['ioc.max_ocp_per_run']),
                        ocp=OcpConfig(n_intervals=int(value['ioc.n_intervals']),
                                      codegen=bool(value['ioc.codegen'])))
        if not ioc.radii or min(ioc.radii) <= 0.0:
            raise IocWorkerError(f'expected ioc.radii > 0, got {list(ioc.radii)}')
        arm = {'height_m': float(value['arm.height_m']), 'mass_kg': float(value['arm.mass_kg']),
               'sex': str(value['arm.sex']),
               'upper_arm_m': float(value['arm.upper_arm_m']) or None,
               'forearm_m': float(value['arm.forearm_m']) or None}
        try:
            arm_params_from_anthropometry(**arm)
        except ArmModelError as exc:
            raise IocWorkerError(f'invalid arm.* parameters: {exc}') from exc
        population = str(value['population_model_path'])
        worker = IocWorkerConfig(
            ioc=ioc, workers=int(value['workers']), max_persons=int(value['max_persons']),
            worker_nice=int(value['worker_nice']),
            side=str(value['arm.side']),
            population_path=os.path.expanduser(population) if population else '')
        return IocWorkerNodeConfig(
            model_dir=os.path.expanduser(str(value['model_dir'])), worker=worker, arm=arm,
            poll_period_s=float(value['poll_period_s']),
            diagnostics_period_s=float(value['diagnostics_period_s']))

    def arm_params_for(self, person_id: str) -> ArmParams:
        """Return the arm of a person: the ``arm.*`` parameters (the same for everyone)."""
        return arm_params_from_anthropometry(**self.config.arm)

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read the config, create the core (load models, resume jobs) and the topics."""
        try:
            self.config = self.read_config()
            self.core = IocWorkerCore(Path(self.config.model_dir), self.config.worker,
                                      arm_params_for=self.arm_params_for)
        except IocWorkerError as exc:
            self.get_logger().error(f'cannot configure: {exc}')
            self.config = None
            return TransitionCallbackReturn.FAILURE
        stats = self.core.stats()
        for name, problem in stats.problems.items():
            self.get_logger().warning(f'skipped {name}: {problem}')
        self.get_logger().info(
            f'model store {self.config.model_dir}: {len(stats.model_versions)} model(s), '
            f'{stats.n_resumed} pending job(s) resumed')
        self._models_pub = self.create_lifecycle_publisher(
            String, 'models', models_qos(self.config.worker.max_persons))
        self._history = LatchedHistory(models_qos(self.config.worker.max_persons).depth)
        self._latest = {}
        self._diagnostics_pub = self.create_lifecycle_publisher(
            DiagnosticArray, '/diagnostics', 10)
        self._converged_sub = self.create_subscription(
            String, 'converged', self._on_converged, converged_qos())
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Republish every stored model, then start the publishing timers."""
        result = super().on_activate(state)
        if result != TransitionCallbackReturn.SUCCESS:
            return result
        # Drained first: models() below already holds every update made so far.
        self.core.poll()
        for model in self.core.models().values():
            self._publish_model(model)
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
        except IocWorkerError as exc:
            self._drop('worker_error', str(exc))
            return
        if status == SUBMIT_DUPLICATE:
            self._dropped['duplicate'] = self._dropped.get('duplicate', 0) + 1
        elif status != SUBMIT_QUEUED:
            self._drop(status, f'person {movement.person_id!r}')

    def _publish_model(self, model) -> None:
        """Publish a model on ``models``, and republish any the history would lose."""
        self._latest[model.person_id] = model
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
                    self.get_logger().error(f'cannot publish model {item.person_id}: {exc}',
                                            throttle_duration_sec=LOG_THROTTLE_S)
                    self._latest.pop(item.person_id, None)
                    continue
                self._published += 1
                evicted = self._history.record(item.person_id)
            todo = [self._latest[p] for p in evicted if p in self._latest]

    def _publish_updates(self) -> None:
        """Publish the models the core updated since the last call."""
        if self.core is None:
            return
        for model in self.core.poll():
            self._publish_model(model)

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
            'dropped': str(sum(self._dropped.values())),
        }
        values.update({f'dropped.{k}': str(v) for k, v in sorted(self._dropped.items())})
        values.update({f'model_version.{p}': str(v)
                       for p, v in stats.model_versions.items()})
        values.update({f'problem.{k}': v for k, v in stats.problems.items()})
        warn = stats.n_failed > 0 or bool(stats.problems)
        return DiagnosticStatus(
            level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK,
            name=f'{self.get_fully_qualified_name()}: IOC worker', hardware_id='',
            message=(f'{stats.queue_length} job(s) queued, {len(stats.model_versions)} '
                     f'model(s), {stats.n_failed} failed'),
            values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def _publish_diagnostics(self) -> None:
        """Publish the diagnostic status on ``/diagnostics``."""
        if self.core is None:
            return
        array = DiagnosticArray(status=[self.diagnostic_status()])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)


def main(args: list[str] | None = None) -> None:
    """Run the IOC worker node; configure and activate it unless ``autostart`` is false."""
    rclpy.init(args=args)
    node = IocWorkerNode()
    try:
        if node.autostart:
            started = time.monotonic()
            if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                node.trigger_activate()
                node.get_logger().info(
                    f'active after {time.monotonic() - started:.2f} s')
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError as err:
        if not cut_off_by_shutdown(err, node.context):
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
