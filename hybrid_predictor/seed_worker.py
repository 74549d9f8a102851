"""Composite-model seeds in an executor's worker process (Sec. 4.3.1).

A seed holds the GIL for most of its 0.2-1 s; run in a worker process (one seeder kept per
worker) it leaves the per-sample path alone. Every function here is a picklable task or
initializer of a :class:`concurrent.futures.ProcessPoolExecutor`.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.seeding import CompositeModelSeeder, SeedConfig
from hybrid_predictor.segmentation import Posture
from ioc_worker.arm_model import ArmParams
from reach_common.processes import die_with_parent


# The seeder of this process when it is a seed worker: [(key, seeder)].
_WORKER_SEEDER: list[tuple[bytes, CompositeModelSeeder]] = []


def worker_seeder(arm_params: ArmParams, config: SeedConfig) -> CompositeModelSeeder:
    """Return this process's seeder for an arm and config, built on first use and kept.

    For seed workers (:func:`seed_in_worker`, :func:`prepare_worker_seeder`).
    """
    key = pickle.dumps((arm_params, config))
    if not _WORKER_SEEDER or _WORKER_SEEDER[0][0] != key:
        _WORKER_SEEDER[:] = [(key, CompositeModelSeeder(arm_params, config=config))]
    return _WORKER_SEEDER[0][1]


def lower_process_priority(nice: int) -> None:
    """Run this process normally scheduled, ``nice`` steps down: a worker initializer.

    The worker dies with the node that spawned it (no orphan after a kill -9). A worker
    spawned by a realtime (SCHED_FIFO) thread would inherit that policy: it is reset to
    SCHED_OTHER first. Processes the worker starts inherit the result.
    """
    parent = multiprocessing.parent_process()
    die_with_parent(None if parent is None else parent.pid)
    if hasattr(os, 'sched_getscheduler') and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if nice > 0:
        os.nice(nice)


def prepare_worker_seeder(arm_params: ArmParams, config: SeedConfig) -> None:
    """Build a worker's seeder (imports, OCP set-up) ahead of its first seed (picklable)."""
    worker_seeder(arm_params, config)


def seed_in_worker(arm_params: ArmParams, config: SeedConfig, start: Posture,
                   target_m: NDArray[np.float64], side: str, person_model: Any,
                   durations: list[float] | None) -> Any:
    """Compute one composite-model seed in an executor's worker process (picklable task)."""
    return worker_seeder(arm_params, config).seed(
        start.shoulder_m, start.elbow_m, start.wrist_m, target_m, side,
        person_model=person_model, previous_durations_s=durations)
