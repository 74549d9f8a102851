"""Rerun view: pure archetype helpers, and an .rrd of a real excerpt read back.

The predictions bag of the excerpt is made by the real predictor core (seeding off, so it
runs in a second) on the bundled bag's ADL008 right arm (FR1-FR3), converted with the
real message adapters and written with rosbags, as ``reach_record`` writes it; no ROS
graph is needed.
"""

from pathlib import Path
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from rclpy.duration import Duration
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from hybrid_predictor.config import PredictorConfig, SeedingConfig
from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters import (
    CHI2_3_95, point_cloud_from_distribution, pose_stamped_from_position,
)
from msg_adapters.bag_io import jazzy_typestore, read_pose_bag
from msg_adapters.json_messages import PredictionInfo, string_from_prediction_info
from reach_tools import rerun_view
from reach_tools.rerun_view import (
    ellipsoid_axes_from_covariances, ellipsoids_from_prediction, observed_arms_from_bag,
    predictions_from_bag, rrd_entity_rows, ViewError, write_rrd,
)

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
NAMESPACE = '/adl008/right'
JOINTS = ('shoulder', 'elbow', 'wrist')
NS = 1_000_000_000


def test_ellipsoid_axes_rebuild_the_covariance():
    rotation = Rotation.from_euler('xyz', [0.3, -0.7, 1.1]).as_matrix()
    variances = np.array([1e-6, 4e-6, 9e-6])
    cov = rotation @ np.diag(variances) @ rotation.T
    half, quats = ellipsoid_axes_from_covariances(np.stack([cov, np.diag(variances)]))
    np.testing.assert_allclose(half[0], np.sqrt(CHI2_3_95 * variances), rtol=1e-9)
    for h, q, c in zip(half, quats, (cov, np.diag(variances))):
        r = Rotation.from_quat(q).as_matrix()
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ np.diag(h ** 2 / CHI2_3_95) @ r.T, c, atol=1e-15)
    with pytest.raises(ValueError, match='shape'):
        ellipsoid_axes_from_covariances(np.eye(3))
    with pytest.raises(ValueError, match='finite'):
        ellipsoid_axes_from_covariances(np.full((1, 3, 3), np.nan))


def test_ellipsoids_every_fifth_step_of_elbow_and_wrist():
    n_steps = 23
    means = np.random.default_rng(0).normal(size=(n_steps, 3, 3))
    cov = np.tile(np.eye(3) * 1e-4, (n_steps, 3, 1, 1))
    ellipsoids = ellipsoids_from_prediction(means, cov, (0, 1, 2), stride=5)
    centers = np.asarray(ellipsoids.centers.as_arrow_array().to_pylist())
    # steps 0, 5, 10, 15, 20 and the last (22), elbow then wrist at each
    expected = means[[0, 5, 10, 15, 20, 22]][:, [1, 2]].reshape(-1, 3)
    np.testing.assert_allclose(centers, expected, rtol=1e-6)
    with pytest.raises(ValueError, match='stride'):
        ellipsoids_from_prediction(means, cov, (0, 1, 2), stride=0)


def _write_predictions_bag(path, stop_ns):
    """Run the real core on the excerpt; write distribution + info as reach_record does."""
    streams = read_pose_bag(BAG, topics=[f'{NAMESPACE}/{j}/pose' for j in JOINTS])
    shoulder, elbow, wrist = (streams[f'{NAMESPACE}/{j}/pose'] for j in JOINTS)
    keep = shoulder.stamps_ns <= stop_ns
    core = PredictorCore('adl008', 'R', arm_params_from_anthropometry(1.75, 75.0, 'M'),
                         PredictorConfig(seeding=SeedingConfig(enabled=False)))
    typestore = jazzy_typestore()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    cloud_conn = writer.add_connection(f'{NAMESPACE}/prediction/distribution',
                                       'sensor_msgs/msg/PointCloud2', typestore=typestore)
    info_conn = writer.add_connection(f'{NAMESPACE}/prediction/info', 'std_msgs/msg/String',
                                      typestore=typestore)
    n = 0
    with threadpool_limits(1):
        for i in np.flatnonzero(keep):
            stamp_ns = int(shoulder.stamps_ns[i])
            out = core.push_sample(stamp_ns / NS, shoulder.positions_m[i], elbow.positions_m[i],
                                   wrist.positions_m[i])
            if out is None:
                continue
            cloud = point_cloud_from_distribution(out.stamp_s, 'world', out.t_s, out.means_m,
                                                  out.covariances_m2)
            info = string_from_prediction_info(PredictionInfo(
                'adl008', out.movement_id, out.phase,
                tuple(float(p) for p in out.target_probabilities), out.model_version,
                out.status, out.stamp_s))
            writer.write(cloud_conn, stamp_ns + 3_000_000, serialize_message(cloud))
            writer.write(info_conn, stamp_ns + 3_000_000, serialize_message(info))
            n += 1
    core.close()
    writer.close()
    return n


