"""Assemble shoulder, elbow and wrist samples that arrive on separate topics by stamp.

Mocap drivers publish one message per joint per frame; the three messages of a frame
carry the same header stamp but arrive in any order, sometimes late, duplicated or not at
all. The assembler emits a complete (t, shoulder, elbow, wrist) sample as soon as all
three joints of a stamp are present, in stamp order, and drops what cannot be used, with a
reason for every drop (the node counts them in its diagnostics).

Rules (each drop reason is a key of :attr:`SampleAssembler.dropped`; the predictor node
publishes them in ``/diagnostics`` as ``dropped.<reason>``)
-----
- Stamps match exactly (integer nanoseconds) or within ``tolerance_ns``.
- ``non_finite``: a position with NaN or Inf (or not three coordinates).
- ``duplicate``: a joint sample whose stamp is that of the newest emitted frame (within
  ``tolerance_ns``), or that is already present in a pending frame: the same message again.
- ``out_of_order``: a stamp older than the newest emitted frame (and not older by more than
  ``backward_jump_ns``): it arrived too late to be emitted in stamp order.
- ``incomplete``: a pending frame that waited ``max_pending_ns`` (behind the newest seen
  stamp) without all three joints, or that is older than a frame that completed (a missing
  joint, e.g. only the wrist arriving). Pending frames are bounded by that horizon, so a
  missing joint never grows a buffer.
- ``implausible_arm``: a complete frame whose shoulder-elbow or elbow-wrist distance is
  outside [``min_segment_m``, ``max_segment_m``], or farther than
  ``max_length_deviation_m`` from the expected length (the arm model's, when given).
- ``teleport``: a complete frame in which a joint moved faster than ``max_speed_mps`` from
  the last *accepted* frame (a marker swap or a tracking glitch). The reference stays the
  last accepted frame, so a glitch never becomes the base of the next check and never
  reaches segmentation; a real relocation (tracking back after an occlusion somewhere
  else) is accepted as soon as distance / elapsed time falls below the limit.
- Time jump backwards: a stamp more than ``backward_jump_ns`` older than the newest emitted
  frame (a bag loop) resets the assembler and is reported (``reset``) instead of dropped;
  the node then resets the predictor core's transient state and keeps its learned models.

The frame checks (implausible arm, teleport) run when a frame completes, in that order; a
dropped frame still advances the stamp line (its late joints are duplicates).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hybrid_predictor.errors import AssemblyError
from reach_common.settings import check_settings, setting

JOINTS = ('shoulder', 'elbow', 'wrist')


@dataclass(frozen=True)
class AssemblyConfig:
    """Stamp matching and frame checks of :class:`SampleAssembler` (``assembly.*``)."""

    tolerance_ns: int = setting(500_000, 'Stamps closer than this are the same frame',
                                unit='ns', low=0)
    max_pending_ns: int = setting(100_000_000, 'How long an incomplete frame waits for its '
                                               'other joints', unit='ns', low=0)
    backward_jump_ns: int = setting(1_000_000_000, 'A stamp this much older than the newest '
                                                   'emitted one means the clock jumped back',
                                    unit='ns', low=0)
    # Beyond any human arm: only marker swaps and tracking glitches are faster.
    max_speed_mps: float = setting(10.0, 'Fastest plausible joint speed between accepted '
                                         'frames; faster is a teleport', unit='m/s', low=0.0,
                                   low_open=True)
    min_segment_m: float = setting(0.05, 'Shortest plausible shoulder-elbow and elbow-wrist '
                                         'distance', unit='m', low=0.0, low_open=True)
    max_segment_m: float = setting(0.80, 'Longest plausible shoulder-elbow and elbow-wrist '
                                         'distance', unit='m', low=0.0, low_open=True)
    max_length_deviation_m: float = setting(0.15, 'Largest distance of a segment from its '
                                                  'expected length', unit='m', low=0.0,
                                            low_open=True)

    def __post_init__(self) -> None:
        """Check every setting and that the limits are consistent."""
        check_settings(self, AssemblyError, 'assembly.')
        if self.backward_jump_ns <= self.tolerance_ns:
            msg = (f'assembly.backward_jump_ns: expected to exceed tolerance_ns '
                   f'({self.tolerance_ns}), got {self.backward_jump_ns}')
            raise AssemblyError(msg)
        if self.min_segment_m >= self.max_segment_m:
            msg = (f'assembly.min_segment_m: expected below max_segment_m '
                   f'({self.max_segment_m}), got {self.min_segment_m}')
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
    expected_lengths_m : tuple of float, optional
        Expected (shoulder-elbow, elbow-wrist) lengths, m (the arm model's); None checks
        only the absolute bounds.
    """

    def __init__(self, config: AssemblyConfig = AssemblyConfig(),
                 expected_lengths_m: tuple[float, float] | None = None):
        """Start empty."""
        self.config = config
        if expected_lengths_m is not None:
            lengths = np.asarray(expected_lengths_m, dtype=float)
            if lengths.shape != (2,) or not np.all(np.isfinite(lengths)) or np.any(lengths <= 0):
                msg = ('expected_lengths_m: expected two positive lengths, got '
                       f'{expected_lengths_m!r}')
                raise AssemblyError(msg)
            expected_lengths_m = (float(lengths[0]), float(lengths[1]))
        self.expected_lengths_m = expected_lengths_m
        self.dropped: Counter[str] = Counter()
        self.n_emitted = 0
        self.n_resets = 0
        self._pending: dict[int, dict[str, np.ndarray]] = {}
        self._last_emitted_ns: int | None = None
        self._newest_ns: int | None = None
        self._accepted: AssembledSample | None = None

    @property
    def n_pending(self) -> int:
        """Frames waiting for a joint (bounded by ``max_pending_ns``)."""
        return len(self._pending)

    def reset(self) -> None:
        """Forget pending frames, the time line and the teleport reference (counters kept)."""
        self._pending.clear()
        self._last_emitted_ns = None
        self._newest_ns = None
        self._accepted = None

    def _drop(self, reason: str) -> AssemblyResult:
        self.dropped[reason] += 1
        return AssemblyResult(dropped=reason)

    def _match(self, stamp_ns: int) -> int:
        for pending in self._pending:
            if abs(pending - stamp_ns) <= self.config.tolerance_ns:
                return pending
        return stamp_ns

    def add(self, joint: str, stamp_ns: int, position_m: np.ndarray) -> AssemblyResult:
        """Add one joint sample; return completed frames, a reset flag or a drop reason.

        ``dropped`` names the reason when this sample was refused; a complete frame refused
        by the frame checks (``implausible_arm``, ``teleport``) is named there too.
        """
        if joint not in JOINTS:
            msg = f'joint must be one of {JOINTS}, got {joint!r}'
            raise AssemblyError(msg)
        position = np.asarray(position_m, dtype=float)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            return self._drop('non_finite')
        result = AssemblyResult()
        last = self._last_emitted_ns
        tolerance = self.config.tolerance_ns
        if last is not None and stamp_ns < last - self.config.backward_jump_ns:
            self.reset()
            self.n_resets += 1
            result.reset = True
            last = None
        if last is not None and abs(stamp_ns - last) <= tolerance:
            return self._drop('duplicate')
        if last is not None and stamp_ns < last:
            return self._drop('out_of_order')
        key = self._match(stamp_ns)
        frame = self._pending.setdefault(key, {})
        if joint in frame:
            return self._drop('duplicate')
        frame[joint] = position
        self._newest_ns = key if self._newest_ns is None else max(self._newest_ns, key)
        result.samples, rejected = self._emit_ready()
        if rejected and result.dropped is None:
            result.dropped = rejected[-1]
        return result

    def _check_frame(self, sample: AssembledSample) -> str | None:
        """Return the reason to refuse a complete frame, or None to accept it."""
        cfg = self.config
        lengths = (float(np.linalg.norm(sample.elbow_m - sample.shoulder_m)),
                   float(np.linalg.norm(sample.wrist_m - sample.elbow_m)))
        for k, length in enumerate(lengths):
            if not cfg.min_segment_m <= length <= cfg.max_segment_m:
                return 'implausible_arm'
            if (self.expected_lengths_m is not None
                    and abs(length - self.expected_lengths_m[k]) > cfg.max_length_deviation_m):
                return 'implausible_arm'
        previous = self._accepted
        if previous is not None:
            dt_s = (sample.stamp_ns - previous.stamp_ns) * 1e-9
            moved = max(float(np.linalg.norm(getattr(sample, f'{j}_m')
                                             - getattr(previous, f'{j}_m'))) for j in JOINTS)
            if dt_s <= 0.0 or moved > cfg.max_speed_mps * dt_s:
                return 'teleport'
        return None

    def _emit_ready(self) -> tuple[list[AssembledSample], list[str]]:
        ready: list[AssembledSample] = []
        rejected: list[str] = []
        horizon = self._newest_ns - self.config.max_pending_ns
        for stamp in sorted(self._pending):
            frame = self._pending[stamp]
            if len(frame) == len(JOINTS):
                # Frames older than a complete one can no longer be emitted in order.
                for older in [s for s in self._pending if s < stamp]:
                    del self._pending[older]
                    self.dropped['incomplete'] += 1
                del self._pending[stamp]
                self._last_emitted_ns = stamp
                sample = AssembledSample(stamp, frame['shoulder'], frame['elbow'],
                                         frame['wrist'])
                reason = self._check_frame(sample)
                if reason is not None:
                    self.dropped[reason] += 1
                    rejected.append(reason)
                    continue
                self._accepted = sample
                ready.append(sample)
            elif stamp < horizon:
                del self._pending[stamp]
                self.dropped['incomplete'] += 1
        self.n_emitted += len(ready)
        return ready, rejected
