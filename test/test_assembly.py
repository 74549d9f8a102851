"""Assembling shoulder/elbow/wrist samples by stamp, with every kind of bad input."""

import numpy as np
import pytest

from hybrid_predictor.assembly import AssemblyConfig, SampleAssembler
from hybrid_predictor.errors import AssemblyError

MS = 1_000_000


def frame(assembler, stamp_ns, order=('shoulder', 'elbow', 'wrist'), value=0.0):
    out = []
    for joint in order:
        out.extend(assembler.add(joint, stamp_ns, np.full(3, value)).samples)
    return out


def test_frames_complete_in_any_order():
    assembler = SampleAssembler()
    assert frame(assembler, 10 * MS, ('wrist', 'shoulder'))[:1] == []
    samples = assembler.add('elbow', 10 * MS, np.ones(3)).samples
    assert [s.stamp_ns for s in samples] == [10 * MS]
    assert samples[0].t_s == pytest.approx(0.01)
    np.testing.assert_array_equal(samples[0].elbow_m, np.ones(3))


def test_duplicates_out_of_order_and_non_finite_are_dropped_with_reasons():
    assembler = SampleAssembler()
    frame(assembler, 20 * MS)
    assert assembler.add('wrist', 30 * MS, np.zeros(3)).dropped is None
    assert assembler.add('wrist', 30 * MS, np.zeros(3)).dropped == 'duplicate'
    assert assembler.add('wrist', 10 * MS, np.zeros(3)).dropped == 'out_of_order'
    assert assembler.add('elbow', 40 * MS, [np.nan, 0, 0]).dropped == 'non_finite'
    assert assembler.add('elbow', 40 * MS, [np.inf, 0, 0]).dropped == 'non_finite'
    assert assembler.dropped == {'duplicate': 1, 'out_of_order': 1, 'non_finite': 2}


def test_missing_joint_gives_up_incomplete_frames():
    # Only the wrist arrives: nothing is emitted and old frames are given up.
    assembler = SampleAssembler(AssemblyConfig(max_pending_ns=50 * MS))
    for k in range(20):
        assert assembler.add('wrist', k * 10 * MS, np.zeros(3)).samples == []
    assert assembler.dropped['incomplete'] >= 14
    # When all joints return, frames flow again.
    assert len(frame(assembler, 300 * MS)) == 1


def test_stamps_within_tolerance_are_one_frame():
    assembler = SampleAssembler(AssemblyConfig(tolerance_ns=MS))
    assembler.add('shoulder', 100 * MS, np.zeros(3))
    assembler.add('elbow', 100 * MS + MS // 2, np.zeros(3))
    assert len(assembler.add('wrist', 100 * MS - MS // 2, np.zeros(3)).samples) == 1


def test_backward_time_jump_resets():
    assembler = SampleAssembler()
    for k in range(10):
        frame(assembler, (5000 + 10 * k) * MS)
    result = assembler.add('shoulder', 10 * MS, np.zeros(3))
    assert result.reset and assembler.n_resets == 1
    assert len(frame(assembler, 10 * MS, ('elbow', 'wrist'))) == 1


def test_config_validation():
    with pytest.raises(AssemblyError, match='>= 0'):
        AssemblyConfig(tolerance_ns=-1)
    with pytest.raises(AssemblyError, match='exceed'):
        AssemblyConfig(tolerance_ns=10, backward_jump_ns=5)
    with pytest.raises(AssemblyError, match='joint'):
        SampleAssembler().add('hand', 0, np.zeros(3))
