"""The nodes' own settings as frozen configs: one field per ROS parameter, dotted by group.

:func:`reach_ros.parameters.declare_config` declares every field (nested groups become
``group.name``) with its one-line description, unit and range; the cores' configs
(``PredictorConfig``, ``AssemblyConfig``) are declared the same way beside these.
"""

from dataclasses import dataclass, field, fields, is_dataclass
import os

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams
from ioc_worker.errors import ArmModelError, IocWorkerError
from ioc_worker.ioc import IocConfig
from ioc_worker.ocp import OcpConfig
from ioc_worker.worker import IocWorkerConfig
from reach_common.settings import check_settings, setting


def _check_groups(config: object, error: type[Exception]) -> None:
    """Check a config's fields and those of its groups, naming a bad one ``group.name``."""
    check_settings(config, error)
    for item in fields(config):
        value = getattr(config, item.name)
        if is_dataclass(value):
            check_settings(value, error, f'{item.name}.')


@dataclass(frozen=True)
class ArmSettings:
    """The arm model of the tracked person(s), de Leva's tables (paper Sec. 3.1)."""

    height_m: float = setting(1.75, 'Body height', unit='m', low=1.0, high=2.5)
    mass_kg: float = setting(75.0, 'Body mass', unit='kg', low=20.0, high=250.0)
    sex: str = setting('M', 'Anthropometric table', choices=('M', 'F'))
    upper_arm_m: float = setting(0.0, 'Measured shoulder-elbow length; 0 = from the height',
                                 unit='m', low=0.0, high=1.0)
    forearm_m: float = setting(0.0, 'Measured elbow-wrist length; 0 = from the height',
                               unit='m', low=0.0, high=1.0)

    def arm_params(self) -> ArmParams:
        """Return the arm model of these settings (raises ArmModelError if implausible)."""
        return arm_params_from_anthropometry(self.height_m, self.mass_kg, self.sex,
                                             upper_arm_m=self.upper_arm_m or None,
                                             forearm_m=self.forearm_m or None)

    def anthropometry(self) -> Anthropometry:
        """Return the anthropometrics of these settings, with the lengths the model uses."""
        return Anthropometry.from_body(self.height_m, self.mass_kg, self.sex,
                                       upper_arm_m=self.upper_arm_m or None,
                                       forearm_m=self.forearm_m or None)


@dataclass(frozen=True)
class TargetSettings:
    """Reach targets known in advance."""

    positions_m: tuple[float, ...] = setting(
        (0.0,), 'Known targets as x1, y1, z1, x2, ... in the world frame; [0.0] = none '
        '(discovered by clustering end points)', unit='m')


@dataclass(frozen=True)
class MarkerSettings:
    """The ``prediction/markers`` topic."""

    every_n: int = setting(2, 'Publish the markers every n-th time the paths go out', low=1)


@dataclass(frozen=True)
class SecondarySettings:
    """The paths and markers, published after the distribution."""

    # RViz draws at 30-60 Hz; paths of every prediction would delay the next pose.
    min_period_s: float = setting(
        0.02, 'Least wall-clock time between two publications of the paths and markers; '
        '0 = with every prediction', unit='s', low=0.0)


@dataclass(frozen=True)
class ModelsSettings:
    """The latched ``models`` subscription."""

    max_persons: int = setting(16, 'Depth of the latched models subscription', low=1,
                               high=10000)


@dataclass(frozen=True)
class DiagnosticsSettings:
    """The ``/diagnostics`` topic."""

    period_s: float = setting(1.0, 'Period of /diagnostics', unit='s', low=0.0, low_open=True)


@dataclass(frozen=True)
class CoalesceSettings:
    """Coalescing of the pose messages that wait while a prediction runs."""

    max_messages: int = setting(
        300, 'Waiting pose messages taken before predicting once, on the newest; 0 = '
        'predict on every sample', low=0)


@dataclass(frozen=True)
class RealtimeSettings:
    """Scheduling of the predictor's threads."""

    priority: int = setting(
        0, "SCHED_FIFO priority of the node's threads, set by main() (needs CAP_SYS_NICE); "
        '0 = normal scheduling', low=0, high=99)


