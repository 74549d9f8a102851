"""Online segmentation of a continuous arm-pose stream into reaching movements.

The segmenter is fed one sample at a time (``OnlineSegmenter.push``) and returns events:
:class:`MovementStarted`, :class:`MovementEnded`, :class:`MovementCancelled` and
:class:`SegmenterReset`. :func:`segment_recording` runs the same logic over arrays.

Hand speed
    The speed of the wrist comes from a causal Savitzky-Golay differentiator of degree 1:
    the least-squares slope of the last ``filter_window`` samples (by their stamps, so an
    irregular rate is fine). That slope is the velocity at the window's mean time, not at
    the newest sample, so every speed value is tagged with this *effective time*
    (``(filter_window - 1) / 2`` samples back on a regular grid): onset and end times are
    then free of the filter's delay, only their detection waits for it. An optional
    exponential smoother (``speed_smoothing_tau_s``, off by default) adds about ``tau`` of
    uncompensated delay.

Onset (hysteresis, backdated, above the rest noise)
    A movement starts when the speed stays above the onset level for
    ``onset_min_duration_s``. The onset level is ``onset_speed_mps`` or, on a noisy stream,
    ``rest_noise_factor`` times the median speed over the last ``rest_noise_window_s`` of
    rest (marker noise and tremor set the speed a resting hand seems to have), whichever is
    higher, but at most ``rest_noise_max_mps``; a speed above the level is not rest and does
    not raise it. Until ``rest_noise_min_s`` of rest has been seen since the stream
    (re)started the level is ``rest_noise_max_mps``. The onset time is then backdated to the
    start of the contiguous run above ``backdate_speed_mps`` that contains the detection
    (noise can only end that run early, never extend it), so that a ProMP's phase (Sec. 4.1)
    starts where the movement did. :class:`MovementStarted` reports the detection time, the
    latency and the samples from the onset to the detection.

End (dwell, pause tolerance)
    Inside a movement, a *moving run* is a stretch of speed above ``end_speed_mps`` that
    lasts at least ``resume_min_duration_s`` (or the onset run itself). The movement ends
    ``end_dwell_s`` after the last moving run, and its end time is the last sample of that
    run. Rule for pauses: a pause shorter than ``end_dwell_s`` followed by a moving run is
    merged into the movement; speed blips shorter than ``resume_min_duration_s`` at the
    target (small corrections, marker noise) neither extend nor split it. A movement
    shorter than ``min_duration_s`` or whose wrist moved less than ``min_displacement_m``
    from start to end is cancelled; one longer than ``max_duration_s`` is cancelled and the
    segmenter waits for the hand to rest (``end_dwell_s`` below ``end_speed_mps``) before
    it accepts a new onset.

Stream faults
    A sample with a non-finite coordinate (a missing marker) is skipped. A stamp equal to
    the previous one is a duplicate and ignored. A stamp earlier than the previous one, or
    later by more than ``max_gap_s``, resets the segmenter (the running movement, if any,
    is dropped) and the sample starts a new stream; a reset returns :class:`SegmenterReset`.
    After a reset the speed is defined once ``filter_window`` samples have arrived, so an
    onset is never earlier than ``(filter_window - 1) / 2`` samples after the stream start.

Postures: the start posture is the sample at the onset time, the end posture the sample at
the end time (the last row of the movement's samples). Pure code: numpy only.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.errors import SegmentationError
from reach_common.settings import check_settings, setting

# Tolerance when matching effective (filter) times with sample stamps, s.
_TIME_EPS_S = 1e-9

# Callable that names the target of a finished movement from its end wrist position (3,).
TargetAssigner = Callable[[NDArray[np.float64]], 'int | None']


@dataclass(frozen=True)
class SegmentationConfig:
    """Thresholds and times of :class:`OnlineSegmenter` (parameters ``segmentation.*``)."""

    # 9 samples = 80 ms at 100 Hz: speed noise well below the onset level.
    filter_window: int = setting(9, 'Samples of the causal least-squares slope of the wrist',
                                 low=3)
    speed_smoothing_tau_s: float = setting(0.0, 'Time constant of an extra exponential '
                                                'smoother on the speed (0: off)', unit='s',
                                           low=0.0)
    # 0.05 m/s is the dataset's own onset definition; with 10 ms above it the onset is
    # detected about 50 ms after it (the filter's half window plus 10 ms).
    onset_speed_mps: float = setting(0.05, 'Lowest speed to exceed for onset_min_duration_s '
                                           'to detect an onset', unit='m/s', low=0.0,
                                     low_open=True)
    onset_min_duration_s: float = setting(0.01, 'How long the speed must stay above the onset '
                                                'level', unit='s', low=0.0, low_open=True)
    # 4: the median speed of resting-hand noise is well below its peaks; 4 times it clears
    # marker noise with tremor while a reach crosses it within a few samples.
    rest_noise_factor: float = setting(4.0, 'Onset level over the median resting speed (0: '
                                            'onset_speed_mps only)', low=0.0)
    # The former fixed onset level: a drifting hand must not raise the level beyond it.
    rest_noise_max_mps: float = setting(0.10, 'Highest onset level the rest noise may set',
                                        unit='m/s', low=0.0, low_open=True)
    rest_noise_window_s: float = setting(0.5, 'Rest history of the resting-speed median',
                                         unit='s', low=0.0, low_open=True)
    rest_noise_min_s: float = setting(0.1, 'Rest needed to know the rest noise (until then '
                                           'the level is rest_noise_max_mps)', unit='s',
                                      low=0.0)
    # The dataset's own onset definition uses 0.05 m/s.
    backdate_speed_mps: float = setting(0.05, 'Lower level the onset is backdated to (<= '
                                              'onset_speed_mps)', unit='m/s', low=0.0,
                                        low_open=True)
    end_speed_mps: float = setting(0.05, 'Speed below which the hand counts as resting (<= '
                                         'onset_speed_mps)', unit='m/s', low=0.0,
                                   low_open=True)
    end_dwell_s: float = setting(0.30, 'Rest after the last moving run that ends a movement: '
                                       'the pause tolerance', unit='s', low=0.0, low_open=True)
    resume_min_duration_s: float = setting(0.10, 'Shortest run above end_speed_mps that counts '
                                                 'as motion inside a movement', unit='s',
                                           low=0.0, low_open=True)
    min_duration_s: float = setting(0.30, 'Shortest accepted movement, onset to end', unit='s',
                                    low=0.0, low_open=True)
    max_duration_s: float = setting(4.0, 'Longest accepted movement, onset to end', unit='s',
                                    low=0.0, low_open=True)
    min_displacement_m: float = setting(0.05, 'Shortest wrist distance between start and end '
                                              'posture', unit='m', low=0.0, low_open=True)
    max_gap_s: float = setting(0.10, 'Longest interval between valid samples; a longer one '
                                     'resets', unit='s', low=0.0, low_open=True)
    backdate_max_s: float = setting(1.0, 'History kept for backdating the onset', unit='s',
                                    low=0.0, low_open=True)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`SegmentationError` naming the first bad one."""
        check_settings(self, SegmentationError, 'segmentation.')
        for name in ('backdate_speed_mps', 'end_speed_mps'):
            if getattr(self, name) > self.onset_speed_mps:
                msg = (f'segmentation.{name}: expected <= onset_speed_mps '
                       f'({self.onset_speed_mps}), got {getattr(self, name)}')
                raise SegmentationError(msg)
        if self.max_duration_s <= self.min_duration_s:
            msg = (f'segmentation.max_duration_s: expected > min_duration_s '
                   f'({self.min_duration_s}), got {self.max_duration_s}')
            raise SegmentationError(msg)


