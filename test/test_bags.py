"""Tests of the bag bridge (msg_adapters.bag_io) and reach_make_bag, incl. the bundled bag.

Every bag is read back twice: with rosbags (read_pose_bag) and with the independent
mcap + mcap_ros2 reader. Expected stamps are recomputed here from the CSV row counts.
"""

import csv
import json
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.typesys import get_typestore, Stores
from test_ue_adl import SHEET_COLUMNS, synthetic_values, write_trial

from msg_adapters.bag_io import PoseStream, read_pose_bag, write_pose_bag
from msg_adapters.errors import BagError, BagNotFoundError
from reach_eval.ue_adl import default_dataset_root, TRIAL_HEADER
from reach_tools.make_bag import load_segments, main, make_bag

BUNDLED_BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
PERIOD_NS = 10_000_000  # 100 Hz
JOINT_COLUMNS = {'shoulder': slice(1, 4), 'elbow': slice(4, 7), 'wrist': slice(7, 10)}
SIDE_WORDS = {'R': 'right', 'L': 'left'}
KS = range(1, 6)


@pytest.fixture(scope='module')
def root() -> Path:
    return default_dataset_root()


def read_csv(path: Path) -> np.ndarray:
    """Parse a trial CSV independently of ioc_worker (NaN for 'nan')."""
    with path.open(newline='', encoding='utf-8') as stream:
        rows = list(csv.reader(stream))
    assert tuple(rows[0]) == TRIAL_HEADER
    return np.array([[float(v) for v in row] for row in rows[1:]])


def read_mcap(bag_dir: Path) -> dict[str, dict[str, list]]:
    """Read every message of the bag's .mcap file with mcap + mcap_ros2."""
    files = list(bag_dir.glob('*.mcap'))
    assert len(files) == 1
    topics: dict[str, dict[str, list]] = {}
    previous_log_ns = -1
    with files[0].open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            assert schema.name == 'geometry_msgs/msg/PoseStamped'
            assert message.log_time >= previous_log_ns  # written in time order
            previous_log_ns = message.log_time
            entry = topics.setdefault(channel.topic, {
                'stamp': [], 'log': [], 'position': [], 'orientation': [], 'frame': set()})
            stamp = decoded.header.stamp
            entry['stamp'].append(stamp.sec * 1_000_000_000 + stamp.nanosec)
            entry['log'].append(message.log_time)
            pose = decoded.pose
            entry['position'].append((pose.position.x, pose.position.y, pose.position.z))
            entry['orientation'].append((pose.orientation.x, pose.orientation.y,
                                         pose.orientation.z, pose.orientation.w))
            entry['frame'].add(decoded.header.frame_id)
    return topics


