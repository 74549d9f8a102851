"""``reach_make_bag``: turn UE_ADL reaching trials into a rosbag2 bag of joint poses.

For each subject the selected trials go, in recorded order, on one timeline starting at
``--start-stamp-s`` (subjects overlap like people in one workspace): trial j starts one sample
period plus ``--trial-gap-s`` after the last sample of trial j - 1. The moving arm's shoulder,
elbow and wrist are ``geometry_msgs/msg/PoseStamped`` on ``/<subject>/<right|left>/<joint>/pose``;
``trials.json`` in the bag directory records where every trial lies.
"""

import argparse
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from decimal import Decimal, InvalidOperation
from fractions import Fraction
import json
from pathlib import Path
import sys

import numpy as np
from numpy.typing import NDArray

from msg_adapters.bag_io import BagSummary, COMPRESSIONS, PoseStream, STORAGES, write_pose_bag
from msg_adapters.errors import BagError
from reach_eval.errors import DatasetError
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects, SIDES, TASKS, Trial

TRIALS_FILE = 'trials.json'
TRIALS_FORMAT = 'human_reach_prediction/ue_adl_trials/1'
JOINTS = ('shoulder', 'elbow', 'wrist')
SIDE_WORDS = {'R': 'right', 'L': 'left'}
DEFAULT_TRIAL_GAP_S = '2.0'
DEFAULT_START_STAMP_S = '1609459200.0'  # 2021-01-01T00:00:00Z
DEFAULT_FRAME_ID = 'world'

_NS_PER_S = 1_000_000_000
_MAX_STAMP_S = 2**31  # builtin_interfaces/Time.sec is int32


@dataclass(frozen=True)
class TrialSegment:
    """Where one trial lies in the bag: one entry of ``trials.json``.

    Attributes
    ----------
    subject, task, side, k, name : str, str, str, int, str
        E.g. ``'ADL003'``, ``'F'``, ``'R'``, repetition ``1``, ``'FR1'``.
    source : str
        Source CSV relative to the dataset folder, e.g. ``'ADL003/FR1.csv'``.
    namespace : str
        Topic namespace of the arm, e.g. ``'/adl003/right'``.
    n_frames, n_samples : int
        Rows of the source CSV; messages written per joint topic (rows with finite shoulder,
        elbow and wrist).
    window_start_ns, window_end_ns : int
        Stamps of the trial's first and last row (written or not).
    first_stamp_ns, last_stamp_ns : int or None
        Stamps of the first and last written sample; ``None`` if none was written.

    """

    subject: str
    task: str
    side: str
    k: int
    name: str
    source: str
    namespace: str
    n_frames: int
    n_samples: int
    window_start_ns: int
    window_end_ns: int
    first_stamp_ns: int | None
    last_stamp_ns: int | None


def seconds_to_ns(value: float | str | Decimal) -> int:
    """Convert seconds to integer nanoseconds through decimal arithmetic (no float error).

    A float is taken by its shortest decimal representation; rounds half to even.

    Raises
    ------
    ValueError
        ``value`` is not a finite number.

    """
    try:
        number = value if isinstance(value, Decimal) else Decimal(str(value))
    except InvalidOperation as err:
        msg = f'expected a number of seconds, got {value!r}'
        raise ValueError(msg) from err
    if not number.is_finite():
        msg = f'expected a finite number of seconds, got {value!r}'
        raise ValueError(msg)
    return int((number * _NS_PER_S).to_integral_value())


def frames_to_ns(frames: NDArray[np.int64], rate_hz: float) -> NDArray[np.int64]:
    """Convert frame counts to nanoseconds exactly: ``round(frames * 1e9 / rate_hz)``.

    ``frames`` (shape (n,), >= 0) become int64 ns, rounded half up in integer arithmetic;
    ``rate_hz`` is taken by its shortest decimal representation (100.0 -> 100).
    """
    rate = Fraction(str(rate_hz))
    numerator = np.asarray(frames, dtype=object) * (2 * _NS_PER_S * rate.denominator)
    result = (numerator + rate.numerator) // (2 * rate.numerator)
    return np.asarray(result, dtype=np.int64).reshape(np.shape(frames))