@dataclass(frozen=True, eq=False)
class Posture:
    """Joint centres of the arm at one instant.

    Attributes
    ----------
    t_s : float
        Stamp of the sample, s.
    shoulder_m, elbow_m, wrist_m : numpy.ndarray, shape (3,)
        Positions in the world frame, m.

    """

    t_s: float
    shoulder_m: NDArray[np.float64]
    elbow_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Movement:
    """One completed reaching movement.

    Attributes
    ----------
    t_onset_s, t_end_s : float
        Onset (backdated) and end, s.
    start, end : Posture
        Postures at onset and end.
    t_s : numpy.ndarray, shape (n,)
        Stamps of the samples from onset to end, s.
    shoulder_m, elbow_m, wrist_m : numpy.ndarray, shape (n, 3)
        Joint positions of those samples, m.
    onset_latency_s : float
        Time from the (backdated) onset to its online detection, s.
    t_detected_end_s : float
        Stamp of the sample at which the end was detected, s.
    peak_speed_mps : float
        Largest filtered wrist speed during the movement, m/s.
    target_id : int or None
        Target the end point was assigned to, if a target assigner was given.

    """

    t_onset_s: float
    t_end_s: float
    start: Posture
    end: Posture
    t_s: NDArray[np.float64]
    shoulder_m: NDArray[np.float64]
    elbow_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]
    onset_latency_s: float
    t_detected_end_s: float
    peak_speed_mps: float
    target_id: int | None = None

    @property
    def duration_s(self) -> float:
        """Movement duration, onset to end, s."""
        return self.t_end_s - self.t_onset_s

    @property
    def n_samples(self) -> int:
        """Number of samples from onset to end."""
        return int(self.t_s.shape[0])

    def positions(self, points: tuple[str, ...] = ('elbow', 'wrist')) -> NDArray[np.float64]:
        """Stack the positions of ``points`` side by side, (n, 3 * len(points)) m."""
        return np.hstack([getattr(self, f'{_check_point(p)}_m') for p in points])


