"""Tests of the predictor core (pipeline.py, paper Sec. 4.3).

Real data: the bundled bag's ``/adl003/right`` stream (ADL003 FR1-5 then AR1-5 on one
timeline with 2 s gaps), fed sample by sample. Seeds run through a synchronous executor
there (deterministic: a seed is ready at the next sample); the non-blocking behaviour is
tested separately with an executor that runs nothing until the test releases it.
"""

from concurrent.futures import Executor, Future, ProcessPoolExecutor
import json
import multiprocessing
from pathlib import Path
import threading
import time

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from hybrid_predictor.config import ModelConfig, PredictionConfig, PredictorConfig, SeedingConfig
import hybrid_predictor.core as core_module
from hybrid_predictor.core import PredictorCore, STATUS_PREDICTING, STATUS_UNSEEDED
from hybrid_predictor.errors import PipelineError
from hybrid_predictor.evidence import onset_log_density
from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.open_set import NewTargetConfig
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from hybrid_predictor.seeding import SeedConfig
from hybrid_predictor.segmentation import segment_recording, SegmentationConfig
from hybrid_predictor.targets import TargetConfig
from ioc_worker.arm_model import arm_params_from_anthropometry, observe_joint_angles
from msg_adapters.bag_io import read_pose_bag
from reach_eval.ue_adl import load_person, load_subjects
from reach_tools.make_bag import subject_streams

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
NAMESPACE = '/adl003/right'
FRACTION = 0.3
# Time-aligned wrist RMSE at 30 % of a movement whose target has been seen before. Measured
# on this stream: see test_prediction_error_at_30_percent (printed). 3 cm is about a tenth
# of the reach distance (25-35 cm) and the scale of the 95 % ellipsoids after one or two
# demonstrations; ProMP leave-one-out errors on UE-ADL at 30 % are 1-3 cm.
RMSE_BOUND_M = 0.03

# The known targets' evidence on its own (tests of its mechanics).
CLOSED_SET = NewTargetConfig(enabled=False)


class InlineExecutor(Executor):
    """Run every task inside ``submit`` (deterministic seeds)."""

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:  # noqa: B902 - the future carries any task error
            future.set_exception(err)
        return future


class ManualExecutor(Executor):
    """Hold every task until ``run_all`` (a seed that is arbitrarily late)."""

    def __init__(self):
        self.tasks = []

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        self.tasks.append((future, fn, args, kwargs))
        return future

    def run_all(self):
        for future, fn, args, kwargs in self.tasks:
            future.set_result(fn(*args, **kwargs))
        self.tasks = []


class LineSeed:
    """What the core reads of a seed: a 9-D ProMP prior."""

    def __init__(self, promp):
        self.promp = promp


class LineSeeder:
    """Cheap stand-in for the composite-model seeder: a minimum-jerk line, 10 cm prior."""

    def __init__(self, gate=None):
        self.calls = []
        self.gate = gate

    def seed(self, shoulder, elbow, wrist, target, side, person_model=None,
             duration_s=None, previous_durations_s=None):
        if self.gate is not None:
            assert self.gate.wait(30.0)
        self.calls.append((np.array(wrist), np.array(target), person_model))
        s = normalised_profile(np.linspace(0.0, 1.0, 51))[:, None]
        d = np.asarray(target) - wrist
        line = np.hstack([shoulder + 0.23 * s * d, elbow + 0.5 * s * d, wrist + s * d])
        duration = 0.9 if not previous_durations_s else float(np.mean(previous_durations_s))
        return LineSeed(ProMP.from_seed(line, duration, prior_std_m=0.1))


@pytest.fixture(scope='module', autouse=True)
def one_blas_thread():
    with threadpool_limits(1):
        yield


@pytest.fixture(scope='module')
def arm():
    info = load_subjects()['ADL003']
    return arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                         info.upper_arm_m['R'], info.forearm_m['R'])


