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


def test_backward_time_jump_resets_once_confirmed():
    # A bag loop: the clock goes back and stays there.
    assembler = SampleAssembler()
    for k in range(10):
        frame(assembler, (5000 + 10 * k) * MS)
    results = [assembler.add(joint, (10 + 10 * k) * MS, ARM[joint])
               for k in range(3) for joint in ('shoulder', 'elbow', 'wrist')]
    assert not any(r.reset or r.samples for r in results[:-1])
    assert results[-1].reset and assembler.n_resets == 1 == assembler.n_clock_jumps
    # The confirming frames are not lost: they come with the reset.
    assert [s.stamp_ns for s in results[-1].samples] == [10 * MS, 20 * MS, 30 * MS]
    assert len(frame(assembler, 40 * MS)) == 1
    assert 'stamp_jump' not in assembler.dropped


def test_one_stray_stamp_is_dropped_never_adopted():
    # One pose stamped 2**31 - 1 s blinded the predictor (every later frame incomplete);
    # one stamped 0 reset the running movement.
    for stray in (2**31 * 10**9 - 1, 0):
        assembler = SampleAssembler()
        for k in range(5):
            assert len(frame(assembler, (5000 + 10 * k) * MS)) == 1
        result = assembler.add('wrist', stray, ARM['wrist'])
        assert not result.reset and result.samples == [] and assembler.n_held == 1
        out = []
        for k in range(5, 20):
            out += frame(assembler, (5000 + 10 * k) * MS)
        assert len(out) == 15 and assembler.n_resets == 0
        assert assembler.dropped == {'stamp_jump': 1} and assembler.n_held == 0


def test_a_pause_of_the_stream_is_adopted_without_a_reset():
    assembler = SampleAssembler()
    frame(assembler, 1000 * MS)
    out = []
    for k in range(4):  # 60 s later
        results = [assembler.add(j, (61_000 + 10 * k) * MS, ARM[j]) for j in ARM]
        assert not any(r.reset for r in results)
        out += [s for r in results for s in r.samples]
    assert [s.stamp_ns for s in out] == [(61_000 + 10 * k) * MS for k in range(4)]
    assert assembler.n_clock_jumps == 1 and not assembler.dropped


def test_separately_stamped_joints_are_interpolated_to_the_wrist_stamp():
    # Shoulder, elbow and wrist stamped 3 ms apart at 100 Hz, the arm moving at 0.5 m/s.
    assembler = SampleAssembler()
    velocity = np.array([0.5, 0.0, 0.0])
    out = []
    for k in range(30):
        for offset, joint in enumerate(('shoulder', 'elbow', 'wrist')):
            t_ns = (10 * k + 3 * offset) * MS
            out += assembler.add(joint, t_ns, ARM[joint] + velocity * t_ns * 1e-9).samples
    assert len(out) == 29 and not assembler.dropped
    for sample in out:
        t_s = sample.stamp_ns * 1e-9
        np.testing.assert_allclose(sample.shoulder_m, ARM['shoulder'] + velocity * t_s)
        np.testing.assert_allclose(sample.elbow_m, ARM['elbow'] + velocity * t_s)
        np.testing.assert_array_equal(sample.wrist_m, ARM['wrist'] + velocity * t_s)
    # Too far apart to interpolate: nothing completes, which the node reports.
    apart = SampleAssembler(AssemblyConfig(max_interpolation_gap_ns=5 * MS))
    for k in range(30):
        for offset, joint in enumerate(('shoulder', 'elbow', 'wrist')):
            apart.add(joint, (10 * k + 3 * offset) * MS, ARM[joint])
    assert apart.n_emitted == 0 and apart.messages_since_frame == 90
    assert apart.dropped['incomplete'] >= 15 and apart.dropped['unmatched'] >= 30
    assert apart.n_pending <= 12


def test_a_lost_sample_of_a_joint_stamped_with_the_wrist_is_not_interpolated():
    assembler = SampleAssembler()
    for k in range(6):
        order = ('shoulder', 'wrist') if k == 3 else ('shoulder', 'elbow', 'wrist')
        frame(assembler, 10 * k * MS, order)
    # The shoulder of that frame is counted with it, not again as unmatched.
    assert assembler.n_emitted == 5 and assembler.dropped == {'incomplete': 1}


def test_buffers_stay_bounded_on_garbage_stamps():
    rng = np.random.default_rng(0)
    assembler = SampleAssembler()
    for _ in range(3000):
        joint = ('shoulder', 'elbow', 'wrist')[rng.integers(3)]
        assembler.add(joint, int(rng.integers(0, 2**62)), ARM[joint])
        assert assembler.n_pending <= 1000 and assembler.n_held <= 3000
    # Every message is in a frame, waiting, held, or counted under one reason.
    assert assembler.n_emitted * 3 + sum(assembler.dropped.values()) <= 3000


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