@dataclass(frozen=True, eq=False)
class MovementStarted:
    """An onset was detected.

    The samples from the backdated onset up to the detection come with the event, so that
    a consumer (ProMP conditioning, target posterior) catches up with the movement at once.

    Attributes
    ----------
    t_onset_s : float
        Backdated onset, s.
    t_detected_s : float
        Stamp of the sample at which the onset was detected, s.
    start : Posture
        Posture at the onset.
    t_s : numpy.ndarray, shape (n,)
        Stamps of the samples from onset to detection (both included), s.
    shoulder_m, elbow_m, wrist_m : numpy.ndarray, shape (n, 3)
        Their joint positions, m.

    """

    t_onset_s: float
    t_detected_s: float
    start: Posture
    t_s: NDArray[np.float64]
    shoulder_m: NDArray[np.float64]
    elbow_m: NDArray[np.float64]
    wrist_m: NDArray[np.float64]

    @property
    def latency_s(self) -> float:
        """Detection latency, s."""
        return self.t_detected_s - self.t_onset_s


@dataclass(frozen=True, eq=False)
class MovementEnded:
    """A movement finished; ``movement`` holds its postures and samples.

    Attributes
    ----------
    movement : Movement
    t_detected_s : float
        Stamp of the sample at which the end was detected, s.

    """

    movement: Movement
    t_detected_s: float

    @property
    def t_onset_s(self) -> float:
        """Onset of the movement, s."""
        return self.movement.t_onset_s

    @property
    def t_end_s(self) -> float:
        """End of the movement, s."""
        return self.movement.t_end_s

    @property
    def start(self) -> Posture:
        """Start posture."""
        return self.movement.start

    @property
    def end(self) -> Posture:
        """End posture."""
        return self.movement.end

    @property
    def target_id(self) -> int | None:
        """Assigned target, if any."""
        return self.movement.target_id