@pytest.fixture(scope='module')
def stream():
    """Stamps (n,) s and postures (n, 3, 3) m of /adl003/right, plus the bag's trials."""
    topics = [f'{NAMESPACE}/{p}/pose' for p in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(BAG, topics)
    stamps = streams[topics[0]].stamps_ns
    for topic in topics[1:]:
        np.testing.assert_array_equal(streams[topic].stamps_ns, stamps)
    postures = np.stack([streams[t].positions_m for t in topics], axis=1)
    trials = [t for t in json.loads((BAG / 'trials.json').read_text())['trials']
              if t['namespace'] == NAMESPACE]
    return stamps * 1e-9, postures, trials


def _feed(core, t, x):
    outputs = []
    for i in range(t.shape[0]):
        out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
        if out is not None:
            outputs.append(out)
    return outputs


def _movements(t, x):
    return segment_recording(t, x[:, 0], x[:, 1], x[:, 2])


@pytest.fixture(scope='module')
def run(arm, stream):
    """One pass of the real stream with the real composite-model seeder, synchronous."""
    t, x, _ = stream
    core = PredictorCore('adl003', 'R', arm, executor=InlineExecutor())
    outputs = _feed(core, t, x)
    return core, outputs


def _rmse_at(outputs, movement, fraction=FRACTION):
    """Wrist RMSE of the first output at or after ``fraction`` of the movement, m."""
    when = movement.t_onset_s + fraction * movement.duration_s
    chosen = next(o for o in outputs
                  if movement.t_onset_s <= o.stamp_s <= movement.t_end_s and o.stamp_s >= when)
    times = chosen.stamp_s + chosen.t_s
    observed = np.stack([np.interp(times, movement.t_s, movement.wrist_m[:, j])
                         for j in range(3)], axis=1)
    return float(np.sqrt(np.mean(np.sum((chosen.wrist_m - observed) ** 2, axis=1))))


def _errors(outputs, movements):
    return [_rmse_at(outputs, m) for m in movements]


# ------------------------------------------------------------------ real stream


def test_seeds_in_a_spawned_worker_process_give_the_inline_models(run, arm, stream):
    """The node's seed executor: the seeds run in a worker process, the models are the same.

    The seeds arrive later than inline (the movements meanwhile are replayed onto them,
    Sec. 4.3.2), so the final ProMPs equal the inline run's.
    """
    inline_core, _ = run
    t, x, _ = stream
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn')) as pool:
        core = PredictorCore('adl003', 'R', arm, executor=pool)
        assert core.warm_up_seeder().result(timeout=120) is None
        _feed(core, t, x)
        deadline, k = time.monotonic() + 60.0, 0
        while core.pending_seeds() and time.monotonic() < deadline:
            time.sleep(0.05)
            k += 1
            core.push_sample(t[-1] + 0.01 * k, x[-1, 0], x[-1, 1], x[-1, 2])
        stats = core.stats
        core.close()
    assert stats['seeds_requested'] == 2 and stats['seeds_applied'] == 2
    assert not any(key.startswith('seed_failed') for key in stats)
    for target in (0, 1):
        assert core.target_seeded(target)
        np.testing.assert_allclose(core.target_promp(target).weight_mean_,
                                   inline_core.target_promp(target).weight_mean_,
                                   rtol=0, atol=1e-9)


def test_one_movement_per_trial_two_targets_each_seeded(run, stream):
    core, outputs = run
    t, _, trials = stream
    stats = core.stats
    assert stats['movements_ended'] == len(trials) == 10
    assert stats.get('movements_cancelled', 0) == 0
    # Each detected movement lies inside one trial window, one per trial.
    starts = sorted({o.movement_id for o in outputs})
    # Every movement predicts, the first from the new-target component alone.
    assert len(starts) == 10
    first = [o for o in outputs if o.movement_id == starts[0]]
    assert all(o.target_probabilities.size == 0 and o.new_target_probability == 1.0
               and o.most_likely_target is None for o in first)
    assert core.targets.n_targets == 2
    np.testing.assert_array_equal(core.targets.counts, [5, 5])
    assert stats['seeds_requested'] == 2 and stats['seeds_applied'] == 2
    assert core.target_seeded(0) and core.target_seeded(1)
    assert 'no_target' not in stats and stats['reset:gap'] == 9
    for trial in trials:
        lo, hi = trial['first_stamp_ns'] * 1e-9, trial['last_stamp_ns'] * 1e-9
        ids = {o.movement_id for o in outputs if lo <= o.stamp_s <= hi}
        assert len(ids) <= 1


def test_outputs_are_finite_with_increasing_times(run):
    _, outputs = run
    assert len(outputs) > 500
    for out in outputs:
        n = out.t_s.shape[0]
        assert n == PredictionConfig().n_steps
        assert out.means_m.shape == (n, 3, 3) and out.covariances_m2.shape == (n, 3, 3, 3)
        assert np.all(np.isfinite(out.means_m)) and np.all(np.isfinite(out.covariances_m2))
        assert out.t_s[0] > 0.0 and np.all(np.diff(out.t_s) > 0.0)
        assert 0.0 <= out.phase <= 1.0
        assert 0.0 <= out.new_target_probability <= 1.0
        if out.target_probabilities.size:
            np.testing.assert_allclose(out.target_probabilities.sum(), 1.0)
        eig = np.linalg.eigvalsh(out.covariances_m2)
        assert eig.min() >= -1e-12
        assert out.status in (STATUS_PREDICTING, STATUS_UNSEEDED)
    # Synchronous seeds: every movement with a known target predicts seeded; the first
    # movement (no target yet) predicts from the new-target component, unseeded.
    assert all(o.status == (STATUS_PREDICTING if o.target_probabilities.size
                            else STATUS_UNSEEDED) for o in outputs)


def test_prediction_error_at_30_percent(run, stream):
    core, outputs = run
    t, x, _ = stream
    movements = _movements(t, x)
    assert len(movements) == 10
    forward, across = movements[:5], movements[5:]
    # F2-5: the forward target is known from FR1 on; AR2-5: the across target from AR1 on.
    err_f = _errors(outputs, forward[1:])
    err_a = _errors(outputs, across[1:])
    print('\nwrist RMSE at 30 %, cm: F2-5', np.round(np.array(err_f) * 100, 2),
          'A2-5', np.round(np.array(err_a) * 100, 2))
    # Forward reaches (posterior on F at 30 %): measured 0.67, 0.61, 0.49, 0.77 cm (1.16,
    # 0.61, 0.49, 0.79 with the phase likelihood tempered by 0.1: the first learned trial
    # was the worst; untempered it is as good as the later ones, the differences between
    # F2-5 are those of the trials).
    assert max(err_f) < RMSE_BOUND_M
    assert np.mean(err_f) < 0.008
    # Across reaches, the target newly discovered at AR1's end: measured 0.42, 0.89, 0.70,
    # 1.02 cm (before the 3 cm seed prior and the uniform target prior: 10.4, 6.5, 1.8,
    # 0.7 cm, the posterior at 30 % leaning to F for AR2 and AR3).
    assert max(err_a) < RMSE_BOUND_M
    assert np.mean(err_a) < 0.015


def _output_at(outputs, movement, fraction=FRACTION):
    """Return the first output of ``movement`` at or after ``fraction`` of it."""
    when = movement.t_onset_s + fraction * movement.duration_s
    return next(o for o in outputs
                if movement.t_onset_s <= o.stamp_s <= movement.t_end_s and o.stamp_s >= when)


def _probability_at(outputs, movement, target, fraction=FRACTION):
    when = movement.t_onset_s + fraction * movement.duration_s
    chosen = next(o for o in outputs
                  if movement.t_onset_s <= o.stamp_s <= movement.t_end_s and o.stamp_s >= when)
    return chosen.target_probabilities, chosen.most_likely_target


def test_new_target_takes_the_posterior(run, stream, arm):
    """After F1-5 and A1, the prefix of A2 (and A3) at 30 % puts A first."""
    core, outputs = run
    t, x, _ = stream
    movements = _movements(t, x)
    across = int(np.argmin(np.linalg.norm(core.targets.positions_m
                                          - movements[5].wrist_m[-1], axis=1)))
    assert across == 1   # discovered at the end of AR1, after the forward target 0
    for movement in movements[6:8]:
        probs, best = _probability_at(outputs, movement, across)
        print('\nP at 30 %:', np.round(probs, 3))
        assert best == across and probs[across] > 0.9   # measured 1.00, 1.00
    # The cause: with the seeder's 10 cm prior (and the fallback's 15 cm) the across ProMP
    # learned from one reach stays much wider than the forward one learned from five, and
    # pays the larger Occam factor in the prefix evidence; with the count prior on top
    # the old target keeps the posterior (measured P(A) 0.16; absolute evidence and each
    # target's own covariance, as then).
    # Each target's own covariance in the evidence, as then.
    stop = int(np.searchsorted(t, movements[6].t_end_s)) + 1
    for evidence, wins in (('own', False), ('pooled', True)):
        old = PredictorConfig(
            seeding=SeedingConfig(fallback_prior_std_m=0.15, seed=SeedConfig(prior_std_m=0.1)),
            prediction=PredictionConfig(target_prior='counts', target_onset_window_s=0.0,
                                        target_evidence_covariance=evidence))
        with PredictorCore('adl003', 'R', arm, config=old, executor=InlineExecutor()) as before:
            probs, best = _probability_at(_feed(before, t[:stop], x[:stop]), movements[6],
                                          across)
        print(f'\nold settings, {evidence} covariance: P at 30 % {np.round(probs, 3)}')
        # With the covariance pooled over the targets (the default), the wide new target
        # no longer pays for its width, and wins even with the old settings (P(A) 0.90).
        assert (best == across and probs[across] > 0.5) == wins


def test_time_jump_back_resets_and_keeps_models(run, stream):
    core, outputs = run
    t, x, _ = stream
    movements = _movements(t, x)
    before = _errors(outputs, movements[1:5] + movements[6:])
    n_demos = core.target_promp(0).n_demos_
    # The bag loops: the same stream again, with the same stamps (time jumps back).
    again = _feed(core, t, x)
    stats = core.stats
    assert stats['reset:time_backwards'] == 1
    assert core.targets.n_targets == 2
    assert core.target_promp(0).n_demos_ == n_demos + 5
    after = _errors(again, movements[1:5] + movements[6:])
    print('\nmean wrist RMSE at 30 %, cm: first pass', round(np.mean(before) * 100, 2),
          'second pass', round(np.mean(after) * 100, 2))
    # Measured 0.82 cm first pass, 0.51 cm second (every movement, the targets known;
    # 2.9 / 1.0 cm before the fix of the new target's posterior).
    assert np.mean(after) <= np.mean(before)
    assert max(after) < RMSE_BOUND_M + 0.01
    # The first movement of the loop now predicts (its target is known).
    first = [o for o in again if movements[0].t_onset_s <= o.stamp_s <= movements[0].t_end_s]
    assert first
    # With the default rule (KL per weight < 0.01, 3 in a row) both targets converge
    # within the 10 movements each has by now, one converged/1 each.
    events = core.pop_events()
    assert sorted(e.target_id for e in events) == [0, 1]
    for event in events:
        assert 4 <= event.n_observations <= 10
        values = np.concatenate([event.q_start_rad, event.q_end_rad, event.t_s,
                                 event.shoulder_m.ravel(), event.elbow_m.ravel(),
                                 event.wrist_m.ravel(), [event.kl_last, event.duration_s]])
        assert np.all(np.isfinite(values))
        target = core.targets.positions_m[event.target_id]
        assert np.linalg.norm(event.wrist_m[-1] - target) < 0.05


# ------------------------------------------------------------------ seeding off the path


def _synthetic_stream(n_moves, target_m, start_t_s=0.0, rng=None, rest_s=1.0):
    """Rest, minimum-jerk reach to the target, rest; repeated; 100 Hz (t, (n, 3, 3))."""
    rng = np.random.default_rng(0) if rng is None else rng
    shoulder = np.array([0.0, -0.2, 0.4])
    elbow = shoulder + [0.05, -0.02, -0.28]
    wrist = elbow + [0.25, 0.0, 0.03]
    times, postures = [], []
    t = start_t_s
    for _ in range(n_moves):
        duration = 0.9 + 0.05 * rng.standard_normal()
        goal = np.asarray(target_m) + 0.005 * rng.standard_normal(3)
        n_rest, n_move = int(rest_s * 100), int(duration * 100)
        s = np.concatenate([np.zeros(n_rest), normalised_profile(
            np.linspace(0.0, 1.0, n_move)), np.ones(n_rest)])[:, None]
        d = goal - wrist
        block = np.stack([shoulder + 0.23 * s * d, elbow + 0.5 * s * d, wrist + s * d], axis=1)
        block += 0.0005 * rng.standard_normal(block.shape)
        times.append(t + 0.01 * np.arange(block.shape[0]))
        postures.append(block)
        t = times[-1][-1] + 0.01
    return np.concatenate(times), np.concatenate(postures)


TARGET = np.array([0.35, -0.15, 0.5])


def test_slow_seed_never_blocks_push(arm):
    executor = ManualExecutor()
    seeder = LineSeeder()
    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=seeder, executor=executor)
    t, x = _synthetic_stream(3, TARGET)
    outputs = _feed(core, t, x)
    # The seed was submitted at the first onset and never ran: every push returned, with
    # the fallback prior, and the model kept learning.
    assert len(executor.tasks) == 1 and not seeder.calls
    assert core.pending_seeds() == 1 and not core.target_seeded(0)
    assert outputs and all(o.status == STATUS_UNSEEDED for o in outputs)
    assert core.target_promp(0).n_demos_ == 3
    executor.run_all()
    t2, x2 = _synthetic_stream(1, TARGET, start_t_s=t[-1] + 0.01)
    later = _feed(core, t2, x2)
    assert core.target_seeded(0) and core.stats['seeds_applied'] == 1
    # The stored movements were replayed onto the seed.
    assert core.target_promp(0).n_demos_ == 4
    assert later and all(o.status == STATUS_PREDICTING for o in later)