@pytest.fixture(scope='module')
def excerpt(tmp_path_factory):
    arms = observed_arms_from_bag(BAG, [NAMESPACE])
    start_ns = int(arms[NAMESPACE].stamps_ns[0])
    stop_ns = start_ns + 13 * NS   # FR1-FR3 of ADL008's right arm
    bag = tmp_path_factory.mktemp('rerun') / 'predictions'
    n_predictions = _write_predictions_bag(bag, stop_ns)
    return bag, start_ns, stop_ns, n_predictions


def test_rrd_of_a_real_excerpt_reads_back_with_its_entities(excerpt, tmp_path):
    bag, start_ns, stop_ns, n_predictions = excerpt
    assert n_predictions > 50
    recorded = predictions_from_bag(bag)
    assert list(recorded) == [NAMESPACE]
    assert len(recorded[NAMESPACE].predictions) == n_predictions
    assert recorded[NAMESPACE].bad == 0
    out = tmp_path / 'view.rrd'
    stats = write_rrd(out, BAG, bag, [NAMESPACE], start_ns=start_ns, stop_ns=stop_ns,
                      ellipsoid_stride=5)
    assert out.read_bytes()[:4] == b'RRF2'
    assert not list(tmp_path.glob('.*.tmp'))
    n_samples = int(np.sum((read_pose_bag(BAG, [f'{NAMESPACE}/wrist/pose'])
                            [f'{NAMESPACE}/wrist/pose'].stamps_ns <= stop_ns)))
    rows = rrd_entity_rows(out)
    base = NAMESPACE.strip('/')
    assert rows[f'{base}/observed/joints'] == rows[f'{base}/observed/arm'] == n_samples
    for name in ('elbow_mean', 'wrist_mean', 'ellipsoids'):
        assert rows[f'{base}/prediction/{name}'] == n_predictions
    assert rows[f'{base}/info/phase'] == n_predictions
    assert rows[f'{base}/info/target_probability/0'] > 0
    assert {k: v for k, v in rows.items() if k} == stats.rows


def test_every_n_thins_the_predictions_and_errors_are_clear(excerpt, tmp_path):
    bag, start_ns, stop_ns, n_predictions = excerpt
    stats = write_rrd(tmp_path / 'thin.rrd', BAG, bag, [NAMESPACE], start_ns=start_ns,
                      stop_ns=stop_ns, every_n=4)
    assert stats.rows['adl008/right/prediction/ellipsoids'] == (n_predictions + 3) // 4
    with pytest.raises(ViewError, match='not found'):
        write_rrd(tmp_path / 'x.rrd', BAG, tmp_path / 'missing', [NAMESPACE])
    with pytest.raises(ViewError, match='/nobody'):
        write_rrd(tmp_path / 'x.rrd', BAG, None, ['/nobody'])
    assert not (tmp_path / 'x.rrd').exists()
    assert rerun_view.main(['--save', str(tmp_path / 'y.rrd'), str(tmp_path / 'no_bag')]) == 2


def test_command_line_saves_observations(tmp_path, capsys):
    out = tmp_path / 'obs.rrd'
    assert rerun_view.main([str(BAG), '--namespaces', NAMESPACE, '--start-offset-s', '27',
                            '--duration-s', '2', '--save', str(out)]) == 0
    assert 'adl008/right/observed/arm' in capsys.readouterr().out
    rows = rrd_entity_rows(out)
    assert 150 <= rows['adl008/right/observed/arm'] <= 201