def trial_stamps_ns(trials: Sequence[Trial], *, start_stamp_ns: int,
                    trial_gap_ns: int) -> list[NDArray[np.int64]]:
    """Place trials one after another on one timeline (see the module docstring).

    Within a trial, row i is at ``frames_to_ns(frame_i - frame_0)`` after its first row,
    with ``frame = rint(t_s * rate_hz)``, so no float error accumulates.

    Returns
    -------
    list of numpy.ndarray, each shape (n_j,), int64
        Stamp of every row of every trial, in the order of ``trials``.

    """
    stamps: list[NDArray[np.int64]] = []
    base_ns = int(start_stamp_ns)
    for trial in trials:
        frames = trial.frame_index
        relative = frames - frames[0]
        stamps.append(base_ns + frames_to_ns(relative, trial.rate_hz))
        end_ns = int(frames_to_ns(np.asarray([relative[-1] + 1]), trial.rate_hz)[0])
        base_ns += end_ns + int(trial_gap_ns)
    return stamps


def joint_topic(subject: str, side: str, joint: str) -> str:
    """Return the topic of one joint, e.g. ``'/adl003/right/wrist/pose'``."""
    return f'/{subject.lower()}/{SIDE_WORDS[side]}/{joint}/pose'


def subject_streams(trials: Sequence[Trial], *, start_stamp_ns: int,
                    trial_gap_ns: int,
                    root: Path | None = None) -> tuple[list[PoseStream], list[TrialSegment]]:
    """Build the pose streams and trial segments of one subject's trials (recorded order).

    Rows where shoulder, elbow or wrist is missing are left out of all three streams.
    ``root`` (the dataset folder) names sources relative to it, else ``<subject>/<file>``.

    Returns
    -------
    streams : list of PoseStream
        Per side present and joint: R before L; shoulder, elbow, wrist.
    segments : list of TrialSegment
        One per trial, in the given order.

    """
    all_stamps = trial_stamps_ns(trials, start_stamp_ns=start_stamp_ns,
                                 trial_gap_ns=trial_gap_ns)
    pieces: dict[str, tuple[list[NDArray[np.int64]], list[NDArray[np.float64]]]] = {}
    segments: list[TrialSegment] = []
    for trial, stamps in zip(trials, all_stamps):
        mask = trial.valid_mask
        kept = stamps[mask]
        joints = {'shoulder': trial.shoulder_m, 'elbow': trial.elbow_m, 'wrist': trial.wrist_m}
        for joint in JOINTS:
            topic = joint_topic(trial.subject, trial.side, joint)
            stamp_list, position_list = pieces.setdefault(topic, ([], []))
            stamp_list.append(kept)
            position_list.append(joints[joint][mask])
        if root is not None and trial.path.is_relative_to(root):
            source = trial.path.relative_to(root).as_posix()
        else:
            source = f'{trial.subject}/{trial.path.name}'
        segments.append(TrialSegment(
            subject=trial.subject, task=trial.task, side=trial.side, k=trial.index,
            name=trial.name, source=source,
            namespace=f'/{trial.subject.lower()}/{SIDE_WORDS[trial.side]}',
            n_frames=trial.n_samples, n_samples=int(mask.sum()),
            window_start_ns=int(stamps[0]), window_end_ns=int(stamps[-1]),
            first_stamp_ns=int(kept[0]) if kept.size else None,
            last_stamp_ns=int(kept[-1]) if kept.size else None,
        ))
    streams: list[PoseStream] = []
    subjects = sorted({t.subject for t in trials})
    for subject in subjects:
        for side in SIDES:
            for joint in JOINTS:
                topic = joint_topic(subject, side, joint)
                if topic in pieces:
                    stamp_list, position_list = pieces[topic]
                    streams.append(PoseStream(topic=topic,
                                              stamps_ns=np.concatenate(stamp_list),
                                              positions_m=np.concatenate(position_list)))
    return streams, segments


