"""IOC worker core: converged ProMP means -> IOC -> per-person GPR updates (Sec. 4.3.3).

Each converged movement (``converged/2`` as plain data) is a job: the IOC
(:mod:`ioc_worker.ioc`) explains its mean with weights alpha*, added to the GPR of the
person's arm (:meth:`ioc_worker.person_model.PersonModel.update`) at its start and end
postures. Each job uses its own arm side and anthropometrics; a ``converged/1`` movement
(no arm) uses ``config.side`` and ``arm_params_for``/``anthropometry_for`` instead. IOCs run
in worker processes; GPR updates and persistence on one applier thread, so a caller (a ROS
callback) never waits.

Store layout under ``model_dir``::

    <person_id>.<side>.json     person_model/2, written atomically, never older over newer
    pending/<job_id>.json       ioc_job/1: accepted, not yet applied (written FIRST)
    failed/<job_id>.json        ioc_failed/1: the job (or the unreadable file) and the error
    ledger/<person_id>.<side>.json   ioc_ledger/1: job id -> model version that applied it
    quarantine/<stem>.v<N>.<UTC time>.json   a corrupt or unreadable model or ledger, kept
    .worker.lock                the worker's exclusive lock (ioc_worker.store_guard)

Job ids are ``<person_id>.<side>__t<target_id>__<stamp in ns>`` (``<person_id>__t...``
for a ``converged/1`` movement), so a replayed movement
(TRANSIENT_LOCAL) keeps its id. Completion writes the ledger entry, the model, then deletes
the pending file; a job is applied when its ledger version is <= the stored model's, so a
crash between steps either reruns the job or just deletes its pending file (nothing lost,
nothing applied twice). Failed jobs and unreadable pending files go to ``failed/``, never
retried.

History is never lost: a model or ledger file that cannot be read is moved to
``quarantine/``, not overwritten, and a person's next model continues from the highest
version seen (models, ledgers, quarantine). A second worker on the folder refuses to start.
A write that fails (disk full) is retried every ``store_retry_s`` with the IOC result kept
in memory (:attr:`IocWorkerStats.store_error`); a folder that cannot be written at start
leaves the worker read-only (:attr:`IocWorkerStats.read_only`): it serves the stored
models and refuses jobs until the folder is writable again.
"""

from __future__ import annotations

from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
import math
import multiprocessing
import os
from pathlib import Path
import queue
import signal
import threading
import time
import traceback
from typing import Any, Callable, Mapping

import numpy as np

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams
from ioc_worker.converged import ConvergedMovement
from ioc_worker.errors import (
    ConvergedError, GprFitError, IocJobError, IocWorkerError, PersonModelError,
)
from ioc_worker.gpr import N_COSTS, N_INPUTS, WeightGpr
from ioc_worker.ioc import InverseOptimalControl, IocConfig, observed_reach
from ioc_worker.model_store import load_person_models, save_person_model
from ioc_worker.person_model import model_key, PersonModel, SCHEMAS as PERSON_MODEL_SCHEMAS
from ioc_worker.store_guard import (
    NOT_WRITABLE, quarantine_file, quarantined_versions, StoreLock, StoreReadOnlyError,
    version_in_text,
)
from reach_common.json_checks import finite_number, load_json, non_negative_int, stamp_seconds
from reach_common.persistence import atomic_write_json, fsync_path
from reach_common.processes import die_with_parent
from reach_common.settings import check_settings, setting

JOB_SCHEMA = 'ioc_job/1'
FAILED_SCHEMA = 'ioc_failed/1'
LEDGER_SCHEMA = 'ioc_ledger/1'
MAX_FILE_BYTES = 5_000_000
# Chars of an unreadable pending file kept in its failed/ record.
MAX_QUARANTINED_CHARS = 4096

SUBMIT_QUEUED = 'queued'
SUBMIT_DUPLICATE = 'duplicate'
SUBMIT_TOO_MANY_PERSONS = 'too_many_persons'


@dataclass(frozen=True)
class IocWorkerConfig:
    """Settings of the IOC worker core.

    ``ioc.parallel`` should be False: jobs already run in worker processes.
    ``population_path`` is read by :func:`population_from_file`.
    """

    ioc: IocConfig = setting(description='IOC settings of each job',
                             default_factory=lambda: IocConfig(parallel=False))
    workers: int = setting(1, 'Worker processes of the own pool (ignored with an injected '
                              'executor)', low=1)
    max_persons: int = setting(64, 'Persons the worker keeps models of; jobs of further '
                                   'persons are refused', low=1)
    side: str = setting('R', 'The arm of a converged/1 movement (converged/2 names its '
                             'own); a left arm is mirrored', choices=('R', 'L'))
    population_path: str = setting('', 'JSON file of the population model (empty: the '
                                       "paper's IOC start weights)")
    max_attempts: int = setting(2, 'Runs of a job whose worker process died before it '
                                   'counts as failed', low=1)
    # Long IOCs must not take a core from the predictor.
    worker_nice: int = setting(10, 'Niceness added to the worker processes of the own pool',
                               low=0, high=19)
    store_retry_s: float = setting(2.0, 'Wait before a failed model-store write (disk full) '
                                        'is retried', unit='s', low=0.0, low_open=True)

    def __post_init__(self) -> None:
        """Check the settings; raise :class:`IocWorkerError` naming the first bad one."""
        check_settings(self, IocWorkerError)