@dataclass(frozen=True)
class InputSettings:
    """Which standard message carries the arm, and the frames it may be in."""

    source: str = setting(
        'poses', 'Arm input: poses (shoulder/elbow/wrist PoseStamped), skeleton (PoseArray), '
        'joint_states (JointState of q1..q3 and the shoulder) or tf (/tf, /tf_static; needs '
        'tf2_msgs)', choices=('poses', 'skeleton', 'joint_states', 'tf'))
    skeleton_joints: tuple[str, ...] = setting(
        ('shoulder', 'elbow', 'wrist'), 'Name of each pose of a skeleton PoseArray, in order; '
        'the poses named shoulder, elbow and wrist are used')
    tf_frames: tuple[str, ...] = setting(('shoulder', 'elbow', 'wrist'),
                                         'TF child frames of the shoulder, elbow and wrist')
    shoulder_position_m: tuple[float, ...] = setting(
        (0.0,), 'Shoulder x, y, z (world frame) of a JointState without shoulder_x/y/z; [0.0] '
        '= the message must hold it', unit='m')
    tracker_frame: str = setting('', 'A second input frame, mapped to the world by '
                                     "frame_to_world; '' = the world frame only")
    frame_to_world: tuple[float, ...] = setting(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), 'Pose of tracker_frame in the world: x, y, z (m), '
        'qx, qy, qz, qw; a /tf_static transform replaces it')


@dataclass(frozen=True)
class PlannerSettings:
    """The outputs a planner reads: trajectories, the elbow-wrist covariance."""

    trajectories: bool = setting(True, 'Publish prediction/trajectory and '
                                       'prediction/joint_trajectory with the paths')


@dataclass(frozen=True)
class OccupancySettings:
    """The ``prediction/occupancy`` voxels (msg_adapters.occupancy)."""

    enabled: bool = setting(True, 'Publish prediction/occupancy (computed on its own thread)')
    radius_m: float = setting(0.06, 'Radius of the upper-arm and forearm capsules', unit='m',
                              low=0.0, low_open=True, high=0.5)
    voxel_m: float = setting(0.04, 'Voxel edge', unit='m', low=0.005, high=0.5)
    threshold: float = setting(0.05, 'Least occupancy probability of a published voxel',
                               low=0.0, low_open=True, high=1.0)
    n_samples: int = setting(2048, 'Quasi-Monte Carlo draws per step', low=16, high=65536)
    step_stride: int = setting(2, 'Use every n-th predicted step (and the last)', low=1)
    max_evaluations: int = setting(4_000_000, 'Voxel-draw tests per cloud at most; a wide '
                                   'distribution gets fewer draws', low=10_000)
    min_period_s: float = setting(0.2, 'Least wall-clock time between two occupancy clouds',
                                  unit='s', low=0.0)
    # The sampling must not take the pose callbacks' core.
    thread_nice: int = setting(10, 'Niceness added to the occupancy thread', low=0, high=19)


@dataclass(frozen=True)
class PredictorNodeConfig:
    """The predictor node's own parameters (the core's are ``PredictorConfig``'s)."""

    person_id: str = setting(
        '', "Person id in converged/2 and prediction/info; '' = the first namespace "
        "component, else 'person'")
    side: str = setting('', "Tracked arm; '' = L for a namespace ending in left, else R",
                        choices=('', 'R', 'L'))
    frame_id: str = setting('world', 'World frame of the poses and the outputs')
    executor: str = setting('events', 'Executor: rclpy.experimental.EventsExecutor or the '
                            'SingleThreadedExecutor', choices=('events', 'single'))
    # A seed in a thread would hold this process's GIL for most of its 0.2-1 s.
    seed_executor: str = setting('process', 'Where target seeds run: a spawned worker '
                                 "process or the core's thread", choices=('process', 'thread'))
    seed_worker_nice: int = setting(10, 'Niceness added to the seed worker process', low=0,
                                    high=19)
    arm: ArmSettings = field(default_factory=ArmSettings)
    targets: TargetSettings = field(default_factory=TargetSettings)
    markers: MarkerSettings = field(default_factory=MarkerSettings)
    secondary: SecondarySettings = field(default_factory=SecondarySettings)
    models: ModelsSettings = field(default_factory=ModelsSettings)
    diagnostics: DiagnosticsSettings = field(default_factory=DiagnosticsSettings)
    coalesce: CoalesceSettings = field(default_factory=CoalesceSettings)
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    input: InputSettings = field(default_factory=InputSettings)
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    occupancy: OccupancySettings = field(default_factory=OccupancySettings)

    def __post_init__(self) -> None:
        """Check every field against its setting (raises ValueError naming it)."""
        _check_groups(self, ValueError)