def test_seed_on_a_background_thread_does_not_block(arm):
    gate = threading.Event()
    seeder = LineSeeder(gate=gate)
    with PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=seeder) as core:
        t, x = _synthetic_stream(2, TARGET)
        outputs = _feed(core, t, x)   # returns although the seed thread is blocked
        assert outputs and all(o.status == STATUS_UNSEEDED for o in outputs)
        gate.set()
        future = core._states[0].future
        future.result(timeout=30.0)
        t2, x2 = _synthetic_stream(1, TARGET, start_t_s=t[-1] + 0.01)
        later = _feed(core, t2, x2)
        assert later and all(o.status == STATUS_PREDICTING for o in later)


def test_failed_seed_is_counted_and_fallback_kept(arm):
    class Broken:
        def seed(self, *args, **kwargs):
            raise PipelineError('expected a seed, got none')

    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=Broken(),
                         executor=InlineExecutor())
    t, x = _synthetic_stream(2, TARGET)
    outputs = _feed(core, t, x)
    assert core.stats['seed_failed:PipelineError'] == 1
    assert outputs and all(o.status == STATUS_UNSEEDED for o in outputs)


# ------------------------------------------------------------------ faults, models, events


def test_nan_samples_are_dropped_and_counted(arm):
    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=LineSeeder(),
                         executor=InlineExecutor())
    t, x = _synthetic_stream(2, TARGET)
    x = x.copy()
    bad = np.arange(150, x.shape[0], 37)
    x[bad, 2, 1] = np.nan
    x[bad[::2], 0, 0] = np.inf
    outputs = _feed(core, t, x)
    assert core.stats['dropped_nonfinite'] == bad.size
    assert core.stats['movements_ended'] == 2
    assert outputs
    for out in outputs:
        assert np.all(np.isfinite(out.means_m)) and np.all(np.isfinite(out.covariances_m2))
    assert core.push_sample(float('nan'), x[0, 0], x[0, 1], x[0, 2]) is None
    with pytest.raises(PipelineError, match='expected'):
        core.push_sample(1.0, [0.0, 0.0], x[0, 1], x[0, 2])


