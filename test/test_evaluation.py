"""Tests of the prediction experiment (reach_eval.evaluation, baselines, reach_evaluate)."""

import dataclasses
import json

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from hybrid_predictor import minimum_jerk
import reach_eval as evaluation
from reach_eval import baselines
from reach_eval.errors import BaselineError, EvaluationError
from reach_eval.ue_adl import default_dataset_root

RATE_HZ = 100.0
SUBSET = ('ADL003',)


@pytest.fixture(scope='module', autouse=True)
def one_blas_thread():
    # Small matrices: BLAS threads only contend on the 2 shared cores (100 s -> 3 s).
    with threadpool_limits(1):
        yield


def minimum_jerk_reach(start, end, duration_s):
    times = np.arange(0.0, duration_s + 1e-9, 1.0 / RATE_HZ)
    zero = np.zeros_like(start)
    return times, minimum_jerk.quintic(start, zero, zero, end, duration_s, times)


def synthetic_trial(times, wrist, index=1):
    joints = np.stack([np.zeros_like(wrist), 0.5 * wrist, wrist], axis=1)
    return evaluation.ReachTrial('S', 'R', 'F', index, times, joints)


def test_minimum_jerk_profile_meets_its_boundary_states():
    x0, v0, a0, xf = np.array([0.1]), np.array([0.4]), np.array([-1.0]), np.array([0.5])
    h = 1e-4

    def derivatives(t):
        y = minimum_jerk.quintic(x0, v0, a0, xf, 0.8, np.array([t - h, t, t + h]))
        y = y[:, 0]
        return y[1], (y[2] - y[0]) / (2 * h), (y[2] - 2 * y[1] + y[0]) / h ** 2

    def inside(t):
        # Central differences strictly inside [0, T] (the profile is clamped outside).
        return derivatives(min(max(t, 2 * h), 0.8 - 2 * h))

    position, velocity, acceleration = inside(0.0)
    assert position == pytest.approx(0.1 + 0.4 * 2 * h, abs=1e-6)
    assert velocity == pytest.approx(0.4, abs=1e-3)
    assert acceleration == pytest.approx(-1.0, abs=0.02)
    position, velocity, acceleration = inside(0.8)
    assert position == pytest.approx(0.5, abs=1e-6)
    assert abs(velocity) < 1e-3 and abs(acceleration) < 0.02
    beyond = minimum_jerk.quintic(x0, v0, a0, xf, 0.8, np.array([1.0, 2.0]))
    np.testing.assert_allclose(beyond[:, 0], 0.5)


def test_minimum_jerk_told_the_true_end_on_an_exact_minimum_jerk_reach_is_exact():
    start, end = np.array([0.1, -0.2, 0.0]), np.array([0.35, 0.05, 0.08])
    times, wrist = minimum_jerk_reach(start, end, 1.2)
    trial = synthetic_trial(times, wrist)
    cut = trial.cut_index(0.3)
    prediction = baselines.minimum_jerk_from_state(
        times[:cut + 1], trial.joints_m[:cut + 1, 1:], trial.joints_m[-1, 1:],
        trial.duration_s - times[cut], use_acceleration=True)
    errors = evaluation.score(prediction, trial, cut)
    assert max(errors['dtw_cm']) < 0.1 and max(errors['rmse_cm']) < 0.1
    # The default (zero acceleration at the cut) is close, not exact.
    rough = baselines.minimum_jerk_from_state(
        times[:cut + 1], trial.joints_m[:cut + 1, 1:], trial.joints_m[-1, 1:],
        trial.duration_s - times[cut])
    assert 0.05 < max(evaluation.score(rough, trial, cut)['rmse_cm']) < 2.0


def test_constant_velocity_on_a_constant_velocity_motion_is_exact():
    rng = np.random.default_rng(3)
    velocity = rng.normal(size=3) * 0.2
    times = np.arange(0.0, 1.0 + 1e-9, 1.0 / RATE_HZ)
    wrist = np.array([0.2, 0.0, 0.1]) + times[:, None] * velocity
    trial = synthetic_trial(times, wrist)
    cut = trial.cut_index(0.3)
    prediction = baselines.constant_velocity(times[:cut + 1], trial.joints_m[:cut + 1, 1:],
                                             trial.duration_s)
    errors = evaluation.score(prediction, trial, cut)
    assert max(errors['dtw_cm']) < 1e-6 and max(errors['rmse_cm']) < 1e-6
    assert prediction.end_time_s == pytest.approx(1.0)


def test_template_and_mp_promp_reproduce_identical_earlier_trials():
    times, wrist = minimum_jerk_reach(np.array([0.1, -0.2, 0.0]), np.array([0.35, 0.0, 0.1]),
                                      1.0)
    trial = synthetic_trial(times, wrist, index=3)
    earlier = [(times, trial.joints_m[:, 1:])] * 2
    cut = trial.cut_index(0.4)
    phase = times[cut] / times[-1]
    template = baselines.template_prediction(earlier, times[cut], trial.joints_m[cut, 1:],
                                             phase)
    assert max(evaluation.score(template, trial, cut)['rmse_cm']) < 0.05
    library = baselines.mp_promp_prediction(earlier + [(times, trial.joints_m[:, 1:] + 0.002)],
                                            times[cut], trial.joints_m[cut, 1:], phase)
    assert max(evaluation.score(library, trial, cut)['dtw_cm']) < 0.5