@dataclass(frozen=True)
class WorkerArmSettings(ArmSettings):
    """The arm of a ``converged/1`` movement, which names none (``converged/2`` does)."""

    side: str = setting('R', 'Arm of a converged/1 movement (converged/2 names its own; a '
                             'left arm is mirrored)', choices=('R', 'L'))


@dataclass(frozen=True)
class WorkerIocSettings:
    """The IOC of each job (paper Sec. 3.3)."""

    n_intervals: int = setting(50, 'OCP shooting intervals', low=5, high=400)
    codegen: bool = setting(True, 'Compile the OCP to C (cached on disk)')
    radii: tuple[float, ...] = setting((0.15, 0.3, 0.45), 'Initial trust-region radii, one '
                                       'upper-level run each', low=0.0, low_open=True)
    max_ocp_per_run: int = setting(150, 'Lower-level OCP solves per run', low=10, high=10000)


@dataclass(frozen=True)
class IocWorkerNodeConfig:
    """The IOC worker node's parameters."""

    model_dir: str = setting('~/.local/share/human_reach_prediction/person_models',
                             'Person model store: <person>.json, pending/, failed/, ledger/')
    max_persons: int = setting(64, 'Persons with a model; also the depth of the latched '
                               'models topic', low=1, high=10000)
    workers: int = setting(1, 'IOC worker processes (one IOC each)', low=1, high=64)
    # An IOC must not take a core from the realtime predictor beside it.
    worker_nice: int = setting(10, 'Niceness added to the IOC worker processes', low=0,
                               high=19)
    population_model_path: str = setting('', 'Population GPR JSON (person_model/2 or '
                                         "WeightGpr data); '' = the paper's IOC start weights")
    autostart: bool = setting(True, 'main() configures and activates the node at start')
    poll_period_s: float = setting(0.2, 'Period of publishing updated models', unit='s',
                                   low=0.01, high=10.0)
    diagnostics_period_s: float = setting(1.0, 'Period of /diagnostics', unit='s', low=0.1,
                                          high=60.0)
    arm: WorkerArmSettings = field(default_factory=WorkerArmSettings)
    ioc: WorkerIocSettings = field(default_factory=WorkerIocSettings)

    def __post_init__(self) -> None:
        """Check every field and the arm model (raises IocWorkerError naming the field)."""
        _check_groups(self, IocWorkerError)
        if not self.ioc.radii:
            raise IocWorkerError('ioc.radii: expected at least one radius, got []')
        try:
            self.arm.arm_params()
        except ArmModelError as err:
            raise IocWorkerError(f'invalid arm.* parameters: {err}') from err

    def worker_config(self) -> IocWorkerConfig:
        """Return the core's config (user paths expanded; one IOC run after another)."""
        ioc = IocConfig(parallel=False, radii=self.ioc.radii,
                        max_ocp_per_run=self.ioc.max_ocp_per_run,
                        ocp=OcpConfig(n_intervals=self.ioc.n_intervals,
                                      codegen=self.ioc.codegen))
        population = self.population_model_path
        return IocWorkerConfig(
            ioc=ioc, workers=self.workers, max_persons=self.max_persons,
            worker_nice=self.worker_nice, side=self.arm.side,
            population_path=os.path.expanduser(population) if population else '')