def test_resting_output_between_movements(arm):
    config = PredictorConfig(prediction=PredictionConfig(publish_resting=True, n_steps=10))
    core = PredictorCore('p1', 'R', arm, config=config, targets=[TARGET],
                         seeder=LineSeeder(), executor=InlineExecutor())
    t, x = _synthetic_stream(1, TARGET)
    out = core.push_sample(t[0], x[0, 0], x[0, 1], x[0, 2])
    assert out.status == 'resting' and out.movement_id is None and out.phase is None
    np.testing.assert_allclose(out.means_m[-1], x[0])
    assert out.t_s.shape == (10,) and np.all(np.diff(out.t_s) > 0.0)
    assert PredictorCore('p1', 'R', arm, seeder=LineSeeder()).push_sample(
        t[0], x[0, 0], x[0, 1], x[0, 2]) is None


class FakePersonModel:
    def __init__(self, version, person_id='p1'):
        self.version = version
        self.person_id = person_id

    def predict(self, q_start, q_end, return_cov=False):
        return np.array([0.0, 0.02, 0.98, 0.0, 0.0])


def test_person_model_versions(arm):
    seeder = LineSeeder()
    core = PredictorCore('p1', 'R', arm, seeder=seeder, executor=InlineExecutor())
    assert core.set_person_model(FakePersonModel(2))
    assert not core.set_person_model(FakePersonModel(2))
    assert not core.set_person_model(FakePersonModel(1))
    newest = FakePersonModel(3)
    assert core.set_person_model(newest)
    with pytest.raises(PipelineError, match="expected person 'p1'"):
        core.set_person_model(FakePersonModel(9, person_id='other'))
    t, x = _synthetic_stream(3, TARGET)
    outputs = _feed(core, t, x)
    # The discovered target was seeded with the newest model; outputs report its version
    # (those of the first movement, before the target exists, have none).
    assert seeder.calls and seeder.calls[0][2] is newest
    known = [o for o in outputs if o.most_likely_target is not None]
    assert known and {o.model_version for o in known} == {3}
    assert {o.model_version for o in outputs if o.most_likely_target is None} == {None}
    assert core.stats['person_model_ignored'] == 2