def test_rmse_holds_the_last_predicted_point_beyond_the_predicted_end():
    prediction = baselines.PointPrediction(np.array([0.1, 0.2]),
                                           np.array([[[0.0, 0.0, 0.0]], [[0.01, 0.0, 0.0]]]))
    aligned = evaluation.aligned_prediction(prediction, np.array([0.15, 0.5, 1.0]))
    np.testing.assert_allclose(aligned[:, 0, 0], [0.005, 0.01, 0.01])


def test_bad_arguments_raise_value_errors_with_expected_and_got():
    with pytest.raises(BaselineError, match='expected at least one earlier trial'):
        baselines.template_prediction([], 0.3, np.zeros((2, 3)), 0.3)
    with pytest.raises(BaselineError, match='expected'):
        baselines.constant_velocity(np.array([0.0, 0.0]), np.zeros((2, 3)), 1.0)
    with pytest.raises(EvaluationError, match='main_fraction'):
        evaluation.EvaluationConfig(fractions=(0.2,), main_fraction=0.3)
    with pytest.raises(EvaluationError, match='methods'):
        evaluation.EvaluationConfig(methods=('magic',))
    assert issubclass(EvaluationError, ValueError) and issubclass(BaselineError, ValueError)


@pytest.fixture(scope='module')
def subset_result():
    sequences = evaluation.load_sequences(default_dataset_root(), SUBSET)
    config = evaluation.EvaluationConfig(fractions=(0.2, 0.3))
    return evaluation.evaluate(sequences, config=config)


def test_protocol_on_a_subset_scores_every_method_and_trial(subset_result):
    summary = evaluation.summarise(subset_result)
    table = summary['pooled_k2plus']
    assert set(table) == set(evaluation.METHODS)
    for method, row in table.items():
        assert row['n'] == 4 * 4, method
        for point in evaluation.SCORED_POINTS:
            assert np.isfinite(row[point]['dtw_cm']) and np.isfinite(row[point]['rmse_cm'])
    assert summary['k1']['ours']['n'] == 4
    coverage = table['ours']['wrist']['coverage']
    assert 0.0 <= coverage <= 1.0
    assert len(subset_result.kl) == 4 * 5
    accuracy = summary['target_accuracy']['k2plus']
    assert set(accuracy) == {'0.1', '0.2', '0.3'} and accuracy['0.3']['n'] == 2 * 2 * 4
    json.dumps(subset_result.to_dict())


def test_ours_beats_constant_velocity_on_the_subset(subset_result):
    table = evaluation.summarise(subset_result)['pooled_k2plus']
    for point in evaluation.SCORED_POINTS:
        assert table['ours'][point]['dtw_cm'] < table['constant_velocity'][point]['dtw_cm']
        assert table['ours'][point]['rmse_cm'] < table['constant_velocity'][point]['rmse_cm']


def test_reach_evaluate_writes_its_files_and_prints_the_table(tmp_path, capsys):
    from reach_tools.evaluate import main

    out = tmp_path / 'eval'
    status = main(['--subjects', *SUBSET, '--fractions', '0.3', '--out', str(out),
                   '--held-out', 'ADL003', '--methods', 'ours', 'minjerk_mean_end',
                   '--seed', 'straight_line'])  # the composite seed: in the full run
    assert status == 0
    for name in ('results.json', 'summary.md', 'per_k.png', 'kl.png', 'per_fraction.png',
                 'calibration.png'):
        assert (out / name).stat().st_size > 0, name
    document = json.loads((out / 'results.json').read_text())
    assert document['schema'] == evaluation.SCHEMA and document['seed'] == 'straight_line_seed'
    assert document['summary_held_out']['pooled_k2plus']['ours']['n'] == 16
    assert not list(out.glob('.*'))  # no temporary file left behind
    printed = capsys.readouterr().out
    assert '| ours (hybrid' in printed and 'minimum jerk to the mean end' in printed


def test_reach_evaluate_rejects_a_bad_fraction(tmp_path, capsys):
    from reach_tools.evaluate import main

    assert main(['--subjects', 'ADL003', '--fractions', '1.5', '--out', str(tmp_path)]) == 2
    assert 'evaluation.fractions: expected (0, 1)' in capsys.readouterr().err
    assert main(['--subjects', 'ADL003', '--end-std-m', '-1', '--out', str(tmp_path)]) == 2
    assert 'ours.end_std_m: expected > 0' in capsys.readouterr().err