@dataclass(frozen=True, eq=False)
class MovementCancelled:
    """A started movement was rejected (too short, too small or too long).

    Attributes
    ----------
    t_onset_s : float
        Onset reported by the matching :class:`MovementStarted`, s.
    t_s : float
        Stamp of the sample at which it was rejected, s.
    reason : str
        ``'too_short'``, ``'too_small'`` or ``'too_long'``.

    """

    t_onset_s: float
    t_s: float
    reason: str


@dataclass(frozen=True, eq=False)
class SegmenterReset:
    """The stream was interrupted; the segmenter started afresh.

    Attributes
    ----------
    t_s : float
        Stamp of the sample that caused the reset (the first of the new stream), s.
    reason : str
        ``'gap'``, ``'time_backwards'`` or ``'manual'``.
    cancelled_onset_s : float or None
        Onset of the movement that was running and is dropped, if any, s.

    """

    t_s: float
    reason: str
    cancelled_onset_s: float | None = None


SegmentationEvent = MovementStarted | MovementEnded | MovementCancelled | SegmenterReset

_POINTS = ('shoulder', 'elbow', 'wrist')
_REST, _MOVING, _WAIT_REST = 'rest', 'moving', 'wait_rest'


def _check_point(name: str) -> str:
    if name not in _POINTS:
        msg = f'point: expected one of {", ".join(_POINTS)}, got {name!r}'
        raise SegmentationError(msg)
    return name


def _as_point(value: ArrayLike, name: str) -> NDArray[np.float64]:
    point = np.asarray(value, dtype=np.float64)
    if point.shape != (3,):
        msg = f'{name}: expected a position of shape (3,), got shape {point.shape}'
        raise SegmentationError(msg)
    return point