def test_converged_event_fields(arm):
    config = PredictorConfig(promp=ModelConfig(kl_threshold=0.05, kl_n_consecutive=2,
                                               converged_n_samples=40))
    core = PredictorCore('p1', 'R', arm, config=config, seeder=LineSeeder(),
                         executor=InlineExecutor())
    t, x = _synthetic_stream(7, TARGET, rng=np.random.default_rng(5), rest_s=0.6)
    _feed(core, t, x)
    events = core.pop_events()
    assert core.pop_events() == []
    assert len(events) == 1
    event = events[0]
    kl = core._states[0].monitor.kl_history_
    assert event.person_id == 'p1' and event.target_id == 0
    assert 2 <= event.n_observations <= 7
    assert event.t_s.shape == (40,) and event.t_s[0] == 0.0
    assert np.all(np.diff(event.t_s) > 0.0)
    np.testing.assert_allclose(event.t_s[-1], event.duration_s)
    assert 0.7 < event.duration_s < 1.1
    for rows in (event.shoulder_m, event.elbow_m, event.wrist_m):
        assert rows.shape == (40, 3) and np.all(np.isfinite(rows))
    assert np.linalg.norm(event.wrist_m[-1] - TARGET) < 0.02
    assert event.q_start_rad.shape == (3,) and event.q_end_rad.shape == (3,)
    assert np.all(np.isfinite(event.q_start_rad)) and np.all(np.isfinite(event.q_end_rad))
    assert event.kl_last >= 0.0 and event.kl_last / (9 * 10) < 0.05
    assert event.kl_last in kl
    ends = (event.shoulder_m[[0, -1]], event.elbow_m[[0, -1]], event.wrist_m[[0, -1]])
    q = observe_joint_angles(*ends, side='R').q_rad
    np.testing.assert_allclose(event.q_start_rad, q[0])
    np.testing.assert_allclose(event.q_end_rad, q[1])
    assert t[0] <= event.stamp_s <= t[-1]
    # The converged/1 adapter accepts the event field by field.
    from ioc_worker.converged import ConvergedMovement
    from msg_adapters.json_messages import json_from_converged
    fields = {k: getattr(event, k) for k in ConvergedMovement.__dataclass_fields__}
    assert json.loads(json_from_converged(ConvergedMovement(**fields)))['target_id'] == 0


def test_config_validation(arm):
    with pytest.raises(PipelineError, match='prediction.n_steps'):
        PredictionConfig(n_steps=0)
    with pytest.raises(PipelineError, match='seeding.fallback_elbow_ratio'):
        SeedingConfig(fallback_elbow_ratio=2.0)
    with pytest.raises(PipelineError, match='prediction.target_onset_window_s'):
        PredictionConfig(target_onset_window_s=-0.1)
    with pytest.raises(PipelineError, match='converged_n_samples: expected >= 2'):
        ModelConfig(converged_n_samples=1)
    with pytest.raises(PipelineError, match='promp.kl_threshold'):
        ModelConfig(kl_threshold=float('nan'))
    with pytest.raises(PipelineError, match='targets'):
        PredictorConfig(targets='x')
    with pytest.raises(PipelineError, match='side'):
        PredictorCore('p1', 'X', arm)
    most_likely = PredictorConfig(targets=TargetConfig(policy='most_likely'))
    core = PredictorCore('p1', 'R', arm, config=most_likely,
                         targets=[TARGET, TARGET + [0.0, 0.4, 0.0]], seeder=LineSeeder(),
                         executor=InlineExecutor())
    t, x = _synthetic_stream(2, TARGET)
    outputs = _feed(core, t, x)
    assert outputs and all(np.all(np.isfinite(o.means_m)) for o in outputs)
    assert outputs[-1].most_likely_target == 0


def test_prediction_failure_falls_back_finite_and_counted(arm, monkeypatch):
    from hybrid_predictor.errors import PhaseEstimationError

    def broken(self, *args, **kwargs):
        raise PhaseEstimationError('expected a positive definite precision, got none')

    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=LineSeeder(),
                         executor=InlineExecutor())
    t, x = _synthetic_stream(1, TARGET)
    monkeypatch.setattr(PhaseEstimator, 'map_conditioned', broken)
    outputs = _feed(core, t, x)
    assert outputs and all(o.status == 'fallback' for o in outputs)
    assert core.stats['fallback:PhaseEstimationError'] == len(outputs)
    for out in outputs:
        assert np.all(np.isfinite(out.means_m)) and np.all(np.isfinite(out.covariances_m2))
        assert out.t_s[0] > 0.0 and np.all(np.diff(out.t_s) > 0.0)
        np.testing.assert_allclose(out.means_m[0], x[np.searchsorted(t, out.stamp_s)])


def test_set_targets_keeps_matching_models(arm):
    core = PredictorCore('p1', 'R', arm, seeder=LineSeeder(), executor=InlineExecutor())
    t, x = _synthetic_stream(2, TARGET)
    _feed(core, t, x)
    assert core.targets.n_targets == 1 and core.target_promp(0).n_demos_ == 2
    other = TARGET + [0.0, 0.3, 0.0]
    core.set_targets([other, TARGET + 0.01])
    assert core.targets.n_targets == 2 and np.all(core.targets.known)
    assert core.target_promp(0) is None and core.target_promp(1).n_demos_ == 2
    np.testing.assert_array_equal(core.targets.counts, [0, 2])
    t2, x2 = _synthetic_stream(1, TARGET, start_t_s=t[-1] + 0.01)
    outputs = _feed(core, t2, x2)
    assert core.target_promp(0) is not None and core.target_promp(1).n_demos_ == 3
    assert outputs[-1].most_likely_target == 1 and outputs[-1].target_probabilities.shape == (2,)
    with pytest.raises(PipelineError, match=r'shape \(k, 3\)'):
        core.set_targets([[0.0, 1.0]])
    # Replacing the TargetSet's targets directly is noticed at the next movement.
    core.targets.set_known([TARGET - 0.01])
    t3, x3 = _synthetic_stream(1, TARGET, start_t_s=t2[-1] + 0.01)
    outputs = _feed(core, t3, x3)
    assert core.stats['targets_replaced_externally'] == 1
    assert core.targets.n_targets == 1 and core.target_promp(0).n_demos_ == 4
    assert outputs and outputs[-1].target_probabilities.shape == (1,)


