"""Assemble shoulder, elbow and wrist samples that arrive on separate topics by stamp.

Mocap drivers publish one message per joint per frame; the three messages of a frame
carry the same header stamp but arrive in any order, sometimes late, duplicated or not at
all. The assembler emits a complete (t, shoulder, elbow, wrist) sample as soon as all
three joints of a stamp are present, in stamp order, and drops what cannot be used, with a
reason for every drop (the node counts them in its diagnostics).

Rules
-----
- Stamps match exactly (integer nanoseconds) or within ``tolerance_ns``.
- A stamp older than the newest emitted one is dropped as ``out_of_order``; a joint sample
  already present for a pending stamp is a ``duplicate``.
- Non-finite positions are dropped as ``non_finite``.
- Pending stamps older than ``max_pending_ns`` behind the newest seen stamp are given up
  as ``incomplete`` (a missing joint, e.g. only the wrist arriving).
- A stamp more than ``backward_jump_ns`` older than the newest emitted one is a time jump
  backwards (a bag loop): the assembler resets and reports it, instead of dropping.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hybrid_predictor.errors import AssemblyError

JOINTS = ('shoulder', 'elbow', 'wrist')


@dataclass(frozen=True)
class AssemblyConfig:
    """Parameters of :class:`SampleAssembler` (ROS parameters ``assembly.*``).

    Attributes
    ----------
    tolerance_ns : int
        Stamps closer than this are the same frame.
    max_pending_ns : int
        How long an incomplete frame waits for its other joints.
    backward_jump_ns : int
        A stamp this much older than the newest emitted one means the clock jumped back.
    """

    tolerance_ns: int = 500_000
    max_pending_ns: int = 100_000_000
    backward_jump_ns: int = 1_000_000_000

    def __post_init__(self) -> None:
        """Check that all durations are non-negative and consistent."""
        if min(self.tolerance_ns, self.max_pending_ns, self.backward_jump_ns) < 0:
            msg = f'assembly durations must be >= 0 ns, got {self}'
            raise AssemblyError(msg)
        if self.backward_jump_ns <= self.tolerance_ns:
            msg = (f'backward_jump_ns must exceed tolerance_ns, got {self.backward_jump_ns} '
                   f'<= {self.tolerance_ns}')
            raise AssemblyError(msg)


@dataclass(frozen=True)
class AssembledSample:
    """One complete frame: stamp and the three joint positions (m, world frame)."""

    stamp_ns: int
    shoulder_m: np.ndarray
    elbow_m: np.ndarray
    wrist_m: np.ndarray

    @property
    def t_s(self) -> float:
        """Stamp in seconds."""
        return self.stamp_ns * 1e-9


@dataclass
class AssemblyResult:
    """What one :meth:`SampleAssembler.add` produced."""

    samples: list[AssembledSample] = field(default_factory=list)
    reset: bool = False
    dropped: str | None = None


class SampleAssembler:
    """Match per-joint samples by stamp into complete frames.

    Parameters
    ----------
    config : AssemblyConfig
    """

    def __init__(self, config: AssemblyConfig = AssemblyConfig()):
        """Start empty."""
        self.config = config
        self.dropped: Counter[str] = Counter()
        self.n_emitted = 0
        self.n_resets = 0
        self._pending: dict[int, dict[str, np.ndarray]] = {}
        self._last_emitted_ns: int | None = None
        self._newest_ns: int | None = None

    def reset(self) -> None:
        """Forget pending frames and the time line (counters are kept)."""
        self._pending.clear()
        self._last_emitted_ns = None
        self._newest_ns = None

    def _drop(self, reason: str) -> AssemblyResult:
        self.dropped[reason] += 1
        return AssemblyResult(dropped=reason)

    def _match(self, stamp_ns: int) -> int:
        for pending in self._pending:
            if abs(pending - stamp_ns) <= self.config.tolerance_ns:
                return pending
        return stamp_ns

    def add(self, joint: str, stamp_ns: int, position_m: np.ndarray) -> AssemblyResult:
        """Add one joint sample; return completed frames, a reset flag or a drop reason."""
        if joint not in JOINTS:
            msg = f'joint must be one of {JOINTS}, got {joint!r}'
            raise AssemblyError(msg)
        position = np.asarray(position_m, dtype=float)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            return self._drop('non_finite')
        result = AssemblyResult()
        last = self._last_emitted_ns
        if last is not None and stamp_ns < last - self.config.backward_jump_ns:
            self.reset()
            self.n_resets += 1
            result.reset = True
            last = None
        if last is not None and stamp_ns <= last + self.config.tolerance_ns:
            return self._drop('out_of_order')
        key = self._match(stamp_ns)
        frame = self._pending.setdefault(key, {})
        if joint in frame:
            return self._drop('duplicate')
        frame[joint] = position
        self._newest_ns = key if self._newest_ns is None else max(self._newest_ns, key)
        result.samples = self._emit_ready()
        return result

    def _emit_ready(self) -> list[AssembledSample]:
        ready = []
        horizon = self._newest_ns - self.config.max_pending_ns
        for stamp in sorted(self._pending):
            frame = self._pending[stamp]
            if len(frame) == len(JOINTS):
                # Frames older than a complete one can no longer be emitted in order.
                for older in [s for s in self._pending if s < stamp]:
                    del self._pending[older]
                    self.dropped['incomplete'] += 1
                del self._pending[stamp]
                ready.append(AssembledSample(stamp, frame['shoulder'], frame['elbow'],
                                             frame['wrist']))
                self._last_emitted_ns = stamp
            elif stamp < horizon:
                del self._pending[stamp]
                self.dropped['incomplete'] += 1
        self.n_emitted += len(ready)
        return ready