class OnlineSegmenter:
    """Causal segmenter of an arm-pose stream into reaching movements (see module doc).

    Parameters
    ----------
    config : SegmentationConfig, optional
        Thresholds and times; default :class:`SegmentationConfig()`.
    assign_target : callable, optional
        ``f(end_wrist_m (3,)) -> int | None``, e.g. ``TargetSet.observe``; its result is
        stored in :attr:`Movement.target_id`.

    """

    def __init__(self, config: SegmentationConfig | None = None,
                 assign_target: TargetAssigner | None = None) -> None:
        """Store the configuration and start in the resting state."""
        self.config = SegmentationConfig() if config is None else config
        if not isinstance(self.config, SegmentationConfig):
            msg = f'config: expected a SegmentationConfig, got {type(self.config).__name__}'
            raise SegmentationError(msg)
        self.assign_target = assign_target
        self.n_movements = 0
        self.n_resets = 0
        self._last_t: float | None = None
        self._clear()

    # ------------------------------------------------------------------ state

    def _clear(self) -> None:
        n = self.config.filter_window
        self._win_t = np.zeros(n)
        self._win_x = np.zeros((n, 3))
        self._win_count = 0
        self._win_next = 0
        self._t_ref = 0.0
        self._speed_smooth: float | None = None
        self._last_te: float | None = None
        # Filtered speeds at rest (effective time, speed) for the rest-noise level.
        self._rest_speeds: deque[tuple[float, float]] = deque()
        # History for backdating: raw stamp, pose triple, effective time, speed (NaN if none).
        self._hist: deque[tuple[float, NDArray, NDArray, NDArray, float, float]] = deque()
        self._state = _REST
        self._above_since: float | None = None
        self._below_since: float | None = None
        self._onset_s: float | None = None
        self._samples: list[tuple[float, NDArray, NDArray, NDArray]] = []
        self._run_start: float | None = None
        self._run_qualified = False
        self._last_moving_s = 0.0
        self._peak_mps = 0.0
        self._latency_s = 0.0

    @property
    def state(self) -> str:
        """``'rest'``, ``'moving'`` or ``'wait_rest'`` (after a too-long movement)."""
        return self._state

    @property
    def in_movement(self) -> bool:
        """True between a :class:`MovementStarted` and its end, cancel or reset."""
        return self._state == _MOVING

    @property
    def onset_s(self) -> float | None:
        """Onset of the running movement, s (None outside a movement)."""
        return self._onset_s if self._state == _MOVING else None

    def reset(self, t_s: float | None = None, reason: str = 'manual') -> SegmenterReset:
        """Forget the stream (and drop a running movement); return the reset event."""
        cancelled = self._onset_s if self._state == _MOVING else None
        stamp = self._last_t if t_s is None else float(t_s)
        self._clear()
        self._last_t = None
        self.n_resets += 1
        return SegmenterReset(t_s=math.nan if stamp is None else stamp, reason=reason,
                              cancelled_onset_s=cancelled)

    # ------------------------------------------------------------------ input

    def push(self, t_s: float, shoulder_m: ArrayLike, elbow_m: ArrayLike,
             wrist_m: ArrayLike) -> list[SegmentationEvent]:
        """Feed one sample; return the events it triggers (usually none).

        Parameters
        ----------
        t_s : float
            Sample stamp, s (finite).
        shoulder_m, elbow_m, wrist_m : array_like, shape (3,)
            Joint positions, m; a non-finite value marks a missing sample (skipped).

        Returns
        -------
        list of SegmentationEvent
            In order; a :class:`SegmenterReset` comes first if the sample reset the stream.

        """
        t = float(t_s)
        if not math.isfinite(t):
            msg = f't_s: expected a finite stamp, got {t_s!r}'
            raise SegmentationError(msg)
        shoulder = _as_point(shoulder_m, 'shoulder_m')
        elbow = _as_point(elbow_m, 'elbow_m')
        wrist = _as_point(wrist_m, 'wrist_m')
        # One sum per point is cheaper than isfinite + all, and NaN or inf propagates.
        if not math.isfinite(float(shoulder.sum() + elbow.sum() + wrist.sum())):
            return []
        events: list[SegmentationEvent] = []
        if self._last_t is not None:
            if t == self._last_t:
                return []
            if t < self._last_t:
                events.append(self.reset(t, 'time_backwards'))
            elif t - self._last_t > self.config.max_gap_s:
                events.append(self.reset(t, 'gap'))
        self._last_t = t
        te, speed = self._filter(t, wrist)
        cfg = self.config
        self._hist.append((t, shoulder, elbow, wrist, te, speed))
        while self._hist and self._hist[0][0] < t - cfg.backdate_max_s:
            self._hist.popleft()
        if self._state == _MOVING:
            self._samples.append((t, shoulder, elbow, wrist))
        if math.isnan(speed):
            return events
        if self._state == _REST:
            self._step_rest(t, te, speed, events)
        elif self._state == _MOVING:
            self._step_moving(t, te, speed, events)
        else:
            self._step_wait_rest(te, speed)
        return events

    def _filter(self, t: float, wrist: NDArray[np.float64]) -> tuple[float, float]:
        """Return (effective time, speed) of the LS slope of the window; NaN until full."""
        n = self.config.filter_window
        if self._win_count == 0:
            self._t_ref = t
        self._win_t[self._win_next] = t - self._t_ref
        self._win_x[self._win_next] = wrist
        self._win_next = (self._win_next + 1) % n
        self._win_count = min(self._win_count + 1, n)
        if self._win_count < n:
            return math.nan, math.nan
        # The LS slope does not depend on the order of the samples, so the ring buffer is
        # used as it is; sum(dt) = 0 makes centring the positions unnecessary.
        t_mean = float(self._win_t.sum()) / n
        dt = self._win_t - t_mean
        velocity = dt @ self._win_x / float(dt @ dt)
        speed = math.sqrt(float(velocity @ velocity))
        te = t_mean + self._t_ref
        tau = self.config.speed_smoothing_tau_s
        if tau > 0.0:
            if self._speed_smooth is None or self._last_te is None:
                self._speed_smooth = speed
            else:
                alpha = 1.0 - math.exp(-(te - self._last_te) / tau)
                self._speed_smooth += alpha * (speed - self._speed_smooth)
            speed = self._speed_smooth
        self._last_te = te
        return te, speed

    # ------------------------------------------------------------------ state machine

    @property
    def rest_noise_level_mps(self) -> float:
        """Onset level set by the rest noise, m/s (0: off; the most until it is known)."""
        cfg = self.config
        if cfg.rest_noise_factor <= 0.0:
            return 0.0
        rest = self._rest_speeds
        if not rest or rest[-1][0] - rest[0][0] + _TIME_EPS_S < cfg.rest_noise_min_s:
            # Too little rest seen to know the noise (a stream starting in motion).
            return cfg.rest_noise_max_mps
        speeds = [entry[1] for entry in self._rest_speeds]
        level = self.config.rest_noise_factor * float(np.median(speeds))
        return min(level, self.config.rest_noise_max_mps)

    def _step_rest(self, t: float, te: float, speed: float,
                   events: list[SegmentationEvent]) -> None:
        cfg = self.config
        if speed <= cfg.onset_speed_mps:
            # Clearly resting: no median needed.
            self._remember_rest(te, speed)
            self._above_since = None
            return
        noise = self.rest_noise_level_mps
        if speed <= noise:
            self._remember_rest(te, speed)
            self._above_since = None
            return
        if self._above_since is None:
            self._above_since = te
        if te - self._above_since + _TIME_EPS_S < cfg.onset_min_duration_s:
            return
        onset = self._backdate(cfg.backdate_speed_mps)
        start_index = self._nearest_history(onset)
        entries = list(self._hist)[start_index:]
        self._samples = [(e[0], e[1], e[2], e[3]) for e in entries]
        self._onset_s = onset
        self._state = _MOVING
        self._run_start = onset
        self._run_qualified = True
        self._last_moving_s = te
        self._peak_mps = max(e[5] for e in entries if not math.isnan(e[5]))
        self._latency_s = t - onset
        first = self._samples[0]
        events.append(MovementStarted(
            t_onset_s=onset, t_detected_s=t,
            start=Posture(first[0], first[1], first[2], first[3]),
            t_s=np.array([r[0] for r in self._samples]),
            shoulder_m=np.array([r[1] for r in self._samples]),
            elbow_m=np.array([r[2] for r in self._samples]),
            wrist_m=np.array([r[3] for r in self._samples])))

    def _remember_rest(self, te: float, speed: float) -> None:
        rest = self._rest_speeds
        rest.append((te, speed))
        while rest[0][0] < te - self.config.rest_noise_window_s:
            rest.popleft()

    def _backdate(self, level: float) -> float:
        """Start of the run above ``level`` (m/s) that contains the detection."""
        onset = None
        for entry in reversed(self._hist):
            te, speed = entry[4], entry[5]
            if math.isnan(speed) or speed <= level:
                break
            onset = te
        return float(onset)

    def _nearest_history(self, time_s: float) -> int:
        stamps = np.fromiter((e[0] for e in self._hist), dtype=np.float64,
                             count=len(self._hist))
        return int(np.argmin(np.abs(stamps - time_s)))

    def _step_moving(self, t: float, te: float, speed: float,
                     events: list[SegmentationEvent]) -> None:
        cfg = self.config
        self._peak_mps = max(self._peak_mps, speed)
        if speed > cfg.end_speed_mps:
            if self._run_start is None:
                self._run_start = te
                self._run_qualified = False
            if (not self._run_qualified
                    and te - self._run_start + _TIME_EPS_S >= cfg.resume_min_duration_s):
                self._run_qualified = True
            if self._run_qualified:
                self._last_moving_s = te
        else:
            self._run_start = None
            self._run_qualified = False
        if te - self._onset_s > cfg.max_duration_s:
            events.append(MovementCancelled(self._onset_s, t, 'too_long'))
            self._finish(_WAIT_REST)
            self._below_since = None
            return
        pending_run = self._run_start is not None and not self._run_qualified
        if pending_run or te - self._last_moving_s + _TIME_EPS_S < cfg.end_dwell_s:
            return
        events.append(self._complete(t))

    def _complete(self, t: float) -> SegmentationEvent:
        cfg = self.config
        onset, end = self._onset_s, self._last_moving_s
        rows = [s for s in self._samples if s[0] <= end + _TIME_EPS_S]
        self._finish(_REST)
        if end - onset + _TIME_EPS_S < cfg.min_duration_s or len(rows) < 2:
            return MovementCancelled(onset, t, 'too_short')
        t_s = np.array([r[0] for r in rows])
        shoulder = np.array([r[1] for r in rows])
        elbow = np.array([r[2] for r in rows])
        wrist = np.array([r[3] for r in rows])
        if float(np.linalg.norm(wrist[-1] - wrist[0])) < cfg.min_displacement_m:
            return MovementCancelled(onset, t, 'too_small')
        target = None if self.assign_target is None else self.assign_target(wrist[-1].copy())
        movement = Movement(
            t_onset_s=onset, t_end_s=end,
            start=Posture(float(t_s[0]), shoulder[0], elbow[0], wrist[0]),
            end=Posture(float(t_s[-1]), shoulder[-1], elbow[-1], wrist[-1]),
            t_s=t_s, shoulder_m=shoulder, elbow_m=elbow, wrist_m=wrist,
            onset_latency_s=self._latency_s, t_detected_end_s=t,
            peak_speed_mps=self._peak_mps, target_id=target)
        self.n_movements += 1
        return MovementEnded(movement=movement, t_detected_s=t)

    def _finish(self, state: str) -> None:
        self._state = state
        self._onset_s = None
        self._samples = []
        self._above_since = None
        self._run_start = None
        self._run_qualified = False

    def _step_wait_rest(self, te: float, speed: float) -> None:
        if speed > self.config.end_speed_mps:
            self._below_since = None
            return
        if self._below_since is None:
            self._below_since = te
        if te - self._below_since + _TIME_EPS_S >= self.config.end_dwell_s:
            self._state = _REST
            self._below_since = None