def test_shut_down_executor_keeps_the_fallback(arm):
    from concurrent.futures import ThreadPoolExecutor
    executor = ThreadPoolExecutor(max_workers=1)
    executor.shutdown()
    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=LineSeeder(),
                         executor=executor)
    t, x = _synthetic_stream(1, TARGET)
    outputs = _feed(core, t, x)
    assert core.stats['seed_failed:executor'] == 1
    assert outputs and all(o.status == STATUS_UNSEEDED for o in outputs)


def test_faulty_stream_never_raises_nor_returns_nonfinite(arm):
    rng = np.random.default_rng(11)
    core = PredictorCore('p1', 'R', arm, seeder=LineSeeder(), executor=InlineExecutor())
    t, x = _synthetic_stream(6, TARGET, rng=rng, rest_s=0.6)
    t, x = t.copy(), x.copy()
    x[rng.random(t.size) < 0.02] = np.nan                  # missing markers
    dup = rng.random(t.size) < 0.01
    t[1:][dup[1:]] = t[:-1][dup[1:]]                       # duplicate stamps
    back = int(t.size * 0.6)
    t[back:] -= 3.0                                        # one jump backwards
    t[int(t.size * 0.3):] += 0.5                           # one gap
    x[int(t.size * 0.8):] += 2.0 * rng.standard_normal(3)  # a teleport (outlier jump)
    outputs = _feed(core, t, x)
    stats = core.stats
    assert stats['dropped_nonfinite'] > 0 and stats['duplicates'] > 0
    assert stats['reset:time_backwards'] == 1 and stats['reset:gap'] >= 1
    assert outputs
    for out in outputs:
        assert np.all(np.isfinite(out.means_m)) and np.all(np.isfinite(out.covariances_m2))
        assert np.all(np.isfinite(out.t_s)) and out.t_s[0] > 0.0
        assert np.all(np.diff(out.t_s) > 0.0)


def test_raw_movements_kept_only_until_the_seed_is_applied(arm):
    # Memory stays bounded over a long run: the raw movements wait for a late seed (to be
    # replayed onto it) and are forgotten once the prior is final; the ProMP keeps them.
    executor = ManualExecutor()
    core = PredictorCore('p1', 'R', arm, targets=[TARGET], seeder=LineSeeder(),
                         executor=executor)
    t, x = _synthetic_stream(3, TARGET)
    _feed(core, t, x)
    state = core._states[0]
    assert len(state.times_s) == len(state.positions_m) == 3
    executor.run_all()
    t2, x2 = _synthetic_stream(2, TARGET, start_t_s=t[-1] + 0.01)
    _feed(core, t2, x2)
    assert core.target_seeded(0) and core.target_promp(0).n_demos_ == 5
    assert state.times_s == [] and state.positions_m == []