def make_bag(output_dir: Path | str, subjects: Iterable[str] | None = None, *,
             root: Path | str | None = None, sides: Iterable[str] = SIDES,
             tasks: Iterable[str] = TASKS, trial_gap_s: float | str = DEFAULT_TRIAL_GAP_S,
             start_stamp_s: float | str = DEFAULT_START_STAMP_S, storage: str = 'mcap',
             compression: str | None = None, overwrite: bool = False,
             log: Callable[[str], None] | None = None) -> tuple[BagSummary, list[TrialSegment]]:
    """Write a bag of UE_ADL joint poses plus its ``trials.json``.

    Parameters
    ----------
    subjects : iterable of str, optional
        Subject ids; default all subjects of ``subjects.csv``.
    root : pathlib.Path or str, optional
        Dataset folder; default :func:`reach_eval.ue_adl.default_dataset_root`.
    sides, tasks : iterable of str
        Sides (``R``, ``L``) and tasks (``F``, ``A``) to include.
    trial_gap_s, start_stamp_s : float or str
        Empty time between a subject's trials (>= 0); stamp of each subject's first sample,
        s since the epoch.
    storage, compression : str
        ``'mcap'`` or ``'sqlite3'``; ``'none'`` or ``'zstd'`` (default zstd for MCAP only).
    log : callable, optional
        Receives one progress line per subject.

    Returns
    -------
    summary : BagSummary
    segments : list of TrialSegment
        The content of ``trials.json``.

    Raises
    ------
    DatasetError
        Unknown subject or a bad trial file.
    BagError
        The bag cannot be written (e.g. it exists and ``overwrite`` is false).
    ValueError
        A negative or non-finite gap or start stamp.

    """
    root_path = default_dataset_root() if root is None else Path(root)
    gap_ns = seconds_to_ns(trial_gap_s)
    start_ns = seconds_to_ns(start_stamp_s)
    if gap_ns < 0:
        msg = f'trial_gap_s: expected >= 0, got {trial_gap_s!r}'
        raise ValueError(msg)
    if not 0 <= start_ns < _MAX_STAMP_S * _NS_PER_S:
        msg = f'start_stamp_s: expected 0 <= s < 2**31, got {start_stamp_s!r}'
        raise ValueError(msg)
    if compression is None:
        compression = 'zstd' if storage == 'mcap' else 'none'
    infos = load_subjects(root_path)
    subject_list = list(infos) if subjects is None else list(dict.fromkeys(subjects))
    side_list, task_list = list(sides), list(tasks)
    streams: list[PoseStream] = []
    segments: list[TrialSegment] = []
    for subject in subject_list:
        trials = load_person(subject, root_path, tasks=task_list, sides=side_list)
        subject_stream, subject_segments = subject_streams(
            trials, start_stamp_ns=start_ns, trial_gap_ns=gap_ns, root=root_path)
        streams.extend(subject_stream)
        segments.extend(subject_segments)
        if log is not None:
            written = sum(s.n_samples for s in subject_segments)
            frames = sum(s.n_frames for s in subject_segments)
            span_s = (subject_segments[-1].window_end_ns - start_ns) / _NS_PER_S
            log(f'{subject}: {len(trials)} trials ({" ".join(t.name for t in trials)}), '
                f'{written} of {frames} frames valid, timeline {span_s:.2f} s')
    document = {
        'format': TRIALS_FORMAT,
        'description': 'Ground-truth segmentation: where each source trial lies in the bag.',
        'dataset': 'UE_ADLdatabase (https://github.com/MiaH-kin/UE_ADLdatabase), extracted',
        'frame_id': DEFAULT_FRAME_ID,
        'joints': list(JOINTS),
        'topic_pattern': '/<subject lower>/<right|left>/<joint>/pose',
        'start_stamp_ns': start_ns,
        'trial_gap_ns': gap_ns,
        'trials': [asdict(s) for s in segments],
    }
    sidecar = (json.dumps(document, indent=1) + '\n').encode('utf-8')
    summary = write_pose_bag(output_dir, streams, frame_id=DEFAULT_FRAME_ID, storage=storage,
                             compression=compression, overwrite=overwrite,
                             sidecar_files={TRIALS_FILE: sidecar})
    return summary, segments


def load_segments(bag_dir: Path | str) -> list[TrialSegment]:
    """Read ``trials.json`` of a bag written by :func:`make_bag` (segments in file order).

    Raises
    ------
    BagError
        Missing or malformed ``trials.json``.

    """
    path = Path(bag_dir) / TRIALS_FILE
    try:
        document = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        msg = f'{path}: expected a readable JSON file ({err})'
        raise BagError(msg) from err
    if not isinstance(document, dict) or document.get('format') != TRIALS_FORMAT:
        found = document.get('format') if isinstance(document, dict) else type(document)
        msg = f'{path}: expected format {TRIALS_FORMAT!r}, got {found!r}'
        raise BagError(msg)
    try:
        return [TrialSegment(**entry) for entry in document['trials']]
    except (KeyError, TypeError) as err:
        msg = f'{path}: expected a list "trials" of trial entries ({err})'
        raise BagError(msg) from err