@dataclass(frozen=True)
class IocWorkerStats:
    """A snapshot of the worker's state, for diagnostics.

    Attributes
    ----------
    queue_length : int
        Accepted jobs not yet applied or failed (running ones included).
    n_submitted, n_resumed, n_applied, n_failed, n_duplicate, n_rejected, n_retried : int
        Jobs submitted, resumed from ``pending/``, applied, failed, duplicate, refused (too
        many persons), rerun after their worker process died.
    last_ioc_wall_time_s, last_dtw_m, last_averaged_dtw_m, last_latency_s : float
        Of the last applied job (NaN before): IOC wall time, eq. 8 DTW, averaged DTW, and
        acceptance-to-model latency (s).
    last_applied_wall_s : float
        Unix time (s) the last job's model was stored (NaN before the first).
    last_error : str
        The last job failure, empty if none.
    problems : dict of str to str
        Files skipped at start (unreadable models, corrupt pending jobs) and why.
    store_error : str
        The last failed write to the store, empty once a write succeeds again; the results
        it held wait in memory and are retried (``n_store_retries``).
    read_only : str
        Why the store cannot be written (jobs are refused), empty if it can.
    """

    queue_length: int
    n_submitted: int
    n_resumed: int
    n_applied: int
    n_failed: int
    n_duplicate: int
    n_rejected: int
    n_retried: int
    last_ioc_wall_time_s: float
    last_dtw_m: float
    last_averaged_dtw_m: float
    last_latency_s: float
    last_error: str
    model_versions: dict[str, int]
    problems: dict[str, str]
    last_applied_wall_s: float = math.nan
    store_error: str = ''
    n_store_retries: int = 0
    read_only: str = ''


# --------------------------------------------------------------------------- jobs


def job_id_for(person_id: str, target_id: int, stamp_s: float,
               side: str | None = None) -> str:
    """Return the job id of a movement: ``<person_id>.<side>__t<target_id>__<stamp in ns>``.

    ``side`` None (a ``converged/1`` movement) leaves out ``.<side>``.
    """
    owner = person_id if side is None else model_key(person_id, side)
    # Range-checked first: a stamp of 1e300 s would overflow the integer ns.
    target = non_negative_int(target_id, 'target_id', IocJobError)
    stamp = stamp_seconds(stamp_s, 'stamp', IocJobError)
    return f'{owner}__t{target}__{int(round(stamp * 1e9))}'


def movement_from_job_data(data: Any) -> ConvergedMovement:
    """Return ``data`` (a movement or its ``converged/1`` dict) as a validated movement.

    Also guards files read back from ``pending/``. Raises :class:`IocJobError`.
    """
    if isinstance(data, ConvergedMovement):
        return data
    try:
        return ConvergedMovement.from_dict(data)
    except ConvergedError as exc:
        raise IocJobError(f'invalid converged movement: {exc}') from exc


def _check_job(data: Any, file_stem: str) -> dict[str, Any]:
    """Validate a job read back from ``pending/``; its id must match the file name."""
    if not isinstance(data, dict) or data.get('schema') != JOB_SCHEMA:
        found = data.get('schema') if isinstance(data, dict) else type(data).__name__
        raise IocJobError(f'expected a {JOB_SCHEMA} object, got {found!r}')
    converged = movement_from_job_data(data.get('converged'))
    job_id = job_id_for(converged.person_id, converged.target_id, converged.stamp_s,
                        converged.side)
    if data.get('job_id') != job_id or file_stem != job_id:
        raise IocJobError(f'expected job id {job_id!r} (from the movement) in the file and its '
                          f'name, got {data.get("job_id")!r} in {file_stem!r}')
    attempt = data.get('attempt', 0)
    received = data.get('received_wall_s', 0.0)
    return {'schema': JOB_SCHEMA, 'job_id': job_id, 'person_id': converged.person_id,
            'target_id': converged.target_id, 'stamp': converged.stamp_s,
            'received_wall_s': finite_number(received, 'received_wall_s', IocJobError, 0.0),
            'attempt': non_negative_int(attempt, 'attempt', IocJobError),
            'converged': converged.to_dict()}


