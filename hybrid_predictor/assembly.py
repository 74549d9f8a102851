"""Assemble shoulder, elbow and wrist samples that arrive on separate topics by stamp.

Mocap drivers publish one message per joint per frame; the three messages of a frame
carry the same header stamp (or, from drivers that stamp each body on its own, stamps a
few ms apart) and arrive in any order, sometimes late, duplicated or not at all. The
assembler emits a complete (t, shoulder, elbow, wrist) sample at each wrist stamp as soon
as the other two joints are known there, in stamp order, and drops what cannot be used,
with a reason for every drop (the node counts them in its diagnostics).

Rules (each drop reason is a key of :attr:`SampleAssembler.dropped`; the predictor node
publishes them in ``/diagnostics`` as ``dropped.<reason>``)
-----
- Frames are the wrist's stamps. A shoulder or elbow sample within ``tolerance_ns`` of a
  wrist stamp is that frame's. A joint stamped separately (its samples match no wrist
  stamp) is interpolated linearly to the wrist's stamp between its samples just before
  and after, if they are at most ``max_interpolation_gap_ns`` apart; a joint whose samples
  do match the wrist's stamps is never interpolated across a missing sample.
- ``non_finite``: a position with NaN or Inf (or not three coordinates).
- ``duplicate``: a joint sample whose stamp is that of the newest emitted frame (within
  ``tolerance_ns``), or that is already waiting: the same message again.
- ``out_of_order``: a stamp older than the newest emitted frame (and not older by more than
  ``backward_jump_ns``): it arrived too late to be emitted in stamp order.
- ``incomplete``: a wrist stamp that waited ``max_pending_ns`` (behind the newest seen
  stamp) without the other joints, or that is older than a frame that completed (a missing
  joint, e.g. only the wrist arriving). Waiting samples are bounded by that horizon, so a
  missing joint never grows a buffer.
- ``unmatched``: a shoulder or elbow sample given up unused (no wrist stamp near it, e.g.
  only the shoulder and elbow arriving). :attr:`SampleAssembler.messages_since_frame` says
  for how many messages no frame has completed (the node warns when it grows).
- ``implausible_arm``: a complete frame whose shoulder-elbow or elbow-wrist distance is
  outside [``min_segment_m``, ``max_segment_m``], or farther than
  ``max_length_deviation_m`` from the expected length (the arm model's, when given).
- ``teleport``: a complete frame in which a joint moved faster than ``max_speed_mps`` from
  the last *accepted* frame (a marker swap or a tracking glitch). The reference stays the
  last accepted frame, so a glitch never becomes the base of the next check and never
  reaches segmentation; a real relocation (tracking back after an occlusion somewhere
  else) is accepted as soon as distance / elapsed time falls below the limit.
- ``stamp_jump``: a stamp far from the stream's own clock, more than ``forward_jump_ns``
  after or ``backward_jump_ns`` before the newest emitted frame, is never adopted on its
  own: it is held with the others of its clock, and dropped (counted here) as soon as a
  frame of the old clock completes. Only ``jump_confirm_frames`` complete frames of the
  new clock in a row adopt it: after a jump forward (a pause of the stream) they are
  emitted as usual; after a jump back (a bag loop) the assembler resets and reports it
  (``reset``) with them; the node then resets the predictor core's transient state and
  keeps its learned models. One stray stamp (2**31 s, or 0) thus costs one message.

The frame checks (implausible arm, teleport) run when a frame completes, in that order; a
dropped frame still advances the stamp line (its late joints are duplicates).
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hybrid_predictor.errors import AssemblyError
from reach_common.settings import check_settings, setting

JOINTS = ('shoulder', 'elbow', 'wrist')
# The frame clock: the predicted point's stamps.
_REFERENCE = 'wrist'
_OTHERS = ('shoulder', 'elbow')
# Hard bound on the samples kept per joint, whatever the stamps (the horizon keeps far fewer).
_MAX_SAMPLES = 1000


@dataclass(frozen=True)
class AssemblyConfig:
    """Stamp matching, clock jumps and frame checks of a :class:`SampleAssembler`.

    The predictor node's ``assembly.*`` parameters.
    """

    tolerance_ns: int = setting(500_000, 'Stamps closer than this are the same frame',
                                unit='ns', low=0)
    # Separately stamped drivers put each joint a few ms from the others; 50 ms spans
    # the gap between two samples down to 20 Hz.
    max_interpolation_gap_ns: int = setting(
        50_000_000, 'Longest gap between two samples of a separately stamped joint that is '
        "interpolated to the wrist's stamp; 0 = stamps must match", unit='ns', low=0)
    max_pending_ns: int = setting(100_000_000, 'How long an incomplete frame waits for its '
                                               'other joints', unit='ns', low=0)
    backward_jump_ns: int = setting(1_000_000_000, 'A stamp this much older than the newest '
                                                   'emitted one means the clock jumped back',
                                    unit='ns', low=0)
    forward_jump_ns: int = setting(5_000_000_000, 'A stamp this much newer than the newest '
                                                  'emitted one means the clock jumped ahead',
                                   unit='ns', low=0)
    jump_confirm_frames: int = setting(3, 'Complete frames of a jumped clock, in a row, that '
                                          'adopt it (fewer: its stamps are dropped)', low=1,
                                       high=1000)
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
        for name in ('backward_jump_ns', 'forward_jump_ns'):
            if getattr(self, name) <= self.tolerance_ns:
                msg = (f'assembly.{name}: expected to exceed tolerance_ns '
                       f'({self.tolerance_ns}), got {getattr(self, name)}')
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


class _Sample:
    """One joint sample waiting in a buffer; ``exact`` once it matched a wrist stamp."""

    __slots__ = ('stamp_ns', 'position', 'used', 'exact')

    def __init__(self, stamp_ns: int, position: np.ndarray) -> None:
        self.stamp_ns = stamp_ns
        self.position = position
        self.used = False
        self.exact = False


class SampleAssembler:
    """Match per-joint samples by stamp into complete frames at the wrist's stamps.

    Parameters
    ----------
    config : AssemblyConfig
    expected_lengths_m : tuple of float, optional
        Expected (shoulder-elbow, elbow-wrist) lengths, m (the arm model's); None checks
        only the absolute bounds.
    """

    def __init__(self, config: AssemblyConfig = AssemblyConfig(),
                 expected_lengths_m: tuple[float, float] | None = None,
                 _follow_jumps: bool = True):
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
        #: Clock jumps adopted (forward and back).
        self.n_clock_jumps = 0
        #: Messages accepted since the last complete frame (all of them before the first).
        self.messages_since_frame = 0
        self._follow_jumps = _follow_jumps
        self._samples: dict[str, list[_Sample]] = {j: [] for j in JOINTS}
        self._last_emitted_ns: int | None = None
        self._newest_ns: int | None = None
        self._accepted: AssembledSample | None = None
        # A clock jump being checked: its own assembler, frames and held messages.
        self._candidate: SampleAssembler | None = None
        self._candidate_frames: list[AssembledSample] = []
        self._candidate_held = 0

    @property
    def n_pending(self) -> int:
        """Wrist stamps waiting for the other joints (bounded by ``max_pending_ns``)."""
        return len(self._samples[_REFERENCE])

    @property
    def n_held(self) -> int:
        """Messages of a jumped clock held until it is adopted or dropped."""
        return self._candidate_held

    def reset(self) -> None:
        """Forget waiting samples, the time line and the teleport reference (counters kept)."""
        for buffer in self._samples.values():
            buffer.clear()
        self._last_emitted_ns = None
        self._newest_ns = None
        self._accepted = None
        self._candidate = None
        self._candidate_frames = []
        self._candidate_held = 0

    def _drop(self, reason: str) -> AssemblyResult:
        self.dropped[reason] += 1
        return AssemblyResult(dropped=reason)

    def _count(self, reason: str, n: int) -> None:
        """Count ``n`` drops (no key for none: the diagnostics list real drops only)."""
        if n:
            self.dropped[reason] += n

    def add(self, joint: str, stamp_ns: int, position_m: np.ndarray) -> AssemblyResult:
        """Add one joint sample; return completed frames, a reset flag or a drop reason.

        ``dropped`` names the reason when this sample was refused; a complete frame refused
        by the frame checks (``implausible_arm``, ``teleport``) is named there too, and so
        are the held messages of a jumped clock dropped by this sample (``stamp_jump``).
        """
        if joint not in JOINTS:
            msg = f'joint must be one of {JOINTS}, got {joint!r}'
            raise AssemblyError(msg)
        position = np.asarray(position_m, dtype=float)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            return self._drop('non_finite')
        stamp_ns = int(stamp_ns)
        clock = self._last_emitted_ns if self._last_emitted_ns is not None else self._newest_ns
        if self._follow_jumps and clock is not None and (
                stamp_ns > clock + self.config.forward_jump_ns
                or stamp_ns < clock - self.config.backward_jump_ns):
            return self._hold(joint, stamp_ns, position, backward=stamp_ns < clock)
        last = self._last_emitted_ns
        tolerance = self.config.tolerance_ns
        if last is not None and abs(stamp_ns - last) <= tolerance:
            return self._drop('duplicate')
        if last is not None and stamp_ns < last:
            return self._drop('out_of_order')
        buffer = self._samples[joint]
        if any(abs(s.stamp_ns - stamp_ns) <= tolerance for s in buffer):
            return self._drop('duplicate')
        bisect.insort(buffer, _Sample(stamp_ns, position), key=_stamp)
        self.messages_since_frame += 1
        self._newest_ns = stamp_ns if self._newest_ns is None else max(self._newest_ns, stamp_ns)
        result = AssemblyResult()
        result.samples, rejected = self._emit_ready()
        if rejected:
            result.dropped = rejected[-1]
        if result.samples and self._candidate is not None:
            # The old clock goes on: the jumped stamps were strays.
            self._count('stamp_jump', self._candidate_held)
            self._candidate, self._candidate_frames, self._candidate_held = None, [], 0
            result.dropped = result.dropped or 'stamp_jump'
        return result

    def _hold(self, joint: str, stamp_ns: int, position: np.ndarray,
              backward: bool) -> AssemblyResult:
        """Keep a sample of a jumped clock; adopt that clock once enough frames complete."""
        candidate = self._candidate
        if candidate is not None:
            clock = candidate._newest_ns
            if clock is not None and not (clock - self.config.backward_jump_ns <= stamp_ns
                                          <= clock + self.config.forward_jump_ns):
                # Far from both clocks: the held clock was a stray too.
                self._count('stamp_jump', self._candidate_held)
                candidate = None
        if candidate is None:
            candidate = SampleAssembler(self.config, self.expected_lengths_m,
                                        _follow_jumps=False)
            self._candidate, self._candidate_frames, self._candidate_held = candidate, [], 0
        self._candidate_held += 1
        self._candidate_frames.extend(candidate.add(joint, stamp_ns, position).samples)
        if len(self._candidate_frames) < self.config.jump_confirm_frames:
            return AssemblyResult()
        # Confirmed: the stream lives on this clock now.
        frames = self._candidate_frames
        self._count('incomplete', len(self._samples[_REFERENCE]))
        self.dropped.update(candidate.dropped)
        self._samples = candidate._samples
        self._last_emitted_ns = candidate._last_emitted_ns
        self._newest_ns = candidate._newest_ns
        self._accepted = candidate._accepted
        self._candidate, self._candidate_frames, self._candidate_held = None, [], 0
        self.n_clock_jumps += 1
        self.n_emitted += len(frames)
        self.messages_since_frame = 0
        if backward:
            self.n_resets += 1
        return AssemblyResult(samples=frames, reset=backward)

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

    def _joint_at(self, joint: str, stamp_ns: int) -> np.ndarray | None:
        """Return a joint's position at a wrist stamp (exact or interpolated), or None."""
        cfg = self.config
        before = after = None
        for sample in self._samples[joint]:
            if abs(sample.stamp_ns - stamp_ns) <= cfg.tolerance_ns:
                sample.used = sample.exact = True
                return sample.position
            if sample.stamp_ns < stamp_ns:
                before = sample
            else:
                after = sample
                break
        if (before is None or after is None or before.exact
                or after.stamp_ns - before.stamp_ns > cfg.max_interpolation_gap_ns
                or any(abs(w.stamp_ns - after.stamp_ns) <= cfg.tolerance_ns
                       for w in self._samples[_REFERENCE])):
            # Missing, too far apart, or a joint stamped with the wrist that lost a sample.
            return None
        before.used = after.used = True
        weight = (stamp_ns - before.stamp_ns) / (after.stamp_ns - before.stamp_ns)
        return before.position + weight * (after.position - before.position)

    def _emit_ready(self) -> tuple[list[AssembledSample], list[str]]:
        ready: list[AssembledSample] = []
        rejected: list[str] = []
        horizon = self._newest_ns - self.config.max_pending_ns
        wrists = self._samples[_REFERENCE]
        k = 0
        while k < len(wrists):
            wrist = wrists[k]
            others = [self._joint_at(j, wrist.stamp_ns) for j in _OTHERS]
            if all(p is not None for p in others):
                # Wrist stamps older than a complete one can no longer be emitted in order.
                self._count('incomplete', k)
                del wrists[:k + 1]
                k = 0
                self._last_emitted_ns = wrist.stamp_ns
                sample = AssembledSample(wrist.stamp_ns, others[0], others[1], wrist.position)
                reason = self._check_frame(sample)
                if reason is not None:
                    self.dropped[reason] += 1
                    rejected.append(reason)
                    continue
                self._accepted = sample
                ready.append(sample)
            elif wrist.stamp_ns < horizon:
                del wrists[k]
                self.dropped['incomplete'] += 1
            else:
                k += 1
        if ready:
            self.messages_since_frame = 0
        self._prune(horizon)
        self.n_emitted += len(ready)
        return ready, rejected

    def _prune(self, horizon_ns: int) -> None:
        """Give up shoulder and elbow samples no waiting or later wrist stamp can use."""
        wrists = self._samples[_REFERENCE]
        del wrists[:max(0, len(wrists) - _MAX_SAMPLES)]
        # Later frames are at or after this stamp (a wrist stamp behind the horizon is
        # given up at once) ...
        last = self._last_emitted_ns
        first = horizon_ns if last is None else max(horizon_ns, last)
        if wrists:
            first = min(first, wrists[0].stamp_ns)
        cut_ns = first - self.config.tolerance_ns
        for joint in _OTHERS:
            buffer = self._samples[joint]
            # ... so one sample before them is all they can interpolate from.
            before = bisect.bisect_left(buffer, cut_ns, key=_stamp)
            cut = max(before - 1, len(buffer) - _MAX_SAMPLES, 0)
            if cut:
                self._count('unmatched', sum(not s.used for s in buffer[:cut]))
                del buffer[:cut]


def _stamp(sample: _Sample) -> int:
    return sample.stamp_ns
