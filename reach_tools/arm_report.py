"""Console script ``reach_arm_report``: the arm model applied to recorded reaches.

Reads shoulder/elbow/wrist poses from a rosbag2 bag (default: the bundled real bag) or the
UE-ADL CSVs, splits them into movements at gaps, applies the observation transform
q_obs = G(t_s, t_e, t_w) of the 3-DoF arm model and prints, per person and arm, joint-angle
ranges against the model's limits, the distance from the model and the segment lengths.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
import sys
import time

import numpy as np

from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams, check_side
from ioc_worker.errors import ArmModelError
from ioc_worker.observed_arm import format_summary_table, summarize_observed_arm
from msg_adapters.bag_io import read_pose_bag
from reach_common.persistence import atomic_write_json
from reach_eval.errors import DatasetError
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects

JOINTS = ('shoulder', 'elbow', 'wrist')
DEFAULT_BAG_NAME = 'ue_adl_adl003_adl008'


def default_bag_path() -> Path:
    """Return the bundled real bag: in the source tree, else in the installed share dir."""
    in_source = Path(__file__).resolve().parents[1] / 'bags' / DEFAULT_BAG_NAME
    if in_source.exists():
        return in_source
    candidates = [in_source]
    try:
        # A colcon install: the share directory is found through the ament index.
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory('human_reach_prediction'))
        candidates.append(share / 'bags' / DEFAULT_BAG_NAME)
    except (ImportError, LookupError, OSError, ValueError):
        pass
    candidates.append(Path(sys.prefix) / 'share' / 'human_reach_prediction' / 'bags'
                      / DEFAULT_BAG_NAME)
    for candidate in candidates[1:]:
        if candidate.exists():
            return candidate
    msg = f'bundled bag {DEFAULT_BAG_NAME!r} not found; looked in ' + ', '.join(
        str(c) for c in candidates)
    raise FileNotFoundError(msg)


def arms_from_bag(path: Path, gap_s: float) -> dict[str, list[tuple[np.ndarray, ...]]]:
    """Group a bag's ``<namespace>/{shoulder,elbow,wrist}/pose`` topics into arms and movements.

    Joints are matched on identical header stamps (a stamp missing a joint is dropped); the
    stream is split into movements where consecutive stamps are more than ``gap_s`` apart.

    Returns
    -------
    dict
        Namespace -> list of (shoulder_m, elbow_m, wrist_m) arrays, each (n_i, 3).
    """
    streams = read_pose_bag(path)
    by_namespace: dict[str, dict[str, object]] = defaultdict(dict)
    for topic, stream in streams.items():
        parts = topic.rstrip('/').split('/')
        if len(parts) >= 3 and parts[-1] == 'pose' and parts[-2] in JOINTS:
            by_namespace['/'.join(parts[:-2]) or '/'][parts[-2]] = stream
    arms = {}
    for namespace, joints in sorted(by_namespace.items()):
        if set(joints) != set(JOINTS):
            print(f'skipping {namespace}: has {sorted(joints)}, needs {list(JOINTS)}',
                  file=sys.stderr)
            continue
        stamps = joints['shoulder'].stamps_ns
        for joint in JOINTS[1:]:
            stamps = np.intersect1d(stamps, joints[joint].stamps_ns)
        positions = []
        for joint in JOINTS:
            stream = joints[joint]
            index = np.searchsorted(stream.stamps_ns, stamps)
            positions.append(stream.positions_m[index])
        breaks = np.flatnonzero(np.diff(stamps) > gap_s * 1e9) + 1
        arms[namespace] = [tuple(p[a:b] for p in positions) for a, b in
                           zip(np.r_[0, breaks], np.r_[breaks, len(stamps)])]
    return arms


def side_of_namespace(namespace: str, default: str | None) -> str:
    """Return 'R' or 'L' from a namespace ending in right/left, else the default."""
    last = namespace.rstrip('/').split('/')[-1].lower()
    if last in ('right', 'r', 'left', 'l'):
        return check_side(last)
    if default is None:
        msg = (f'cannot tell the arm side of namespace {namespace!r}; '
               'pass --side R or --side L')
        raise ArmModelError(msg)
    return check_side(default)


def params_for(subject: str | None, side: str, root: Path | None) -> ArmParams:
    """Return arm parameters from the subject sheet if the subject is known, else defaults."""
    if subject is not None and root is not None:
        try:
            info = load_subjects(root).get(subject.upper())
        except DatasetError:
            info = None
        if info is not None:
            return arm_params_from_anthropometry(
                info.height_m, info.mass_kg, 'F' if info.gender == 'F' else 'M',
                upper_arm_m=info.upper_arm_m[side], forearm_m=info.forearm_m[side])
    return arm_params_from_anthropometry()


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_arm_report',
        description='Apply the 3-DoF arm model observation transform G to recorded '
                    'reaches and report joint-angle ranges vs the model limits, the '
                    'residual of the observed arm from the model, and segment lengths.')
    source = parser.add_mutually_exclusive_group()
    source.add_argument('bag', nargs='?', type=Path,
                        help=f'rosbag2 bag (MCAP or sqlite3) with <ns>/shoulder/pose, '
                             f'<ns>/elbow/pose, <ns>/wrist/pose topics (PoseStamped, world '
                             f'frame); default: the bundled bags/{DEFAULT_BAG_NAME}')
    source.add_argument('--dataset', action='store_true',
                        help='read every trial of the UE-ADL CSV dataset instead of a bag')
    parser.add_argument('--dataset-root', type=Path, default=None,
                        help='UE-ADL dataset folder (default: $HRP_UE_ADL_ROOT or '
                             '../shared/datasets/ue_adl); its subjects.csv gives height, '
                             'mass and measured lengths of known subjects')
    parser.add_argument('--side', choices=['R', 'L'], default=None,
                        help='arm side for bag namespaces that do not end in right/left')
    parser.add_argument('--gap-s', type=float, default=0.5,
                        help='a gap between stamps longer than this splits movements '
                             '(default 0.5 s)')
    parser.add_argument('--json', type=Path, default=None,
                        help='also write the summaries as JSON to this file')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the report; return 0, or exit 2 with ``reach_arm_report: error: ...``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    started = time.perf_counter()
    try:
        root = args.dataset_root or default_dataset_root()
    except DatasetError as err:
        root = None
        if args.dataset:
            parser.error(str(err))
    summaries = []
    try:
        if args.dataset:
            print(f'reading the UE-ADL dataset in {root}', file=sys.stderr)
            for subject in sorted(load_subjects(root)):
                trials = load_person(subject, root)
                for side in ('R', 'L'):
                    movements = [(t.shoulder_m[t.valid_mask], t.elbow_m[t.valid_mask],
                                  t.wrist_m[t.valid_mask]) for t in trials if t.side == side]
                    if movements:
                        summaries.append(summarize_observed_arm(
                            movements, side, params_for(subject, side, root),
                            f'{subject} {side}'))
            source = str(root)
        else:
            bag = args.bag or default_bag_path()
            print(f'reading bag {bag}', file=sys.stderr)
            arms = arms_from_bag(bag, args.gap_s)
            if not arms:
                parser.error(f'no shoulder/elbow/wrist pose topics in {bag}')
            for namespace, movements in arms.items():
                side = side_of_namespace(namespace, args.side)
                subject = namespace.strip('/').split('/')[0] or None
                summaries.append(summarize_observed_arm(
                    movements, side, params_for(subject, side, root), namespace))
            source = str(bag)
    except (ArmModelError, DatasetError, FileNotFoundError, ValueError) as err:
        parser.error(str(err))

    print(f'Observation transform q_obs = G(shoulder, elbow, wrist) on {source}')
    print(format_summary_table(summaries))
    n_samples = sum(s.n_samples for s in summaries)
    worst = min(min(s.fraction_within_limits) for s in summaries)
    print(f'{len(summaries)} arms, {sum(s.n_movements for s in summaries)} movements, '
          f'{n_samples} samples in {time.perf_counter() - started:.1f} s; lowest share '
          f'inside the joint limits: {100 * worst:.1f} %')
    if args.json is not None:
        atomic_write_json(args.json, {'source': source,
                                      'arms': [s.to_dict() for s in summaries]})
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
