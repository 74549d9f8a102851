"""Assembling shoulder/elbow/wrist samples by stamp, with every kind of bad input."""

import numpy as np
import pytest

from hybrid_predictor.assembly import AssemblyConfig, SampleAssembler
from hybrid_predictor.errors import AssemblyError

MS = 1_000_000
# A plausible right arm (m): upper arm 0.30 m hanging down, forearm 0.28 m forward.
ARM = {'shoulder': np.array([0.0, -0.2, 1.4]), 'elbow': np.array([0.0, -0.2, 1.1]),
       'wrist': np.array([0.28, -0.2, 1.1])}


def frame(assembler, stamp_ns, order=('shoulder', 'elbow', 'wrist'), value=0.0, arm=None):
    out = []
    arm = ARM if arm is None else arm
    for joint in order:
        out.extend(assembler.add(joint, stamp_ns, arm[joint] + value).samples)
    return out


def test_frames_complete_in_any_order():
    assembler = SampleAssembler()
    assert frame(assembler, 10 * MS, ('wrist', 'shoulder'))[:1] == []
    samples = assembler.add('elbow', 10 * MS, ARM['elbow']).samples
    assert [s.stamp_ns for s in samples] == [10 * MS]
    assert samples[0].t_s == pytest.approx(0.01)
    np.testing.assert_array_equal(samples[0].elbow_m, ARM['elbow'])


def test_duplicates_out_of_order_and_non_finite_are_dropped_with_reasons():
    assembler = SampleAssembler()
    frame(assembler, 20 * MS)
    assert assembler.add('wrist', 30 * MS, ARM['wrist']).dropped is None
    assert assembler.add('wrist', 30 * MS, ARM['wrist']).dropped == 'duplicate'
    # The same message of an emitted frame again is a duplicate, an older one out of order.
    assert assembler.add('elbow', 20 * MS, ARM['elbow']).dropped == 'duplicate'
    assert assembler.add('wrist', 10 * MS, ARM['wrist']).dropped == 'out_of_order'
    assert assembler.add('elbow', 40 * MS, [np.nan, 0, 0]).dropped == 'non_finite'
    assert assembler.add('elbow', 40 * MS, [np.inf, 0, 0]).dropped == 'non_finite'
    assert assembler.dropped == {'duplicate': 2, 'out_of_order': 1, 'non_finite': 2}


def test_missing_joint_gives_up_incomplete_frames_and_buffers_stay_bounded():
    # Only the wrist arrives: nothing is emitted and old frames are given up.
    assembler = SampleAssembler(AssemblyConfig(max_pending_ns=50 * MS))
    for k in range(200):
        assert assembler.add('wrist', k * 10 * MS, ARM['wrist']).samples == []
        assert assembler.n_pending <= 6
    assert assembler.dropped['incomplete'] >= 194
    # When all joints return, frames flow again.
    assert len(frame(assembler, 3000 * MS)) == 1


def test_stamps_within_tolerance_are_one_frame():
    assembler = SampleAssembler(AssemblyConfig(tolerance_ns=MS))
    assembler.add('shoulder', 100 * MS, ARM['shoulder'])
    assembler.add('elbow', 100 * MS + MS // 2, ARM['elbow'])
    assert len(assembler.add('wrist', 100 * MS - MS // 2, ARM['wrist']).samples) == 1


def test_backward_time_jump_resets():
    assembler = SampleAssembler()
    for k in range(10):
        frame(assembler, (5000 + 10 * k) * MS)
    result = assembler.add('shoulder', 10 * MS, ARM['shoulder'])
    assert result.reset and assembler.n_resets == 1
    assert len(frame(assembler, 10 * MS, ('elbow', 'wrist'))) == 1


def test_teleport_is_dropped_and_does_not_become_the_reference():
    assembler = SampleAssembler()
    for k in range(5):
        assert len(frame(assembler, k * 10 * MS, value=0.001 * k)) == 1
    # The whole arm 0.5 m away 10 ms later: 50 m/s.
    assert frame(assembler, 50 * MS, value=0.5) == []
    assert assembler.dropped['teleport'] == 1
    # The next sample near the old position is fine (the glitch is not the reference) ...
    assert len(frame(assembler, 60 * MS, value=0.006)) == 1
    # ... and a real relocation is accepted once it is slower than 10 m/s.
    assert frame(assembler, 70 * MS, value=0.3) == []
    assert len(frame(assembler, 200 * MS, value=0.3)) == 1  # 0.52 m in 0.14 s
    assert assembler.dropped['teleport'] == 2


def test_implausible_arm_is_dropped():
    assembler = SampleAssembler(expected_lengths_m=(0.30, 0.28))
    assert len(frame(assembler, 0)) == 1
    zero = dict(ARM, elbow=ARM['shoulder'].copy())  # upper arm of length 0
    huge = dict(ARM, wrist=ARM['elbow'] + [1.5, 0.0, 0.0])  # 1.5 m forearm
    long = dict(ARM, wrist=ARM['elbow'] + [0.5, 0.0, 0.0])  # plausible, not this person's
    for k, arm in enumerate((zero, huge, long)):
        assert frame(assembler, (k + 1) * 10 * MS, arm=arm) == []
    assert assembler.dropped == {'implausible_arm': 3}
    # Without expected lengths only the absolute bounds apply.
    assert len(frame(SampleAssembler(), 0, arm=long)) == 1


def test_config_validation():
    with pytest.raises(AssemblyError, match='>= 0'):
        AssemblyConfig(tolerance_ns=-1)
    with pytest.raises(AssemblyError, match='exceed'):
        AssemblyConfig(tolerance_ns=10, backward_jump_ns=5)
    with pytest.raises(AssemblyError, match='max_speed_mps'):
        AssemblyConfig(max_speed_mps=0.0)
    with pytest.raises(AssemblyError, match='below'):
        AssemblyConfig(min_segment_m=0.9)
    with pytest.raises(AssemblyError, match='expected_lengths_m'):
        SampleAssembler(expected_lengths_m=(0.3, -1.0))
    with pytest.raises(AssemblyError, match='joint'):
        SampleAssembler().add('hand', 0, np.zeros(3))