# --------------------------------------------------------------------------- files


def _read_json(path: Path) -> Any:
    """Read a JSON file of at most :data:`MAX_FILE_BYTES` (raises OSError or ValueError).

    Strictly (:func:`reach_common.json_checks.load_json`): a nesting too deep for the
    parser is an :class:`IocJobError`, not a RecursionError.
    """
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise IocJobError(f'expected at most {MAX_FILE_BYTES} bytes, got {size}')
    return load_json(path.read_bytes(), MAX_FILE_BYTES, IocJobError)


def _remove(path: Path) -> None:
    """Delete a file durably; a missing file is fine."""
    try:
        path.unlink()
    except FileNotFoundError:
        return
    fsync_path(path.parent)


def population_from_file(path: str | os.PathLike) -> WeightGpr:
    """Load the population model from a JSON file.

    Either a ``person_model/2`` (or ``/1``) record (its embedded population) or
    ``WeightGpr.to_dict()`` output ``{"inputs_rad": [[6]...], "outputs": [[5]...], "kernel": {...},
    "prior_weights": [5]}``; without ``kernel`` the hyperparameters are fitted by marginal
    likelihood. Raises :class:`IocWorkerError` if missing, unreadable or neither form.
    """
    try:
        data = _read_json(Path(path))
        extra: dict[str, Any] = {}
        if isinstance(data, dict) and data.get('schema') in PERSON_MODEL_SCHEMAS:
            return PersonModel.from_dict(data).population
        if not isinstance(data, dict):
            raise PersonModelError(f'expected a JSON object, got {type(data).__name__}')
        if data.get('kernel') is not None:
            extra.update(kernel=data['kernel'], optimize=False)
        if data.get('prior_weights') is not None:
            extra['prior_weights'] = data['prior_weights']
        x = np.reshape(np.asarray(data.get('inputs_rad', []), dtype=float), (-1, N_INPUTS))
        alpha = np.reshape(np.asarray(data.get('outputs', []), dtype=float), (-1, N_COSTS))
        return WeightGpr(**extra).fit(x, alpha)
    except (OSError, ValueError, TypeError, GprFitError) as exc:
        raise IocWorkerError(f'cannot load the population model from {path}: '
                             f'{type(exc).__name__}: {exc}') from exc


# --------------------------------------------------------------------------- worker process

# Per-process IOC solvers by (arm, settings): building an OCP is slow, so reuse them.
_SOLVERS: dict[str, InverseOptimalControl] = {}
_MAX_SOLVERS = 8


def run_ioc_job(converged: Mapping[str, Any], params: ArmParams, side: str,
                config: IocConfig) -> dict[str, Any]:
    """Run the IOC of one converged movement in this process (Sec. 3.2.3 on Sec. 4.3.3).

    ``converged`` is validated ``converged/2`` content whose samples are the whole reach
    (onset to end); ``side`` is 'R' or 'L'. Returns a dict: ``alpha`` (5, BASIC_COSTS order,
    sums to 1), ``dtw_m``, ``averaged_dtw_m``, ``n_ocp``, ``ioc_wall_time_s``,
    ``job_wall_time_s``, ``worker_pid``.
    """
    started = time.perf_counter()
    samples = converged['samples']
    t_s = np.asarray(samples['t'], dtype=float)
    n = t_s.shape[0]
    reach = observed_reach(t_s - t_s[0], np.asarray(samples['shoulder'], dtype=float),
                           np.asarray(samples['elbow'], dtype=float),
                           np.asarray(samples['wrist'], dtype=float), side, params,
                           window=(0, n - 1))
    key = repr((params, config))
    solver = _SOLVERS.get(key)
    if solver is None:
        if len(_SOLVERS) >= _MAX_SOLVERS:
            _SOLVERS.pop(next(iter(_SOLVERS))).close()
        solver = _SOLVERS[key] = InverseOptimalControl(params, config)
    result = solver.solve(reach)
    return {'alpha': [float(a) for a in result.alpha], 'dtw_m': float(result.dtw_m),
            'averaged_dtw_m': float(result.averaged_dtw_m), 'n_ocp': int(result.n_ocp),
            'ioc_wall_time_s': float(result.wall_time_s),
            'job_wall_time_s': time.perf_counter() - started, 'worker_pid': os.getpid()}


def _start_worker_process(nice: int, parent_pid: int | None = None) -> None:
    """Set up a worker process: dies with its parent, lower priority, Ctrl-C ignored."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if nice > 0:
        os.nice(nice)


def default_arm_params(person_id: str) -> ArmParams:
    """Return de Leva's arm of a 1.75 m, 75 kg man for any person (no anthropometry)."""
    return arm_params_from_anthropometry()


