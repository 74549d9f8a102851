"""Fixtures shared by the test modules."""

import threading
import time

import numpy as np
import pytest

from hybrid_predictor.promp import ProMP
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters.bag_io import read_pose_bag
from reach_eval.ue_adl import load_person, load_subjects
from reach_tools.arm_report import default_bag_path


@pytest.fixture(scope='module')
def adl003():
    """ADL003's right arm model and its first two right-arm trials (UE-ADL)."""
    info = load_subjects()['ADL003']
    trials = [t for t in load_person('ADL003') if t.side == 'R'][:2]
    params = arm_params_from_anthropometry(
        height_m=info.height_m, mass_kg=info.mass_kg, upper_arm_m=info.upper_arm_m['R'],
        forearm_m=info.forearm_m['R'])
    return params, trials


@pytest.fixture(scope='module')
def reaches():
    """Return ADL003's first three right-arm reaches from the bundled bag: (t, (n, 9))."""
    topics = [f'/adl003/right/{j}/pose' for j in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(default_bag_path(), topics)
    t = streams[topics[0]].stamps_ns * 1e-9
    x = np.concatenate([streams[k].positions_m for k in topics], axis=1)
    parts = np.split(np.arange(t.size), np.flatnonzero(np.diff(t) > 0.1) + 1)
    return [(t[p] - t[p[0]], x[p]) for p in parts[:3]]


@pytest.fixture(scope='module')
def promp(reaches):
    """Return a ProMP seeded by the first real reach (wide prior), updated by the second."""
    t0, x0 = reaches[0]
    model = ProMP.from_seed(x0[::4], float(t0[-1]), prior_std_m=0.1, n_basis=10,
                            noise_std_m=0.005)
    return model.update(*reaches[1])


# ------------------------------------------------------------ ROS probes of the node tests


class ReceivedMessages:
    """What a probe node received: message lists and the latest ``/diagnostics`` per status."""

    def __init__(self):
        self.lock = threading.Lock()
        self.diagnostics = {}
        self.diagnostics_received = {}

    def keep(self, target, stamped=False):
        """Return a callback appending each message, as (receipt time, msg) if ``stamped``."""
        def callback(msg):
            with self.lock:
                target.append((time.monotonic(), msg) if stamped else msg)
        return callback

    def on_diagnostics(self, msg):
        with self.lock:
            for status in msg.status:
                self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}
                self.diagnostics_received[status.name] = time.monotonic()

    def diag(self, name_part):
        """Latest /diagnostics values of the status whose name contains ``name_part``."""
        with self.lock:
            for name, values in self.diagnostics.items():
                if name_part in name:
                    return dict(values)
        return {}