def test_the_bundled_bag_gives_the_same_errors_as_the_csv_dataset():
    from pathlib import Path

    from reach_tools.evaluate import load_bag_sequences

    bag = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
    from_bag = load_bag_sequences(bag, list(SUBSET))
    from_csv = evaluation.load_sequences(default_dataset_root(), SUBSET)
    assert sorted(from_bag) == sorted(from_csv)
    config = evaluation.EvaluationConfig(fractions=(0.3,),
                                         methods=('ours', 'minjerk_mean_end'))
    results = [evaluation.evaluate(s, config=config, targets=False).records
               for s in (from_bag, from_csv)]
    assert len(results[0]) == len(results[1]) == 4 * 5 + 4 * 4
    for a, b in zip(*results):
        np.testing.assert_allclose(a['dtw_cm'], b['dtw_cm'], atol=1e-9)
        np.testing.assert_allclose(a['rmse_cm'], b['rmse_cm'], atol=1e-9)


def test_calibration_is_online_and_moves_the_50_percent_fraction_towards_one_half():
    sequences = evaluation.load_sequences(default_dataset_root(), SUBSET)
    key = sorted(sequences)[0]
    config = evaluation.EvaluationConfig(fractions=(0.3,), methods=('ours',))
    full = evaluation.evaluate({key: sequences[key]}, config=config, targets=False).records
    # Online: the first three trials alone give the same predictions (a trial's
    # innovations only reach later trials) ...
    short = evaluation.evaluate({key: sequences[key][:3]}, config=config,
                                targets=False).records
    for a, b in zip(short, full[:3]):
        assert a['cov_scale'] == b['cov_scale']
        np.testing.assert_allclose(a['calibration']['0.5'], b['calibration']['0.5'])
    # ... the seed's and the first learned prediction keep scale 1 (nothing learned yet).
    assert full[0]['cov_scale'] == full[1]['cov_scale'] == [1.0, 1.0]
    assert all(s < 1.0 for r in full[2:] for s in r['cov_scale'])
    # Without calibration the ellipsoids are too wide; with it closer to nominal.
    off = dataclasses.replace(config, ours=dataclasses.replace(config.ours, calibrate=False))
    raw = evaluation.evaluate(sequences, config=off, targets=False)
    calibrated = evaluation.evaluate(sequences, config=config, targets=False)
    rows = [evaluation.pooled(r.records, 'ours', 0.3, [3, 4, 5])['wrist']
            for r in (raw, calibrated)]
    assert rows[0]['inside_50'] > 0.8
    assert abs(rows[1]['inside_50'] - 0.5) < abs(rows[0]['inside_50'] - 0.5) - 0.1
    assert 0.8 < rows[1]['coverage'] < rows[0]['coverage']


def test_the_end_estimator_pins_the_predicted_end_and_is_checked():
    with pytest.raises(EvaluationError, match='end_estimator'):
        evaluation.OursConfig(end_estimator='fingertip')
    with pytest.raises(EvaluationError, match='end_decay'):
        evaluation.OursConfig(end_decay=1.5)
    with pytest.raises(EvaluationError, match='end_std_m'):
        evaluation.OursConfig(end_std_m=0.0)
    sequences = evaluation.load_sequences(default_dataset_root(), SUBSET)
    trials = sequences[sorted(sequences)[0]]
    config = evaluation.OursConfig(end_estimator='last')
    promp = evaluation.straight_line_seed(trials[0], config)
    for trial in trials[:2]:
        promp = promp.update(trial.t_s, trial.flat_m)
    assert evaluation.ours_end(trials[:0], config) is None
    assert evaluation.ours_end(trials[:2], evaluation.OursConfig()) is None
    end = evaluation.ours_end(trials[:2], config)
    np.testing.assert_allclose(end, trials[1].joints_m[-1, 2])
    target = end + np.array([0.0, 0.02, 0.0])  # 2 cm aside: the ProMP alone ends elsewhere
    cut = trials[2].cut_index(0.3)
    own, _ = evaluation.predict_ours(promp, trials[2], cut, config)
    pinned, _ = evaluation.predict_ours(promp, trials[2], cut, config, end_m=target)
    # Pinned with a 3 mm std, the prefix still pulls a little (about 5 mm of the 2 cm).
    missed = [np.linalg.norm(p.mean_m[-1, 1] - target) for p in (own, pinned)]
    assert missed[0] > 0.015 and missed[1] < 0.3 * missed[0]


def test_reach_evaluate_writes_a_results_page_with_both_experiments(tmp_path, capsys):
    from pathlib import Path

    from reach_tools.evaluate import main

    bag = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
    page = tmp_path / 'docs' / 'results.md'
    assert main(['--bag', str(bag), '--subjects', *SUBSET, '--fractions', '0.3',
                 '--methods', 'ours', 'minjerk_mean_end', '--seed', 'straight_line',
                 '--no-targets', '--no-plots', '--out', str(tmp_path / 'eval'),
                 '--results', str(page)]) == 0
    text = page.read_text()
    assert text.startswith('# Results\n\nGenerated by `reach_evaluate --bag')
    for heading in ('## Offline', '## Online', '## Latency'):
        assert heading in text
    assert '| all | 30% | 40 / ' in text   # every reach of the bag's four arms
    assert main(['--subjects', *SUBSET, '--results', str(page)]) == 2
    assert '--results needs --bag' in capsys.readouterr().err