def test_onset_log_density_is_the_marginal_likelihood_of_the_onset_samples():
    """The observation-space density equals the ProMP's information-form one (eq. 12)."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 100)
    path = 0.1 * np.stack([np.sin((k + 1) * t) for k in range(9)], axis=1)
    promp = ProMP.from_seed(path, 1.2, prior_std_m=0.03)
    dims = np.arange(3, 9)
    noise = np.full(dims.size, 0.004)
    elapsed = np.arange(5) * 0.01
    y = path[:5, 3:9] + rng.normal(0.0, 0.003, (5, 6))
    expected = promp.log_marginal_likelihood(elapsed / 0.9, y, dims=dims, noise_std_m=0.004)
    got = onset_log_density(promp, elapsed, y, dims, noise, 0.9)
    assert got == pytest.approx(expected, rel=1e-10, abs=1e-8)
    far = onset_log_density(promp, elapsed, y + 0.2, dims, noise, 0.9)
    assert far < got - 10.0
    # Coordinates in any order (not one contiguous block of weights).
    order = np.array([6, 7, 8, 0, 1, 2])
    y2 = path[:5, order] + rng.normal(0.0, 0.003, (5, 6))
    expected = promp.log_marginal_likelihood(elapsed / 0.9, y2, dims=order, noise_std_m=0.004)
    got = onset_log_density(promp, elapsed, y2, order, noise, 0.9)
    assert got == pytest.approx(expected, rel=1e-10, abs=1e-8)


def test_decided_targets_are_pruned_and_come_back_when_the_evidence_turns(arm):
    """A target below target_prune_probability is estimated every 10th sample only.

    Where both runs mix the same targets, the outputs are those of no pruning.
    """
    second = TARGET + [0.0, 0.4, 0.0]
    t, x = _synthetic_stream(3, TARGET)
    cores = {q: PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                              executor=InlineExecutor(),
                              config=PredictorConfig(prediction=PredictionConfig(
                                  target_prune_probability=q,
                                  # (the reversal below happens with each target's own
                                  # covariance in the evidence)
                                  target_evidence_covariance='own',
                                  # every candidate duration on every sample: the MAP
                                  # climb runs only where the evidence skipped the
                                  # estimate, which pruning changes
                                  phase_map_full_every=1), open_set=CLOSED_SET))
             for q in (0.0, 1e-4)}
    outputs = {q: _feed(core, t, x) for q, core in cores.items()}
    assert 'targets_pruned' not in cores[0.0].stats
    stats = cores[1e-4].stats
    # The second target is pruned in every movement started (three reaches and two short
    # settling movements after them). The evidence is not monotone: in the second settling
    # movement, which is neither target, the second target's posterior climbs back from
    # < 1e-4 to 1; pruned, it is back within 8 samples (measured).
    assert stats['targets_pruned'] >= stats['movements_started'] >= 5
    assert stats['targets_restored'] >= 1
    pruned = [o for o in outputs[1e-4] if o.target_probabilities[1] == 0.0]
    assert len(pruned) > 0.3 * len(outputs[1e-4])   # measured 168 of 366
    assert len(outputs[0.0]) == len(outputs[1e-4])
    differ = 0
    for a, b in zip(outputs[0.0], outputs[1e-4]):
        mixed = [o.target_probabilities[1] >= 0.01 for o in (a, b)]
        if mixed[0] != mixed[1] or a.most_likely_target != b.most_likely_target:
            differ += 1   # until the next check of the pruned target
            continue
        np.testing.assert_allclose(b.means_m, a.means_m, atol=1e-9)
        np.testing.assert_allclose(b.target_probabilities, a.target_probabilities, atol=0.01)
    assert differ <= 2 * PredictionConfig().target_prune_check_every   # measured 9
    with pytest.raises(PipelineError, match='target_prune_probability'):
        PredictionConfig(min_target_probability=0.01, target_prune_probability=0.05)
    with pytest.raises(PipelineError, match='target_prune_check_every'):
        PredictionConfig(target_prune_check_every=0)
    with pytest.raises(PipelineError, match='phase_map_full_every'):
        PredictionConfig(phase_map_full_every=0)


def test_pooled_evidence_models_share_one_covariance_and_keep_their_means(arm):
    second = TARGET + [0.0, 0.4, 0.0]
    t, x = _synthetic_stream(3, TARGET)
    core = PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                         executor=InlineExecutor())
    _feed(core, t, x)
    models = [core.target_promp(0), core.target_promp(1)]
    assert [m.demo_weights_.shape[0] for m in models] == [3, 0]
    evidence, grid = core._evidence_models(models)
    dof = np.array([m.prior_strength + m.demo_weights_.shape[0] for m in models], float)
    pooled = (dof[0] * models[0].weight_cov_ + dof[1] * models[1].weight_cov_) / dof.sum()
    for model, ev in zip(models, evidence):
        np.testing.assert_array_equal(ev.weight_mean_, model.weight_mean_)
        np.testing.assert_allclose(ev.weight_cov_, pooled, rtol=1e-12, atol=1e-18)
        assert ev.duration_mean_s_ == model.duration_mean_s_
    # The shared estimator's grid spans both targets' candidate ranges, under the pooled
    # covariance.
    np.testing.assert_allclose(grid.weight_cov_, pooled, rtol=1e-12, atol=1e-18)
    lows = [max(0.1, m.duration_mean_s_ - 3 * m.duration_std_s_) for m in models]
    highs = [m.duration_mean_s_ + 3 * m.duration_std_s_ for m in models]
    span = PhaseEstimator(grid, 0.0, dims=[3, 4, 5, 6, 7, 8], n_candidates=5).durations_s
    np.testing.assert_allclose([span[0], span[-1]], [min(lows), max(highs)], rtol=1e-12)
    assert core._evidence_models(models)[0][0] is evidence[0]   # built once per change
    own = PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                        executor=InlineExecutor(), config=PredictorConfig(
                            prediction=PredictionConfig(target_evidence_covariance='own')))
    own_models, own_grid = own._evidence_models(models)
    assert own_grid is None and all(a is b for a, b in zip(own_models, models))
    with pytest.raises(PipelineError, match='target_evidence_covariance'):
        PredictionConfig(target_evidence_covariance='shared')
    with pytest.raises(PipelineError, match='target_evidence_candidates'):
        PredictionConfig(target_evidence_candidates=1)


def test_movements_restart_the_estimators_prepared_when_the_models_changed(arm, monkeypatch):
    """A movement's estimators are restarted copies of ones built when a model changed.

    Nothing is constructed at a movement's first prediction (about 0.25 ms per target
    there otherwise); the cache holds one estimator per target model and the pooled
    evidence's, no stale ones; the predictions are those of estimators built anew.
    """
    second = TARGET + [0.0, 0.4, 0.0]
    t, x = _synthetic_stream(4, TARGET)
    cores = [PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                           executor=InlineExecutor()) for _ in range(2)]
    half = int(np.searchsorted(t, t[0] + 0.5 * (t[-1] - t[0])))
    reference = _feed(cores[0], t, x)
    outputs = _feed(cores[1], t[:half], x[:half])
    assert len(cores[1]._estimator_templates) == 3   # two targets and the pooled grid
    built, preparing = [], []

    class Counting(PhaseEstimator):
        def __init__(self, *args, **kwargs):
            built.append(bool(preparing))
            super().__init__(*args, **kwargs)

    prepare = PredictorCore._prepare_estimation

    def tracked(self, promp):
        preparing.append(True)
        try:
            prepare(self, promp)
        finally:
            preparing.pop()

    monkeypatch.setattr(core_module, 'PhaseEstimator', Counting)
    monkeypatch.setattr(PredictorCore, '_prepare_estimation', tracked)
    started = cores[1].stats['movements_started']
    outputs += _feed(cores[1], t[half:], x[half:])
    assert cores[1].stats['movements_started'] >= started + 2
    # Built when a model changed (learning), never where a movement started.
    assert built and all(built)
    assert len(cores[1]._estimator_templates) == 3
    assert len(outputs) == len(reference)
    for a, b in zip(reference, outputs):
        np.testing.assert_array_equal(a.means_m, b.means_m)
        np.testing.assert_array_equal(a.covariances_m2, b.covariances_m2)


def test_estimators_synced_together_predict_as_synced_one_by_one(arm, monkeypatch):
    """The newest sample (and at onset the backlog) goes to a movement's estimators at once.

    Two targets (their estimators and the pooled evidence's, some pruned on the way): the
    core that syncs each estimator on its own when used gives the same bits.
    """
    second = TARGET + [0.0, 0.4, 0.0]
    t, x = _synthetic_stream(4, TARGET)
    batched = PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                            executor=InlineExecutor(),
                            config=PredictorConfig(open_set=CLOSED_SET))
    calls, backlogs = [], []
    add, add_backlog = PhaseEstimator.add_sample_to_each, PhaseEstimator.add_samples_to_each

    def counted(cls, estimators, *args):
        calls.append(len(estimators))
        add(estimators, *args)

    def counted_backlog(cls, estimators, *args):
        backlogs.append(len(estimators))
        add_backlog(estimators, *args)

    monkeypatch.setattr(PhaseEstimator, 'add_sample_to_each', classmethod(counted))
    monkeypatch.setattr(PhaseEstimator, 'add_samples_to_each', classmethod(counted_backlog))
    outputs = _feed(batched, t, x)
    monkeypatch.setattr(PredictorCore, '_sync_estimators', lambda self, running: None)
    alone = PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                          executor=InlineExecutor(),
                          config=PredictorConfig(open_set=CLOSED_SET))
    reference = _feed(alone, t, x)
    assert len(calls) > 100 and 3 in calls   # both targets and the pooled evidence
    # Each movement's first prediction: both targets, and the pooled evidence's unless the
    # onset is detected inside the onset window (then the evidence needs none yet).
    assert backlogs and set(backlogs) <= {2, 3}
    assert len(outputs) == len(reference)
    for a, b in zip(reference, outputs):
        np.testing.assert_array_equal(a.means_m, b.means_m)
        np.testing.assert_array_equal(a.covariances_m2, b.covariances_m2)
        np.testing.assert_array_equal(a.target_probabilities, b.target_probabilities)


def test_no_target_evidence_within_the_onset_window(arm):
    """Until the onset window has passed the evidence is 0: the posterior is the prior.

    (log p(rest of the prefix | onset samples, target) with no rest.) A quick onset
    detector (20 ms) and a 100 ms window leave a few predictions inside it, for which
    nothing is estimated for the evidence; after it the evidence moves the posterior.
    """
    second = TARGET + [0.0, 0.4, 0.0]
    t, x = _synthetic_stream(2, TARGET)
    config = PredictorConfig(segmentation=SegmentationConfig(onset_min_duration_s=0.02),
                             prediction=PredictionConfig(target_onset_window_s=0.1),
                             open_set=CLOSED_SET)
    core = PredictorCore('p1', 'R', arm, targets=[TARGET, second], seeder=LineSeeder(),
                         executor=InlineExecutor(), config=config)
    inside, after = [], []
    for i in range(t.shape[0]):
        out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
        running = core._running
        if out is None or running is None or out.phase is None:
            continue
        if t[i] - running.onset_s < 0.1:
            inside.append(out.target_probabilities)
            assert -1 not in running.estimators   # the pooled evidence's, not yet needed
        else:
            after.append(out.target_probabilities)
    assert len(inside) >= 4 and len(after) > 50
    np.testing.assert_array_equal(np.array(inside), 0.5)   # the uniform prior
    assert max(abs(p[0] - 0.5) for p in after) > 0.4


def _dataset_stream(subject, side):
    """Stamps (n,) s and postures (n, 3, 3) m of one arm's trials, recorded order, 2 s apart."""
    trials = load_person(subject, sides=[side])
    streams, _ = subject_streams(trials, start_stamp_ns=0, trial_gap_ns=2_000_000_000)
    stamps = streams[0].stamps_ns
    return stamps * 1e-9, np.stack([s.positions_m for s in streams], axis=1), trials


def test_untempered_target_evidence_is_confident_when_a_new_target_is_reached(arm):
    """ADL001 R reaches across five times, then forward: F2..F5 go to the forward target.

    The hard case of the online evaluation on the subjects outside the bundled bag
    (``bench/bench_online_accuracy.py``): after five across reaches the forward target is
    learned from one reach. With the defaults (evidence untempered, the open set on) the
    forward target holds P >= 0.9 at 30 % of each later forward reach, the new-target
    component's share counted against it. The known targets' evidence alone (open set off)
    untempered holds >= 0.85 (measured 0.96, 0.90, 1.00, 1.00); tempered by 0.5 it fell to
    0.85 and 0.74 at F2 and F3, and the mixture's mean was pulled towards the across target
    (bench: wrist DTW at 30 % of F2 2.07 cm, against 0.75 offline with the task known).
    """
    t, x, trials = _dataset_stream('ADL001', 'R')
    assert [trial.task for trial in trials] == ['A'] * 5 + ['F'] * 5
    movements = _movements(t, x)
    probabilities = {}
    runs = {'default': PredictorConfig(),
            1.0: PredictorConfig(open_set=CLOSED_SET),
            0.5: PredictorConfig(prediction=PredictionConfig(target_evidence_weight=0.5),
                                 open_set=CLOSED_SET)}
    for name, config in runs.items():
        with PredictorCore('adl001', 'R', arm, config=config,
                           executor=InlineExecutor()) as core:
            outputs = _feed(core, t, x)
            forward = int(np.argmin(np.linalg.norm(core.targets.positions_m
                                                   - trials[-1].wrist_m[-1], axis=1)))
            probabilities[name] = []
            for movement in movements:
                if np.linalg.norm(movement.wrist_m[-1] - trials[-1].wrist_m[-1]) > 0.05:
                    continue   # an across reach
                chosen = _output_at(outputs, movement)
                probs, best = chosen.target_probabilities, chosen.most_likely_target
                known = 1.0 - chosen.new_target_probability
                probabilities[name].append((known * float(probs[forward])
                                            if forward < probs.size else 0.0, best == forward))
    print('\nP(forward) at 30 % of the forward reaches (default, closed set untempered, '
          'tempered by 0.5):', probabilities)
    assert all(len(p) == 5 for p in probabilities.values())   # F1 (no target yet) .. F5
    assert all(best and p >= 0.9 for p, best in probabilities['default'][1:])
    assert all(best and p >= 0.85 for p, best in probabilities[1.0][1:])
    assert min(p for p, _ in probabilities[0.5][1:]) < 0.8