def test_live_view_logs_real_poses_and_predictions_from_topics(excerpt, tmp_path):
    from geometry_msgs.msg import PoseStamped
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String

    from reach_ros.qos import INFO_QOS, PREDICTION_QOS
    from reach_tools.ros_common import wait_until

    bag, _, _, _ = excerpt
    recorded = predictions_from_bag(bag)[NAMESPACE]
    namespace = f'/live{uuid.uuid4().hex[:8]}/right'
    out = tmp_path / 'live.rrd'
    viewer = subprocess.Popen(
        [sys.executable, '-m', 'reach_tools.rerun_view', '--live', '--namespaces', namespace,
         '--save', str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node('live_view_test', context=context)
    n_samples, n_predictions = 150, 20
    try:
        poses = {j: node.create_publisher(PoseStamped, f'{namespace}/{j}/pose', 100)
                 for j in JOINTS}
        cloud_pub = node.create_publisher(PointCloud2, f'{namespace}/prediction/distribution',
                                          PREDICTION_QOS)
        info_pub = node.create_publisher(String, f'{namespace}/prediction/info', INFO_QOS)
        publishers = [*poses.values(), cloud_pub, info_pub]
        assert wait_until(lambda: all(p.get_subscription_count() for p in publishers), 30.0)
        streams = read_pose_bag(BAG, topics=[f'{NAMESPACE}/{j}/pose' for j in JOINTS])
        for i in range(n_samples):
            for joint in JOINTS:
                stream = streams[f'{NAMESPACE}/{joint}/pose']
                poses[joint].publish(pose_stamped_from_position(
                    stream.stamps_ns[i] / NS, stream.positions_m[i], 'world'))
            time.sleep(0.004)
        for p, info in zip(recorded.predictions[:n_predictions], recorded.infos):
            cloud_pub.publish(point_cloud_from_distribution(p.stamp_ns / NS, 'world', p.t_s,
                                                            p.means_m, p.covariances_m2))
            info_pub.publish(string_from_prediction_info(PredictionInfo(
                'adl008', 0, info.phase, info.target_probabilities, None, info.status,
                info.stamp_ns / NS)))
            time.sleep(0.01)   # the predictor's pace at 100 Hz (its publishers keep 2)
        assert all(p.wait_for_all_acked(Duration(seconds=5)) for p in (cloud_pub, info_pub))
        time.sleep(1.0)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
        viewer.send_signal(signal.SIGINT)
        output, _ = viewer.communicate(timeout=30)
    assert viewer.returncode == 0, output
    rows = rrd_entity_rows(out)
    base = namespace.strip('/')
    # poses are subscribed BEST_EFFORT (as the predictor does): allow a few losses
    assert 0.9 * n_samples <= rows[f'{base}/observed/arm'] <= n_samples, output
    for name in ('prediction/wrist_mean', 'prediction/ellipsoids', 'info/phase'):
        assert rows[f'{base}/{name}'] == n_predictions, output


def _free_port() -> int:
    import socket
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def test_connect_streams_to_a_running_rerun_server(tmp_path):
    """--connect delivers to a real Rerun gRPC server (``rerun --save``, the viewer's receiver)."""
    port, out = _free_port(), tmp_path / 'received.rrd'
    # Its own process group: the ``rerun`` entry point runs the viewer binary as a child,
    # and both are stopped together; the log goes to a file, which no child can hold open.
    log_path = tmp_path / 'server.log'
    with log_path.open('w') as log_file:
        server = subprocess.Popen([str(Path(sys.executable).with_name('rerun')), '--port',
                                   str(port), '--save', str(out)],
                                  stdout=log_file, stderr=subprocess.STDOUT,
                                  start_new_session=True)
    try:
        from reach_tools.ros_common import wait_until

        # generous waits: the shared 2-core machine can be slow to start the server
        assert wait_until(lambda: _listening(port), 60.0)
        code = subprocess.run(
            [sys.executable, '-m', 'reach_tools.rerun_view', str(BAG), '--namespaces', NAMESPACE,
             '--start-offset-s', '27', '--duration-s', '2', '--connect', str(port),
             '--connect-timeout-s', '60'],
            capture_output=True, text=True, timeout=180)
        assert code.returncode == 0, code.stderr
        assert '-> viewer' in code.stdout
        expected = rrd_entity_rows(_saved_excerpt(tmp_path))
        # ``rerun --save`` writes what it receives as it comes (measured: the whole stream
        # is in the file before the server is stopped): wait for it there, then stop it.
        wait_until(lambda: _rows_or_none(out) == expected, 60.0)
    finally:
        log = _stop(server, log_path)
    rows = rrd_entity_rows(out)
    assert rows == expected, log
    assert 150 <= rows['adl008/right/observed/arm'] <= 201


def _rows_or_none(path: Path):
    """Entity rows of an .rrd that may still be written to (None while unreadable)."""
    try:
        return rrd_entity_rows(path)
    except Exception:  # noqa: B902 - a partly written file: not there yet
        return None


def _stop(server: subprocess.Popen, log_path: Path) -> str:
    """Stop the server's process group (SIGTERM, SIGKILL after 30 s); return its log.

    Not SIGINT: a process started in the background by a non-interactive shell inherits
    SIGINT ignored, and the server then never stopped (seen in fresh-clone CI runs started
    with ``&``). Its data is checked in the file before the stop, so a graceful end is not
    needed.
    """
    import os

    os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(timeout=30)
        note = ''
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=30)
        note = '\n[rerun did not exit within 30 s of SIGTERM: killed]'
    return log_path.read_text(errors='replace') + note


def _listening(port: int) -> bool:
    import socket
    with socket.socket() as sock:
        return sock.connect_ex(('127.0.0.1', port)) == 0


def _saved_excerpt(tmp_path: Path) -> Path:
    out = tmp_path / 'saved.rrd'
    assert rerun_view.main([str(BAG), '--namespaces', NAMESPACE, '--start-offset-s', '27',
                            '--duration-s', '2', '--save', str(out)]) == 0
    return out


def test_spawn_without_a_display_and_bad_urls_are_clear_errors(monkeypatch, capsys):
    monkeypatch.delenv('DISPLAY', raising=False)
    monkeypatch.delenv('WAYLAND_DISPLAY', raising=False)
    assert rerun_view.main([str(BAG), '--spawn']) == 2
    assert 'no display' in capsys.readouterr().err
    assert rerun_view.main([str(BAG), '--connect', 'http://example.org']) == 2
    assert 'rerun+http://HOST:PORT/proxy' in capsys.readouterr().err
    assert rerun_view.viewer_url('9876') == 'rerun+http://127.0.0.1:9876/proxy'
    assert Path(rerun_view.viewer_executable()).name == 'rerun'
    with pytest.raises(SystemExit) as info:
        rerun_view.main([str(BAG)])
    assert info.value.code == 2
    assert 'reach_rerun: error: expected --save' in capsys.readouterr().err