def expected_streams(sources: list[tuple[str, str, Path]], start_ns: int,
                     gap_ns: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Compute expected (stamps, positions) per topic of (subject, side, csv) trials.

    Per subject the trials follow each other: next start = previous start + n * 10 ms + gap.
    """
    base_by_subject: dict[str, int] = {}
    pieces: dict[str, tuple[list, list]] = {}
    for subject, side, path in sources:
        values = read_csv(path)
        n = values.shape[0]
        np.testing.assert_allclose(values[:, 0], np.arange(n) / 100.0, rtol=0, atol=1e-9)
        base = base_by_subject.get(subject, start_ns)
        stamps = base + PERIOD_NS * np.arange(n, dtype=np.int64)
        base_by_subject[subject] = base + n * PERIOD_NS + gap_ns
        valid = np.isfinite(values[:, 1:10]).all(axis=1)
        for joint, columns in JOINT_COLUMNS.items():
            topic = f'/{subject.lower()}/{SIDE_WORDS[side]}/{joint}/pose'
            stamp_list, position_list = pieces.setdefault(topic, ([], []))
            stamp_list.append(stamps[valid])
            position_list.append(values[valid, columns])
    return {t: (np.concatenate(s), np.concatenate(p)) for t, (s, p) in pieces.items()}


def check_bag(bag_dir: Path, expected: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Compare a bag, read with both readers, with the expected streams."""
    by_rosbags = read_pose_bag(bag_dir)
    by_mcap = read_mcap(bag_dir)
    assert set(by_rosbags) == set(expected)
    assert set(by_mcap) == set(expected)
    for topic, (stamps, positions) in expected.items():
        stream = by_rosbags[topic]
        assert len(stream) == stamps.shape[0]
        assert stream.stamps_ns.dtype == np.int64
        np.testing.assert_array_equal(stream.stamps_ns, stamps)
        np.testing.assert_allclose(stream.positions_m, positions, rtol=0, atol=1e-12)
        assert stream.frame_id == 'world'
        np.testing.assert_array_equal(stream.orientations_xyzw,
                                      np.tile([0.0, 0.0, 0.0, 1.0], (stamps.shape[0], 1)))
        entry = by_mcap[topic]
        np.testing.assert_array_equal(np.array(entry['stamp'], dtype=np.int64), stamps)
        np.testing.assert_array_equal(np.array(entry['log'], dtype=np.int64), stamps)
        np.testing.assert_allclose(np.array(entry['position']), positions, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.array(entry['orientation']),
                                      np.tile([0.0, 0.0, 0.0, 1.0], (stamps.shape[0], 1)))
        assert entry['frame'] == {'world'}
        assert not np.isnan(stream.positions_m).any()


def write_synthetic_dataset(root: Path, values_by_name: dict[str, np.ndarray]) -> None:
    """Write a one-subject dataset ADL900 (HandtoStart R, Forward before Across)."""
    row = ['ADL900', '30', 'M', '1.8', '80', 'R', 'Forward', 'Comb', 'Across', 'Drink',
           '0.3', '0.25', '0.3', '0.25']
    (root / 'ADL900').mkdir(parents=True)
    (root / 'subjects.csv').write_text(','.join(SHEET_COLUMNS) + '\n' + ','.join(row) + '\n')
    for name, values in values_by_name.items():
        write_trial(root / 'ADL900' / f'{name}.csv', values)


def test_small_bag_from_one_subject(tmp_path: Path, root: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'adl008'
    code = main([str(bag), '--subjects', 'ADL008', '--dataset-root', str(root),
                 '--trial-gap-s', '0.5', '--start-stamp-s', '1700000000.25',
                 '--compression', 'none'])
    assert code == 0
    out = capsys.readouterr().out
    assert 'ADL008: 20 trials' in out
    assert '/adl008/left/wrist/pose:' in out
    names = sorted(p.name for p in bag.iterdir())
    assert names == ['adl008.mcap', 'metadata.yaml', 'trials.json']
    assert [p.name for p in tmp_path.iterdir()] == ['adl008']  # no staging leftovers
    # ADL008: HandtoStart L; sheet order Drink, Forward, Across, Comb.
    order = ([('L', f'FL{k}') for k in KS] + [('R', f'FR{k}') for k in KS]
             + [('L', f'AL{k}') for k in KS] + [('R', f'AR{k}') for k in KS])
    sources = [('ADL008', side, root / 'ADL008' / f'{name}.csv') for side, name in order]
    start_ns = 1_700_000_000_250_000_000
    expected = expected_streams(sources, start_ns, 500_000_000)
    check_bag(bag, expected)
    segments = load_segments(bag)
    assert [s.name for s in segments] == [name for _, name in order]
    assert segments[0].window_start_ns == start_ns
    for previous, segment in zip(segments, segments[1:]):
        assert segment.window_start_ns == previous.window_end_ns + PERIOD_NS + 500_000_000
        assert segment.first_stamp_ns == segment.window_start_ns
        assert segment.last_stamp_ns == segment.window_end_ns
        assert segment.n_samples == segment.n_frames


def test_bundled_bag(root: Path) -> None:
    assert BUNDLED_BAG.is_dir(), f'bundled bag missing: {BUNDLED_BAG}'
    document = json.loads((BUNDLED_BAG / 'trials.json').read_text())
    assert document['start_stamp_ns'] == 1_609_459_200_000_000_000
    assert document['trial_gap_ns'] == 2_000_000_000
    trials = document['trials']
    ks_r = [('R', f'{t}R{k}') for t in 'FA' for k in KS]
    ks_l = [('L', f'{t}L{k}') for t in 'FA' for k in KS]
    # ADL003: R first, Forward then Across; ADL008: L first, Forward then Across.
    order_003 = ks_r[:5] + ks_l[:5] + ks_r[5:] + ks_l[5:]
    order_008 = ks_l[:5] + ks_r[:5] + ks_l[5:] + ks_r[5:]
    expected_names = ([('ADL003', n) for _, n in order_003]
                      + [('ADL008', n) for _, n in order_008])
    assert [(t['subject'], t['name']) for t in trials] == expected_names
    sources = [(t['subject'], t['side'], root / t['source']) for t in trials]
    expected = expected_streams(sources, document['start_stamp_ns'], document['trial_gap_ns'])
    check_bag(BUNDLED_BAG, expected)
    # Every trial's window holds exactly its samples on its own namespace.
    streams = read_pose_bag(BUNDLED_BAG, [f'/{s.lower()}/{w}/wrist/pose'
                                          for s in ('ADL003', 'ADL008')
                                          for w in ('right', 'left')])
    for trial in trials:
        values = read_csv(root / trial['source'])
        stream = streams[f'{trial["namespace"]}/wrist/pose']
        inside = ((stream.stamps_ns >= trial['window_start_ns'])
                  & (stream.stamps_ns <= trial['window_end_ns']))
        assert inside.sum() == trial['n_samples'] == values.shape[0]
        np.testing.assert_allclose(stream.positions_m[inside], values[:, 7:10], rtol=0,
                                   atol=1e-12)
        assert trial['first_stamp_ns'] == trial['window_start_ns']


def test_nan_rows_are_left_out(tmp_path: Path) -> None:
    first = synthetic_values(30, seed=3)
    first[[0, 4]] = np.nan  # whole rows (t kept)
    first[:, 0] = np.arange(30) / 100.0
    first[10, 5] = np.nan  # elbow_y only: the sample is dropped from all joints
    first[12, 11] = np.nan  # fingertip only: still written
    second = synthetic_values(20, seed=4)
    second[19, 8] = np.nan  # last row's wrist
    dataset = tmp_path / 'dataset'
    write_synthetic_dataset(dataset, {'FR1': first, 'AR2': second})
    summary, segments = make_bag(tmp_path / 'bag', root=dataset, trial_gap_s=1.0,
                                 start_stamp_s=100.0, compression='zstd')
    assert summary.message_counts == {f'/adl900/right/{j}/pose': 27 + 19 for j in JOINT_COLUMNS}
    expected = expected_streams(
        [('ADL900', 'R', dataset / 'ADL900' / 'FR1.csv'),
         ('ADL900', 'R', dataset / 'ADL900' / 'AR2.csv')], 100 * 10**9, 10**9)
    check_bag(tmp_path / 'bag', expected)
    stamps = read_pose_bag(tmp_path / 'bag')['/adl900/right/wrist/pose'].stamps_ns
    start_ns = 100 * 10**9
    assert start_ns not in stamps and start_ns + 4 * PERIOD_NS not in stamps
    assert start_ns + 12 * PERIOD_NS in stamps
    assert [s.n_samples for s in segments] == [27, 19]
    assert segments[0].first_stamp_ns == start_ns + PERIOD_NS
    assert segments[1].window_start_ns == start_ns + 30 * PERIOD_NS + 10**9
    assert segments[1].last_stamp_ns == segments[1].window_end_ns - PERIOD_NS


def test_write_pose_bag_skips_non_finite_and_interleaves(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    positions = rng.normal(size=(6, 3))
    positions[2, 1] = np.nan
    positions[4] = np.inf
    a = PoseStream('/a/pose', np.array([10, 20, 30, 40, 50, 60]) * 10**9, positions)
    b = PoseStream('/b/pose', np.array([15, 20, 35]) * 10**9, rng.normal(size=(3, 3)),
                   frame_id='other')
    summary = write_pose_bag(tmp_path / 'bag', [a, b], storage='sqlite3')
    assert summary.message_counts == {'/a/pose': 4, '/b/pose': 3}
    assert summary.skipped_counts == {'/a/pose': 2, '/b/pose': 0}
    assert (summary.start_ns, summary.end_ns) == (10 * 10**9, 60 * 10**9)
    streams = read_pose_bag(tmp_path / 'bag')
    np.testing.assert_array_equal(streams['/a/pose'].stamps_ns,
                                  np.array([10, 20, 40, 60]) * 10**9)
    np.testing.assert_array_equal(streams['/a/pose'].positions_m, positions[[0, 1, 3, 5]])
    assert streams['/a/pose'].frame_id == 'world'
    assert streams['/b/pose'].frame_id == 'other'


def test_overwrite_refused_without_flag(tmp_path: Path, root: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'bag'
    first = PoseStream('/a/pose', np.array([1, 2], dtype=np.int64), np.zeros((2, 3)))
    write_pose_bag(bag, [first])
    second = PoseStream('/a/pose', np.array([5], dtype=np.int64), np.ones((1, 3)))
    with pytest.raises(BagError, match='exists .*overwrite=True'):
        write_pose_bag(bag, [second])
    assert len(read_pose_bag(bag)['/a/pose']) == 2
    with pytest.raises(SystemExit) as stopped:
        main([str(bag), '--subjects', 'ADL003', '--tasks', 'F', '--sides', 'R',
              '--dataset-root', str(root)])
    assert stopped.value.code == 2
    assert 'overwrite' in capsys.readouterr().err
    write_pose_bag(bag, [second], overwrite=True)
    stream = read_pose_bag(bag)['/a/pose']
    np.testing.assert_array_equal(stream.stamps_ns, [5])
    assert [p.name for p in tmp_path.iterdir()] == ['bag']
    not_a_bag = tmp_path / 'notes'
    not_a_bag.mkdir()
    with pytest.raises(BagError, match='not a rosbag2 directory'):
        write_pose_bag(not_a_bag, [second], overwrite=True)


def test_read_errors(tmp_path: Path) -> None:
    with pytest.raises(BagNotFoundError, match='not found'):
        read_pose_bag(tmp_path / 'missing')
    with pytest.raises(FileNotFoundError, match='not found'):  # BagNotFoundError is one
        read_pose_bag(tmp_path / 'missing')
    with pytest.raises(BagError, match='expected a readable rosbag2 bag'):
        read_pose_bag(tmp_path)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    string_t = typestore.types['std_msgs/msg/String']
    bag = tmp_path / 'mixed'
    with Writer(bag, version=9) as writer:
        connection = writer.add_connection('/chatter', 'std_msgs/msg/String',
                                           typestore=typestore)
        writer.write(connection, 1, typestore.serialize_cdr(string_t(data='hi'),
                                                            'std_msgs/msg/String'))
    with pytest.raises(BagError, match="topic '/chatter': expected type "
                                       'geometry_msgs/msg/PoseStamped, got std_msgs/msg/String'):
        read_pose_bag(bag, ['/chatter'])
    with pytest.raises(BagError, match="expected a topic '/pose', the bag has: /chatter"):
        read_pose_bag(bag, ['/pose'])
    with pytest.raises(BagError, match='expected at least one geometry_msgs/msg/PoseStamped'):
        read_pose_bag(bag)


def test_stream_validation() -> None:
    with pytest.raises(BagError, match='expected an absolute ROS topic name'):
        PoseStream('wrist', np.zeros(1, dtype=np.int64), np.zeros((1, 3)))
    with pytest.raises(BagError, match='expected integer stamps_ns'):
        PoseStream('/w', np.zeros(2), np.zeros((2, 3)))
    with pytest.raises(BagError, match=r'expected positions_m of shape \(2, 3\), got \(2, 2\)'):
        PoseStream('/w', np.zeros(2, dtype=np.int64), np.zeros((2, 2)))