def job_arm(movement: ConvergedMovement, side: str,
            arm_params_for: Callable[[str], ArmParams]) -> tuple[str, ArmParams]:
    """Return the side and arm model a job's IOC uses: the movement's, else the defaults.

    A ``converged/2`` movement names its arm side and anthropometrics; a ``converged/1``
    one does not, so ``side`` and ``arm_params_for(person_id)`` stand in for them.
    """
    if movement.side is None:
        return side, arm_params_for(movement.person_id)
    return movement.side, movement.anthropometry.arm_params()


# --------------------------------------------------------------------------- core


class IocWorkerCore:
    """Turn converged movements into per-person GPR updates, persistently (Sec. 4.3.3).

    Parameters
    ----------
    model_dir : path-like
        Store folder (see module docstring); created if missing.
    arm_params_for : callable, optional
        ``arm_params_for(person_id) -> ArmParams`` of a ``converged/1`` movement (a
        ``converged/2`` one carries its own); called on the caller's and the applier
        thread, so thread-safe and cheap. Default :func:`default_arm_params`.
    anthropometry_for : callable, optional
        ``anthropometry_for(person_id) -> Anthropometry`` recorded in the new model of a
        ``converged/1`` movement's arm; default de Leva's 1.75 m, 75 kg man with the
        lengths of ``arm_params_for``.
    executor : concurrent.futures.Executor, optional
        Runs :func:`run_ioc_job`, not on the caller's thread. Default: an own spawn-context
        ``ProcessPoolExecutor`` shut down by :meth:`close`; an injected one is left running.

    Notes
    -----
    At start the core loads all stored models, quarantines unreadable pending files
    (:attr:`IocWorkerStats.problems`) and resumes the other pending jobs. The own pool spawns
    (no fork of threads or DDS), so scripts need the ``if __name__ == '__main__':`` guard;
    without it jobs stay pending (:attr:`IocWorkerStats.last_error`).
    """

    def __init__(self, model_dir: str | os.PathLike, config: IocWorkerConfig | None = None,
                 arm_params_for: Callable[[str], ArmParams] | None = None,
                 executor: Executor | None = None,
                 anthropometry_for: Callable[[str], Anthropometry] | None = None) -> None:
        """Load the store, start the applier thread and resume pending jobs."""
        self.config = IocWorkerConfig() if config is None else config
        self.model_dir = Path(model_dir)
        self._pending_dir = self.model_dir / 'pending'
        self._failed_dir = self.model_dir / 'failed'
        self._ledger_dir = self.model_dir / 'ledger'
        self._store_lock: StoreLock | None = None
        self._read_only = ''
        self._take_store()
        self._arm_params_for = default_arm_params if arm_params_for is None else arm_params_for
        self._anthropometry_for = anthropometry_for
        self._population = (population_from_file(self.config.population_path)
                            if self.config.population_path
                            else WeightGpr().fit(np.empty((0, N_INPUTS)),
                                                 np.empty((0, N_COSTS))))
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        models, problems = load_person_models(self.model_dir)
        self._models: dict[str, PersonModel] = models
        self._problems: dict[str, str] = dict(problems)
        # The highest version each model ever had (models, ledgers, quarantine): a new
        # model of a quarantined key continues from there.
        self._version_floor: dict[str, int] = quarantined_versions(self.model_dir)
        for name in problems:
            self._quarantine_model_file(self.model_dir / name, problems[name])
        self._ledgers: dict[str, dict[str, int]] = {}
        self._load_ledgers()
        self._store_error = ''
        self._store_retries = 0
        self._deferred: list[tuple[float, dict[str, Any], dict[str, Any]]] = []
        self._in_flight: dict[str, dict[str, Any]] = {}
        self._updates: list[PersonModel] = []
        self._counts = dict.fromkeys(('submitted', 'resumed', 'applied', 'failed',
                                      'duplicate', 'rejected', 'retried'), 0)
        self._last = {'ioc_wall_time_s': math.nan, 'dtw_m': math.nan,
                      'averaged_dtw_m': math.nan, 'latency_s': math.nan,
                      'applied_wall_s': math.nan}
        self._last_error = ''
        self._closed = False
        self._owns_executor = executor is None
        self._executor = self._new_executor() if executor is None else executor
        self._results: queue.Queue = queue.Queue()
        self._applier = threading.Thread(target=self._apply_loop, name='ioc_worker_applier',
                                         daemon=True)
        self._applier.start()
        if not self._read_only:
            self._resume_pending()

    # ------------------------------------------------------------------ public API

    def submit(self, converged: Any) -> str:
        """Accept a converged movement: persist it as a pending job, then start its IOC.

        ``converged`` is a movement or its ``converged/2`` (or ``/1``) dict. Returns
        ``'queued'``, ``'duplicate'`` (already pending, applied or failed: nothing done) or
        ``'too_many_persons'`` (a new arm beyond ``config.max_persons`` models: refused). Raises
        :class:`IocJobError` (malformed movement), :class:`StoreReadOnlyError` (the store
        cannot be written) or :class:`IocWorkerError` (closed). A job whose pending file
        cannot be written (disk full) runs from memory and is reported in ``store_error``.
        """
        movement = movement_from_job_data(converged)
        job_id = job_id_for(movement.person_id, movement.target_id, movement.stamp_s,
                            movement.side)
        job = {'schema': JOB_SCHEMA, 'job_id': job_id, 'person_id': movement.person_id,
               'target_id': movement.target_id, 'stamp': movement.stamp_s,
               'received_wall_s': time.time(), 'attempt': 0, 'converged': movement.to_dict()}
        # Models are kept per person and arm: the key is the model's.
        person_id = self._model_of(job)
        if self._read_only and not self._retake_store():
            raise StoreReadOnlyError(f'job {job_id} refused: {self._read_only}')
        with self._lock:
            if self._closed:
                raise IocWorkerError('the IOC worker core is closed')
            if self._known(job_id, person_id):
                self._counts['duplicate'] += 1
                return SUBMIT_DUPLICATE
            persons = set(self._models) | {self._model_of(j) for j in self._in_flight.values()}
            if person_id not in persons and len(persons) >= self.config.max_persons:
                self._counts['rejected'] += 1
                return SUBMIT_TOO_MANY_PERSONS
            try:
                # Persisted before anything runs: a crash from here on loses nothing.
                atomic_write_json(self._pending_dir / f'{job_id}.json', job, indent=None)
            except OSError as exc:
                # Disk full: the job runs from memory (after a crash the latched movement
                # comes again); the model write is retried until it succeeds.
                self._store_error = f'cannot persist job {job_id}: {exc}'
            except (ValueError, TypeError) as exc:
                raise IocWorkerError(f'cannot persist job {job_id}: {exc}') from exc
            self._in_flight[job_id] = job
            self._counts['submitted'] += 1
        self._dispatch(job)
        return SUBMIT_QUEUED

    def poll(self) -> list[PersonModel]:
        """Return the models updated since the last call, oldest first."""
        with self._lock:
            updates, self._updates = self._updates, []
        return updates

    def models(self) -> dict[str, PersonModel]:
        """Return the current model of every person's arm, by key (``<person_id>.<side>``)."""
        with self._lock:
            return dict(self._models)

    def stats(self) -> IocWorkerStats:
        """Return a snapshot of queue, counts, last IOC figures and model versions."""
        with self._lock:
            return IocWorkerStats(
                queue_length=len(self._in_flight),
                n_submitted=self._counts['submitted'], n_resumed=self._counts['resumed'],
                n_applied=self._counts['applied'], n_failed=self._counts['failed'],
                n_duplicate=self._counts['duplicate'], n_rejected=self._counts['rejected'],
                n_retried=self._counts['retried'],
                last_ioc_wall_time_s=self._last['ioc_wall_time_s'],
                last_dtw_m=self._last['dtw_m'],
                last_averaged_dtw_m=self._last['averaged_dtw_m'],
                last_latency_s=self._last['latency_s'], last_error=self._last_error,
                model_versions={p: m.version for p, m in sorted(self._models.items())},
                problems=dict(self._problems),
                last_applied_wall_s=self._last['applied_wall_s'],
                store_error=self._store_error, n_store_retries=self._store_retries,
                read_only=self._read_only)

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no job is queued or running; return False on timeout."""
        with self._changed:
            return self._changed.wait_for(lambda: not self._in_flight, timeout=timeout_s)

    def close(self) -> None:
        """Stop accepting jobs; shut down the own pool; stop the applier thread.

        Running IOCs finish and are applied; queued jobs are cancelled and stay in
        ``pending/`` for the next start. An injected executor is left running.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._owns_executor:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._results.put(None)
        self._applier.join()
        if self._store_lock is not None:
            self._store_lock.release()
            self._store_lock = None

    # ------------------------------------------------------------------ internals

    def _take_store(self) -> None:
        """Create the store's folders and take its lock; a store not writable is read-only.

        Raises :class:`IocWorkerError` if another worker holds the lock, or if the folder
        cannot be created at all.
        """
        try:
            for folder in (self._pending_dir, self._failed_dir, self._ledger_dir):
                folder.mkdir(parents=True, exist_ok=True)
            self._store_lock = StoreLock(self.model_dir)
        except StoreReadOnlyError as exc:
            self._read_only = str(exc)
            return
        except OSError as exc:
            if exc.errno in NOT_WRITABLE and self.model_dir.is_dir():
                self._read_only = f'cannot write {self.model_dir}: {exc.strerror}'
                return
            raise IocWorkerError(f'cannot create the model store in {self.model_dir}: '
                                 f'{exc}') from exc
        self._read_only = ''

    def _retake_store(self) -> bool:
        """Try again to make a read-only store writable; resume its jobs if it now is."""
        try:
            self._take_store()
        except IocWorkerError as exc:
            self._read_only = str(exc)
        if self._read_only:
            return False
        self._resume_pending()
        return True

    def _quarantine_model_file(self, path: Path, reason: str) -> None:
        """Move a model file that cannot be loaded to ``quarantine/``; keep its version."""
        if self._read_only or path.parent != self.model_dir or not path.exists():
            return
        try:
            version = version_in_text(path.read_bytes()[:MAX_FILE_BYTES])
        except OSError:
            version = None
        stem = path.stem
        if version is not None:
            self._version_floor[stem] = max(self._version_floor.get(stem, 0), version)
        try:
            moved = quarantine_file(self.model_dir, path, stem, version)
        except OSError as exc:
            self._problems[path.name] = f'{reason}; not moved to quarantine: {exc}'
            return
        self._problems[path.name] = f'{reason}; moved to {moved.relative_to(self.model_dir)}'

    def _model_of(self, job: dict[str, Any]) -> str:
        """Return the key of the model a job updates (its arm, else ``config.side``)."""
        return model_key(job['person_id'], job['converged'].get('side') or self.config.side)

    def _new_executor(self) -> Executor:
        """Build the own process pool (spawn: no forked copies of threads or ROS state)."""
        return ProcessPoolExecutor(max_workers=self.config.workers,
                                   mp_context=multiprocessing.get_context('spawn'),
                                   initializer=_start_worker_process,
                                   initargs=(self.config.worker_nice, os.getpid()))

    def _known(self, job_id: str, person_id: str) -> bool:
        """Return whether a job is in flight, applied or failed (call with the lock)."""
        if job_id in self._in_flight or (self._failed_dir / f'{job_id}.json').exists():
            return True
        return self._applied(job_id, person_id)

    def _applied(self, job_id: str, person_id: str) -> bool:
        """Return whether the current model of the person holds the job."""
        version = self._ledgers.get(person_id, {}).get(job_id)
        model = self._models.get(person_id)
        return version is not None and model is not None and version <= model.version

    def _load_ledgers(self) -> None:
        """Read ``ledger/``; drop entries of versions that never got stored (a crash).

        A corrupt ledger goes to ``quarantine/`` (it would be overwritten by the next job).
        """
        for path in sorted(self._ledger_dir.glob('*.json')):
            try:
                data = _read_json(path)
                if (not isinstance(data, dict) or data.get('schema') != LEDGER_SCHEMA
                        or data.get('person_id') != path.stem
                        or not isinstance(data.get('applied'), dict)):
                    raise IocJobError(f'expected a {LEDGER_SCHEMA} object of {path.stem!r}')
                applied = {str(k): non_negative_int(v, f'applied[{k!r}]', IocJobError)
                           for k, v in data['applied'].items()}
            except (OSError, ValueError, TypeError) as exc:
                reason = f'{type(exc).__name__}: {exc}'
                self._problems[f'ledger/{path.name}'] = reason
                if not self._read_only:
                    try:
                        moved = quarantine_file(self.model_dir, path, f'ledger.{path.stem}',
                                                None)
                        self._problems[f'ledger/{path.name}'] = (
                            f'{reason}; moved to {moved.relative_to(self.model_dir)}')
                    except OSError as move_error:
                        self._problems[f'ledger/{path.name}'] = (
                            f'{reason}; not moved to quarantine: {move_error}')
                continue
            # An older store's ledger/<person_id>.json is that person's right arm.
            key = path.stem if path.stem[-2:] in ('.R', '.L') else model_key(path.stem, 'R')
            model = self._models.get(key)
            stored = -1 if model is None else model.version
            if applied:
                self._version_floor[key] = max(self._version_floor.get(key, 0),
                                               max(applied.values()), stored)
            self._ledgers[key] = {k: v for k, v in applied.items() if v <= stored}

    def _resume_pending(self) -> None:
        """Resume pending jobs left by a stopped or killed worker; quarantine bad files."""
        # Temp files of writes killed before their rename (this worker holds the lock: no
        # other writer's); they were never read.
        for folder in (self._pending_dir, self._ledger_dir, self.model_dir):
            for stale in folder.glob('.*.tmp'):
                stale.unlink(missing_ok=True)
        for path in sorted(self._pending_dir.glob('*.json')):
            try:
                job = _check_job(_read_json(path), path.stem)
            except (OSError, ValueError) as exc:
                self._quarantine(path, f'{type(exc).__name__}: {exc}')
                continue
            with self._lock:
                done = self._known(job['job_id'], self._model_of(job))
                if not done:
                    self._in_flight[job['job_id']] = job
                    self._counts['resumed'] += 1
            if done:
                # The model (or failed/) holds it already: the crash came after that.
                _remove(path)
                continue
            self._dispatch(job)

    def _quarantine(self, path: Path, reason: str) -> None:
        """Move an unreadable pending file to ``failed/`` with the reason; go on."""
        self._problems[f'pending/{path.name}'] = reason
        try:
            content = path.read_bytes()[:MAX_QUARANTINED_CHARS].decode('utf-8', 'replace')
        except OSError:
            content = ''
        record = {'schema': FAILED_SCHEMA, 'job_id': path.stem, 'error': reason,
                  'failed_wall_s': time.time(), 'content': content, 'job': None}
        try:
            atomic_write_json(self._failed_dir / f'{path.stem}.json', record)
            _remove(path)
        except OSError as exc:
            self._problems[f'pending/{path.name}'] = f'{reason}; not moved: {exc}'

    def _dispatch(self, job: dict[str, Any]) -> None:
        """Start the IOC of a job; its result goes to the applier thread."""
        executor = self._executor
        try:
            side, params = job_arm(movement_from_job_data(job['converged']), self.config.side,
                                   self._arm_params_for)
            future = executor.submit(run_ioc_job, job['converged'], params, side,
                                     self.config.ioc)
        except (BrokenProcessPool, RuntimeError) as exc:
            # Shut down or broken pool: the job stays pending for the next start.
            self._leave_pending(job, f'{type(exc).__name__}: {exc}')
            return
        except (ValueError, TypeError) as exc:
            failed: Future = Future()
            failed.set_exception(exc)
            future = failed
        future.add_done_callback(
            lambda done, job=job, executor=executor: self._results.put((job, done, executor)))

    def _leave_pending(self, job: dict[str, Any], reason: str) -> None:
        """Give up on a job for this run only: it stays in ``pending/``."""
        with self._changed:
            self._in_flight.pop(job['job_id'], None)
            self._last_error = f'{job["job_id"]} left pending: {reason}'
            self._changed.notify_all()

    def _apply_loop(self) -> None:
        """Apply finished jobs one at a time (one writer per person model)."""
        while True:
            with self._lock:
                due = min((d[0] for d in self._deferred), default=None)
            try:
                timeout = None if due is None else max(0.0, due - time.monotonic())
                item = self._results.get(timeout=timeout)
            except queue.Empty:
                self._retry_deferred()
                continue
            if item is None:
                return
            job, future, executor = item
            try:
                self._finish(job, future, executor)
            except Exception as exc:  # noqa: BLE001 - one bad job must not stop the worker
                self._fail(job, exc)

    def _retry_deferred(self) -> None:
        """Retry the store writes whose time has come (their IOC results were kept)."""
        now = time.monotonic()
        with self._lock:
            ready = [d for d in self._deferred if d[0] <= now]
            self._deferred = [d for d in self._deferred if d[0] > now]
        for _, job, result in ready:
            try:
                self._apply(job, result)
            except Exception as exc:  # noqa: BLE001 - one bad job must not stop the worker
                self._fail(job, exc)

    def _finish(self, job: dict[str, Any], future: Future, executor: Executor) -> None:
        """Handle one finished IOC: cancelled, crashed, failed or done."""
        if future.cancelled():
            self._leave_pending(job, 'cancelled at shutdown')
            return
        error = future.exception()
        if isinstance(error, BrokenProcessPool):
            self._retry_broken(job, error, executor)
            return
        if error is not None and not isinstance(error, Exception):
            # KeyboardInterrupt or SystemExit in an injected executor: not the job's fault.
            self._leave_pending(job, f'interrupted: {type(error).__name__}')
            return
        if error is not None:
            self._fail(job, error)
            return
        self._apply(job, future.result())

    def _retry_broken(self, job: dict[str, Any], error: BaseException,
                      broken: Executor) -> None:
        """Rerun a job whose worker process died, on a fresh pool, a few times."""
        job = dict(job, attempt=job.get('attempt', 0) + 1)
        if job['attempt'] >= self.config.max_attempts:
            self._fail(job, error)
            return
        with self._lock:
            closed = self._closed
            self._counts['retried'] += 1
            # All jobs of a broken pool fail at once: replace it only once.
            if self._owns_executor and not closed and self._executor is broken:
                self._executor.shutdown(wait=False, cancel_futures=False)
                self._executor = self._new_executor()
        if closed or not self._owns_executor:
            self._leave_pending(job, f'{type(error).__name__}: {error}')
            return
        atomic_write_json(self._pending_dir / f'{job["job_id"]}.json', job,
                          indent=None)
        self._dispatch(job)

    def _apply(self, job: dict[str, Any], result: dict[str, Any]) -> None:
        """Add one IOC result to the person's GPR; persist ledger, model; drop pending."""
        person_id, job_id = self._model_of(job), job['job_id']
        converged = job['converged']
        with self._lock:
            model = self._models.get(person_id)
            applied = self._applied(job_id, person_id)
        if applied:
            _remove(self._pending_dir / f'{job_id}.json')
            self._done(job_id)
            return
        if model is None:
            # Sec. 4.3.3: a new person's arm starts from the population (version 0) ...
            model = self._new_model(job)
            # ... numbered after any version it had before (quarantined): predictors drop
            # a model whose version is not above the one they hold.
            model.version = max(model.version, self._version_floor.get(person_id, 0))
        updated = model.update(converged['q_start'], converged['q_end'], result['alpha'],
                               stamp=job['stamp'])
        ledger = dict(self._ledgers.get(person_id, {}))
        ledger[job_id] = updated.version
        try:
            self._persist(person_id, job_id, updated, ledger)
        except OSError as exc:
            # Disk full or the like: keep the result, retry later; nothing half-written
            # is ever read back (atomic writes), and the job stays in flight.
            with self._changed:
                self._store_error = f'{job_id}: {type(exc).__name__}: {exc}'
                self._store_retries += 1
                self._deferred.append((time.monotonic() + self.config.store_retry_s, job,
                                       result))
            return
        with self._changed:
            self._store_error = ''
            self._models[person_id] = updated
            self._ledgers[person_id] = ledger
            self._updates.append(updated)
            self._counts['applied'] += 1
            now = time.time()
            self._last.update(ioc_wall_time_s=result['ioc_wall_time_s'],
                              dtw_m=result['dtw_m'], averaged_dtw_m=result['averaged_dtw_m'],
                              latency_s=now - job['received_wall_s'], applied_wall_s=now)
            self._in_flight.pop(job_id, None)
            self._changed.notify_all()

    def _persist(self, key: str, job_id: str, updated: PersonModel,
                 ledger: dict[str, int]) -> None:
        """Write a job's ledger entry and model, then drop its pending file (raises OSError)."""
        path = self.model_dir / f'{key}.json'
        try:
            stored = _read_json(path)
            unreadable = not (isinstance(stored, dict) and isinstance(stored.get('version'), int))
        except FileNotFoundError:
            unreadable = False
        except (OSError, ValueError):
            unreadable = True
        if unreadable:
            # Corrupted since the start: kept aside, never overwritten.
            self._quarantine_model_file(path, f'unreadable before version {updated.version}')
        # Order matters (module docstring): ledger intent, model, then the pending file.
        atomic_write_json(self._ledger_dir / f'{key}.json',
                          {'schema': LEDGER_SCHEMA, 'person_id': key, 'applied': ledger})
        if not save_person_model(self.model_dir, updated):
            raise IocWorkerError(
                f'{path} holds a version >= {updated.version}: another process writes this '
                f'store')
        _remove(self._pending_dir / f'{job_id}.json')

    def _new_model(self, job: dict[str, Any]) -> PersonModel:
        """Return version 0 of the model of a job's person and arm, with its arm."""
        movement = movement_from_job_data(job['converged'])
        side, params = job_arm(movement, self.config.side, self._arm_params_for)
        anthropometry = movement.anthropometry
        if anthropometry is None and self._anthropometry_for is not None:
            anthropometry = self._anthropometry_for(movement.person_id)
        upper_arm_m, forearm_m = params.lengths_m
        return PersonModel.new(movement.person_id, self._population, upper_arm_m, forearm_m,
                               stamp=job['stamp'], side=side, anthropometry=anthropometry)

    def _done(self, job_id: str) -> None:
        """Forget a job that needed nothing more."""
        with self._changed:
            self._in_flight.pop(job_id, None)
            self._changed.notify_all()

    def _fail(self, job: dict[str, Any], error: BaseException) -> None:
        """Keep a failed job under ``failed/`` with its error; drop it from ``pending/``."""
        text = f'{type(error).__name__}: {error}'
        record = {'schema': FAILED_SCHEMA, 'job_id': job['job_id'], 'error': text,
                  'traceback': ''.join(traceback.format_exception(error))[-8000:],
                  'failed_wall_s': time.time(), 'content': '', 'job': job}
        try:
            atomic_write_json(self._failed_dir / f'{job["job_id"]}.json', record)
            _remove(self._pending_dir / f'{job["job_id"]}.json')
        except (OSError, ValueError) as exc:
            text = f'{text} (kept pending: {exc})'
        with self._changed:
            self._counts['failed'] += 1
            self._last_error = f'{job["job_id"]}: {text}'
            self._in_flight.pop(job['job_id'], None)
            self._changed.notify_all()