def segment_recording(t_s: ArrayLike, shoulder_m: ArrayLike, elbow_m: ArrayLike,
                      wrist_m: ArrayLike, config: SegmentationConfig | None = None,
                      assign_target: TargetAssigner | None = None) -> list[Movement]:
    """Segment a recording offline by running :class:`OnlineSegmenter` sample by sample.

    Parameters
    ----------
    t_s : array_like, shape (n,)
        Stamps, s (a backwards step or a gap resets, as online).
    shoulder_m, elbow_m, wrist_m : array_like, shape (n, 3)
        Joint positions, m; rows with a non-finite value are skipped.
    config : SegmentationConfig, optional
    assign_target : callable, optional
        As in :class:`OnlineSegmenter`.

    Returns
    -------
    list of Movement
        Completed movements in time order (a movement still running at the end of the
        recording is not included).

    """
    times = np.asarray(t_s, dtype=np.float64)
    if times.ndim != 1:
        msg = f't_s: expected shape (n,), got {times.shape}'
        raise SegmentationError(msg)
    joints = []
    for name, value in (('shoulder_m', shoulder_m), ('elbow_m', elbow_m), ('wrist_m', wrist_m)):
        array = np.asarray(value, dtype=np.float64)
        if array.shape != (times.shape[0], 3):
            msg = f'{name}: expected shape ({times.shape[0]}, 3), got {array.shape}'
            raise SegmentationError(msg)
        joints.append(array)
    segmenter = OnlineSegmenter(config, assign_target)
    movements = []
    for i in range(times.shape[0]):
        for event in segmenter.push(times[i], joints[0][i], joints[1][i], joints[2][i]):
            if isinstance(event, MovementEnded):
                movements.append(event.movement)
    return movements