def _seconds_arg(text: str) -> Decimal:
    try:
        value = Decimal(text)
    except InvalidOperation as err:
        msg = f'expected a number of seconds, got {text!r}'
        raise argparse.ArgumentTypeError(msg) from err
    if not value.is_finite() or value < 0:
        msg = f'expected a finite number of seconds >= 0, got {text!r}'
        raise argparse.ArgumentTypeError(msg)
    return value


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser of ``reach_make_bag``."""
    parser = argparse.ArgumentParser(
        prog='reach_make_bag',
        description=(
            'Write UE_ADL reaching trials (shoulder, elbow, wrist of the moving arm) into a '
            'rosbag2 bag of geometry_msgs/msg/PoseStamped, topics '
            '/<subject>/<right|left>/<shoulder|elbow|wrist>/pose, frame "world" (x forward, '
            'y left, z up, metres). Per subject, trials in recorded order (sheet task order; '
            'HandtoStart side first; k = 1..5) are placed on one timeline separated by '
            '--trial-gap-s; every subject starts at --start-stamp-s. Rows with a missing '
            "joint are left out. OUTPUT_DIR/trials.json lists every trial's stamps."),
    )
    parser.add_argument('output_dir', metavar='OUTPUT_DIR', type=Path,
                        help='bag directory to create (written atomically)')
    parser.add_argument('--subjects', nargs='+', metavar='SUBJECT',
                        help='subject ids, e.g. ADL003 ADL008 (default: all in subjects.csv)')
    parser.add_argument('--dataset-root', type=Path, metavar='PATH',
                        help='UE_ADL dataset folder (default: $HRP_UE_ADL_ROOT, else '
                             '<repo>/../shared/datasets/ue_adl)')
    parser.add_argument('--sides', nargs='+', choices=SIDES, default=list(SIDES),
                        help='moving arm(s) to include (default: R L)')
    parser.add_argument('--tasks', nargs='+', choices=TASKS, default=list(TASKS),
                        help='tasks to include, F forward, A across (default: F A)')
    parser.add_argument('--trial-gap-s', type=_seconds_arg,
                        default=Decimal(DEFAULT_TRIAL_GAP_S), metavar='S',
                        help='empty time between consecutive trials, after one sample '
                             f'period (default: {DEFAULT_TRIAL_GAP_S})')
    parser.add_argument('--start-stamp-s', type=_seconds_arg,
                        default=Decimal(DEFAULT_START_STAMP_S), metavar='S',
                        help="stamp of every subject's first sample, s since the epoch "
                             f'(default: {DEFAULT_START_STAMP_S} = 2021-01-01T00:00:00Z)')
    parser.add_argument('--storage', choices=STORAGES, default='mcap',
                        help='rosbag2 storage plugin (default: mcap)')
    parser.add_argument('--compression', choices=COMPRESSIONS, default=None,
                        help='zstd = zstd-compressed MCAP chunks (default: zstd for mcap, '
                             'none for sqlite3)')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace OUTPUT_DIR if it is an existing bag')
    return parser


def _format_size(size_bytes: int) -> str:
    if size_bytes < 1024 * 1024:
        return f'{size_bytes / 1024:.1f} KiB'
    return f'{size_bytes / (1024 * 1024):.2f} MiB'


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``reach_make_bag``; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        summary, segments = make_bag(
            args.output_dir, args.subjects, root=args.dataset_root, sides=args.sides,
            tasks=args.tasks, trial_gap_s=args.trial_gap_s, start_stamp_s=args.start_stamp_s,
            storage=args.storage, compression=args.compression, overwrite=args.overwrite,
            log=print)
    except (DatasetError, BagError, ValueError) as err:
        parser.error(str(err))
    print(f'wrote {summary.path} ({summary.storage}, compression {summary.compression}): '
          f'{len(segments)} trials, {summary.total_messages} messages')
    for topic, count in summary.message_counts.items():
        print(f'  {topic}: {count} messages')
    if summary.start_ns is not None and summary.end_ns is not None:
        duration_s = (summary.end_ns - summary.start_ns) / _NS_PER_S
        print(f'duration {duration_s:.2f} s (stamps {summary.start_ns} .. {summary.end_ns} ns)')
    print(f'size {_format_size(summary.size_bytes)} ({summary.size_bytes} bytes)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
