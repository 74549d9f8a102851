"""Tests of the GPR person models: alpha* = GPR(q_s, q_e) (eq. 9), updates (Sec. 4.3.3)."""

import copy
import json
import os

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError

from ioc_worker.errors import GprFitError, PersonModelError
from ioc_worker.gpr import (
    INPUT_OFFSET_RAD, INPUT_SCALE_RAD, log_ratio_to_weights, MAX_TRAINING_POINTS,
    PAPER_START_WEIGHTS, PersonGpr, posture_inputs, WeightGpr, weights_to_log_ratio,
)
from ioc_worker.model_store import load_person_models, save_person_model
from ioc_worker.person_model import check_person_model_dict, MAX_JSON_BYTES, PersonModel

# Joint ranges of real reaches (arm_model.py): q1, q2, q3 of the start, then of the end.
LOW_RAD = np.array([1.2, -0.2, 0.3] * 2)
HIGH_RAD = np.array([2.3, 0.9, 2.0] * 2)
# A person's constant deviation from the population in log-ratio coordinates: norm 1.03,
# weights up to a factor ~2.3 apart from the population's.
PERSON_OFFSET = np.array([0.8, -0.5, 0.3, 0.2])


def true_log_ratio(x_rad):
    """Smooth synthetic population map (q_s, q_e) -> ILR coordinates (n, 4)."""
    u = (x_rad - INPUT_OFFSET_RAD) / INPUT_SCALE_RAD
    return np.stack([np.sin(u[:, 0] + u[:, 3]), 0.8 * u[:, 2] - 0.5 * u[:, 5],
                     np.cos(u[:, 1]), 0.5 * u[:, 4] * u[:, 0]], axis=1)


def person_weights(x_rad, rng, noise=0.05):
    """IOC results of the synthetic person: population map + offset + per-reach scatter."""
    z = true_log_ratio(x_rad) + PERSON_OFFSET
    return log_ratio_to_weights(z + noise * rng.standard_normal(z.shape))


def postures(rng, n):
    return rng.uniform(LOW_RAD, HIGH_RAD, size=(n, 6))


@pytest.fixture(scope='module')
def train():
    rng = np.random.default_rng(1)
    x = postures(rng, 30)
    z = true_log_ratio(x) + 0.02 * rng.standard_normal((30, 4))
    return x, log_ratio_to_weights(z)


@pytest.fixture(scope='module')
def population(train):
    return WeightGpr().fit(*train)


@pytest.fixture(scope='module')
def person_history(population):
    """Models after 0, 1, ..., 20 IOC results of the synthetic person."""
    rng = np.random.default_rng(2)
    x = postures(rng, 20)
    alpha = person_weights(x, rng)
    models = [PersonModel.new('subject_01', population, 0.30, 0.27, stamp=100.0)]
    for k in range(20):
        models.append(models[-1].update(x[k, :3], x[k, 3:], alpha[k], stamp=101.0 + k))
    return x, alpha, models


def assert_on_simplex(alpha):
    assert np.all(np.isfinite(alpha))
    assert np.all(alpha >= 0.0)
    np.testing.assert_allclose(alpha.sum(axis=-1), 1.0, rtol=0, atol=1e-12)


def offset_fraction(model, population, x_rad):
    """How far (0 = population, 1 = person) the prediction moved along PERSON_OFFSET."""
    shift = (weights_to_log_ratio(model.predict(x_rad[:, :3], x_rad[:, 3:]))
             - weights_to_log_ratio(population.predict(x_rad)))
    return shift @ PERSON_OFFSET / (PERSON_OFFSET @ PERSON_OFFSET)


def test_log_ratio_round_trip_and_zero_floor():
    rng = np.random.default_rng(0)
    z = rng.normal(scale=2.0, size=(50, 4))
    np.testing.assert_allclose(weights_to_log_ratio(log_ratio_to_weights(z)), z, atol=1e-12)
    # An exact zero from the IOC becomes the floor, 1e-4 of the total: finite, and far
    # below the other weights; mapping back keeps it small but positive.
    z0 = weights_to_log_ratio(np.array([0.0, 0.25, 0.25, 0.25, 0.25]))
    assert np.all(np.isfinite(z0))
    back = log_ratio_to_weights(z0)
    assert 0.0 < back[0] < 2e-4
    assert_on_simplex(back)


def test_posture_inputs_stack_start_and_end():
    x = posture_inputs([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(x, [[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    with pytest.raises(PersonModelError, match=r'shape \(3,\) or \(n, 3\)'):
        posture_inputs([1.0, 2.0], [4.0, 5.0])


def test_empty_population_is_the_paper_start():
    model = WeightGpr().fit(np.empty((0, 6)), np.empty((0, 5)))
    mean = model.predict(postures(np.random.default_rng(0), 3))
    np.testing.assert_allclose(mean, np.tile(PAPER_START_WEIGHTS, (3, 1)), atol=1e-15)
    np.testing.assert_allclose(PAPER_START_WEIGHTS, [1 / 6, 1 / 3, 1 / 6, 1 / 6, 1 / 6])
    uniform = WeightGpr(prior_weights=[0.2] * 5).fit(np.empty((0, 6)), np.empty((0, 5)))
    np.testing.assert_allclose(uniform.predict(np.zeros((1, 6))), [[0.2] * 5], atol=1e-15)


def test_predictions_always_on_the_simplex(population, person_history, train):
    rng = np.random.default_rng(3)
    inside = postures(rng, 100)
    far = rng.uniform(-50.0, 50.0, size=(100, 6))
    huge = np.array([[1e6] * 6, [-1e6] * 6])
    few = WeightGpr().fit(train[0][:2], train[1][:2])
    # An IOC result with exact zeros and one dominant cost pulls the log-ratios far out.
    extreme = WeightGpr().fit(train[0][:3], [[1.0, 0, 0, 0, 0], [0, 0, 0, 0, 1.0],
                                             [0.5, 0.5, 0, 0, 0]])
    models = [population, few, extreme, person_history[2][1].gpr, person_history[2][-1].gpr]
    for model in models:
        for x in (inside, far, huge):
            mean, cov = model.predict(x, return_cov=True)
            assert_on_simplex(mean)
            assert np.all(np.isfinite(cov))
            # Delta-method covariance of weights that sum to one: rows sum to zero, PSD.
            np.testing.assert_allclose(cov.sum(axis=2), 0.0, atol=1e-12)
            assert np.linalg.eigvalsh(cov).min() > -1e-12
            assert_on_simplex(model.sample(x[:5], 50, random_state=4))


def test_population_interpolates_and_beats_the_constant_mean(population, train):
    x, alpha = train
    # Training targets carry 0.02 log-ratio noise; measured max error 1e-4 (the fitted
    # noise level ends on its lower bound, the map is smooth enough to interpolate).
    train_error = np.abs(population.predict(x) - alpha).max()
    assert train_error < 0.01, train_error
    rng = np.random.default_rng(5)
    x_test = postures(rng, 300)
    alpha_test = log_ratio_to_weights(true_log_ratio(x_test))
    gp_error = np.abs(population.predict(x_test) - alpha_test).mean()
    # The constant mean: the training data's mean log-ratio (its compositional centre).
    constant = log_ratio_to_weights(weights_to_log_ratio(alpha).mean(axis=0))
    constant_error = np.abs(constant - alpha_test).mean()
    # Measured: 0.008 against 0.065 (30 training points in 6 dimensions).
    assert gp_error < 0.3 * constant_error, (gp_error, constant_error)
    # Far from all data the prediction falls back to the constant mean, with more variance.
    far = np.full((1, 6), 40.0)
    np.testing.assert_allclose(population.predict(far)[0], constant, atol=1e-9)
    var_in = population.predict_log_ratio(x_test[:1])[1][0]
    var_far = population.predict_log_ratio(far)[1][0]
    assert var_far > 10.0 * var_in


def test_fit_is_deterministic(train):
    a = WeightGpr().fit(train[0][:6], train[1][:6])
    b = WeightGpr().fit(train[0][:6], train[1][:6])
    assert a.kernel_params_ == b.kernel_params_


def test_hyperparameters_stay_in_bounds_with_few_points(train):
    for n in (1, 2, 3):
        model = WeightGpr().fit(train[0][:n], train[1][:n])
        params = model.kernel_params_
        # exp(log(bound)) may land a rounding error outside the bound.
        assert 0.1 * (1 - 1e-9) <= params['amplitude'] <= 100.0 * (1 + 1e-9)
        assert all(0.1 * (1 - 1e-9) <= v <= 100.0 * (1 + 1e-9)
                   for v in params['length_scales'])
        # One point: no variation seen, but the predictive log-ratio variance stays at
        # least the amplitude floor away from the data.
        assert model.predict_log_ratio(np.full((1, 6), 40.0))[1][0] >= 0.1


def test_delta_method_covariance_matches_samples(population):
    x = postures(np.random.default_rng(6), 2)
    far = np.vstack([x, np.full((1, 6), 3.0)])
    mean, cov = population.predict(far, return_cov=True)
    samples = population.sample(far, 20000, random_state=7)
    for i in range(far.shape[0]):
        sample_cov = np.cov(samples[i].T)
        # The delta method is first order: within 15% while the log-ratio std is small
        # (the first two points); a looser check on the far point, where it is ~0.5.
        tol = 0.15 if i < 2 else 0.6
        np.testing.assert_allclose(np.diag(cov[i]), np.diag(sample_cov),
                                   rtol=tol)


def test_person_without_data_is_the_population(population, person_history):
    model = person_history[2][0]
    assert model.version == 0 and model.inputs_rad.shape == (0, 6)
    x = postures(np.random.default_rng(8), 50)
    np.testing.assert_array_equal(model.predict(x[:, :3], x[:, 3:]), population.predict(x))


def test_person_shrinks_towards_the_population_then_follows_the_person(population,
                                                                       person_history):
    x, alpha, models = person_history
    x_test = postures(np.random.default_rng(9), 200)
    # With the prior c0 + c1 = w a single result moves the prediction halfway at its own
    # posture (c / (c + w) = 1/2) and two results about 2/3 (they lie at different
    # postures, so a bit less); both well short of the person.
    one = offset_fraction(models[1], population, x[:1])[0]
    two = offset_fraction(models[2], population, x[:2]).mean()
    assert 0.4 < one < 0.6, one
    assert 0.5 < two < 0.75, two
    assert one < two
    # Elsewhere a result counts less: through the person-wide offset c0 (1/4 beyond the
    # length scales) plus what the RBF part carries over (measured 0.46 on average, the
    # fitted length scales being 1.6-5.4 half-ranges).
    one_far = offset_fraction(models[1], population, x_test).mean()
    assert 0.15 < one_far < one, one_far
    # Twenty results: the person's kernel is fitted by marginal likelihood and the model
    # follows the person on held-out postures (measured 0.977-0.982; IOC scatter 0.05).
    twenty = offset_fraction(models[20], population, x_test)
    assert np.all(np.abs(twenty - 1.0) < 0.1), (twenty.min(), twenty.max())
    truth = log_ratio_to_weights(true_log_ratio(x_test) + PERSON_OFFSET)
    person_error = np.abs(models[20].predict(x_test[:, :3], x_test[:, 3:]) - truth).mean()
    population_error = np.abs(population.predict(x_test) - truth).mean()
    assert person_error < 0.2 * population_error, (person_error, population_error)
    # Monotone approach as results accumulate.
    fractions = [offset_fraction(models[k], population, x_test).mean() for k in (0, 1, 2, 20)]
    assert fractions == sorted(fractions) and fractions[0] == 0.0


def test_update_returns_a_new_version_and_leaves_the_old_one(person_history):
    _, _, models = person_history
    assert [m.version for m in models] == list(range(21))
    assert [m.inputs_rad.shape[0] for m in models] == list(range(21))
    assert models[5].stamp == 105.0
    assert not models[4].gpr.optimized_ and models[5].gpr.optimized_
    with pytest.raises(PersonModelError, match='summing to 1'):
        models[1].update([1.5, 0.2, 1.0], [1.8, 0.5, 1.5], [0.5, 0.5, 0.5, 0.5, 0.5], 1.0)
    with pytest.raises(PersonModelError, match=r'shape \(n, 5\)'):
        models[1].update([1.5, 0.2, 1.0], [1.8, 0.5, 1.5], [0.5, 0.5], 1.0)
    with pytest.raises(PersonModelError, match='finite'):
        models[1].update([1.5, np.nan, 1.0], [1.8, 0.5, 1.5], [0.2] * 5, 1.0)


@pytest.mark.parametrize('n_results', [0, 1, 2, 20])
def test_json_round_trip_is_exact(person_history, n_results):
    model = person_history[2][n_results]
    text = model.to_json()
    loaded = PersonModel.from_json(text)
    assert loaded.to_json() == text
    x = np.vstack([postures(np.random.default_rng(10), 100), np.full((1, 6), 9.0)])
    mean, cov = model.predict(x[:, :3], x[:, 3:], return_cov=True)
    mean_loaded, cov_loaded = loaded.predict(x[:, :3], x[:, 3:], return_cov=True)
    np.testing.assert_allclose(mean_loaded, mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov_loaded, cov, rtol=0, atol=1e-12)
    data = json.loads(text)
    assert data['schema'] == 'person_model/2' and data['side'] == 'R'
    assert data['person_id'] == 'subject_01' and data['version'] == n_results
    assert data['arm'] == {'upper_arm_m': 0.30, 'forearm_m': 0.27, 'height_m': 1.75,
                           'mass_kg': 75.0, 'sex': 'M'}
    assert len(data['gpr']['inputs_rad']) == n_results
    assert len(data['gpr']['population']['outputs']) == 30


def test_loaded_model_keeps_updating(person_history):
    x, alpha, models = person_history
    loaded = PersonModel.from_json(models[4].to_json())
    direct = models[4].update(x[4, :3], x[4, 3:], alpha[4], 200.0)
    after = loaded.update(x[4, :3], x[4, 3:], alpha[4], 200.0)
    assert after.version == 5 and after.gpr.optimized_
    assert after.gpr.kernel_params_ == direct.gpr.kernel_params_


@pytest.fixture(scope='module')
def valid_dict(person_history):
    return json.loads(person_history[2][2].to_json())


def broken(valid_dict, change):
    data = copy.deepcopy(valid_dict)
    change(data)
    return data


@pytest.mark.parametrize('change, message', [
    (lambda d: d.update(schema='arm_model/1'), "expected schema 'person_model/2'"),
    (lambda d: d.update(schema='person_model/0'), "unsupported schema version 'person_model/0'"),
    (lambda d: d.update(schema='person_model/3'), "unsupported schema version 'person_model/3'"),
    (lambda d: d.update(side='X'), "invalid side: side must be 'R'/'right' or 'L'/'left'"),
    (lambda d: d['arm'].update(mass_kg=5.0), r'invalid arm: mass_kg must be in \[20, 250\] kg'),
    (lambda d: d.pop('version'), r"missing key\(s\) \['version'\]"),
    (lambda d: d.update(version=True), 'version of JSON type integer, got boolean'),
    (lambda d: d.update(version=-1), 'version >= 0'),
    (lambda d: d.update(person_id='../etc'), 'expected person_id of 1-64 characters'),
    (lambda d: d.update(stamp=float('nan')), 'expected finite stamp'),
    (lambda d: d['arm'].update(forearm_m='0.27'), 'arm.forearm_m of JSON type number, got string'),
    (lambda d: d['gpr']['inputs_rad'][0].__setitem__(2, float('nan')),
     r'finite gpr.inputs_rad, got nan at index \(0, 2\)'),
    (lambda d: d['gpr']['inputs_rad'][1].pop(), r'gpr.inputs_rad\[1\] as an array of 6 numbers'),
    (lambda d: d['gpr']['outputs'].pop(), 'as many gpr.inputs_rad as gpr.outputs rows'),
    (lambda d: d['gpr']['population']['outputs'][0].__setitem__(0, 0.9),
     'gpr.population.outputs: expected weights summing to 1'),
    (lambda d: d['gpr']['outputs'][0].__setitem__(0, -0.1), 'expected weights >= 0'),
    (lambda d: d['gpr']['kernel'].pop('noise_level'), 'expected gpr.kernel keys'),
    (lambda d: d['gpr']['population']['kernel'].update(amplitude=0.0),
     'gpr.population.kernel.amplitude > 0'),
    (lambda d: d['gpr']['population']['kernel']['length_scales'].append(1.0),
     'length_scales as 6 finite numbers'),
    (lambda d: d['gpr'].update(cost_names=['energy'] * 5), 'expected gpr.cost_names'),
    (lambda d: d['gpr']['population'].update(
        inputs_rad=[[1.0] * 6] * (MAX_TRAINING_POINTS + 1),
        outputs=[[0.2] * 5] * (MAX_TRAINING_POINTS + 1)),
     f'at most {MAX_TRAINING_POINTS} training points'),
])
def test_validation_rejects_bad_messages(valid_dict, change, message):
    check_person_model_dict(valid_dict)
    with pytest.raises(PersonModelError, match=message):
        check_person_model_dict(broken(valid_dict, change))
    with pytest.raises(PersonModelError, match=message):
        PersonModel.from_dict(broken(valid_dict, change))


def test_from_json_rejects_nan_literals_garbage_and_oversized_text(valid_dict):
    text = json.dumps(valid_dict)
    with pytest.raises(PersonModelError, match='got the JSON constant NaN'):
        PersonModel.from_json(text.replace('"stamp": 102.0', '"stamp": NaN'))
    with pytest.raises(PersonModelError, match='expected valid JSON'):
        PersonModel.from_json(text[:-3])
    with pytest.raises(PersonModelError, match=f'at most {MAX_JSON_BYTES} bytes'):
        PersonModel.from_json(text + ' ' * MAX_JSON_BYTES)
    with pytest.raises(PersonModelError, match='expected a JSON object, got list'):
        PersonModel.from_json('[1, 2]')


def test_training_data_is_validated(train):
    x, alpha = train
    with pytest.raises(PersonModelError, match=r'inputs of shape \(n, 6\), got \(30, 5\)'):
        WeightGpr().fit(x[:, :5], alpha)
    with pytest.raises(PersonModelError, match='as many inputs as weight vectors'):
        WeightGpr().fit(x[:3], alpha[:2])
    with pytest.raises(PersonModelError, match='finite weights'):
        WeightGpr().fit(x[:1], [[np.inf, 0, 0, 0, 0]])
    with pytest.raises(PersonModelError, match=r'weight_floor in \(0, 0.2\), got 0'):
        WeightGpr(weight_floor=0.0).fit(x, alpha)


def test_numerical_failure_says_what_to_change():
    x = np.tile([1.5, 0.2, 1.0, 1.8, 0.5, 1.5], (3, 1))
    alpha = [[0.2] * 5, [0.6, 0.1, 0.1, 0.1, 0.1], [0.1, 0.6, 0.1, 0.1, 0.1]]
    kernel = {'amplitude': 1e12, 'length_scales': [1.0] * 6, 'noise_level': 1e-300}
    with pytest.raises(GprFitError, match='raise the lower bound of the noise level'):
        WeightGpr(kernel=kernel, optimize=False).fit(x, alpha)


def read_version(path):
    return json.loads(path.read_text())['version']


def test_store_never_replaces_a_newer_version(tmp_path, person_history):
    models = person_history[2]
    assert save_person_model(tmp_path, models[3])
    path = tmp_path / 'subject_01.R.json'
    assert read_version(path) == 3
    assert not save_person_model(tmp_path, models[2])
    assert not save_person_model(tmp_path, models[3])
    assert read_version(path) == 3
    assert save_person_model(tmp_path, models[4])
    assert read_version(path) == 4
    # Only the model file and the lock file remain: no temp files left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ['.subject_01.R.lock',
                                                          'subject_01.R.json']


def test_store_replaces_a_corrupt_file(tmp_path, person_history):
    (tmp_path / 'subject_01.R.json').write_text('{"schema": "person_mo')
    assert save_person_model(tmp_path, person_history[2][1])
    assert read_version(tmp_path / 'subject_01.R.json') == 1


def test_load_skips_and_reports_bad_files(tmp_path, person_history, valid_dict):
    models = person_history[2]
    save_person_model(tmp_path, models[2])
    other = PersonModel.from_dict(dict(valid_dict, person_id='subject_02', version=7))
    save_person_model(tmp_path, other)
    (tmp_path / 'corrupt.json').write_text('{"schema": "person_model/1", "person_')
    (tmp_path / 'old_schema.json').write_text(json.dumps(dict(valid_dict,
                                                              schema='person_model/0')))
    renamed = dict(valid_dict, person_id='someone_else')
    (tmp_path / 'renamed.json').write_text(json.dumps(renamed))
    os.mkfifo(tmp_path / 'ignored.fifo')
    loaded, problems = load_person_models(tmp_path)
    assert sorted(loaded) == ['subject_01.R', 'subject_02.R']
    assert loaded['subject_01.R'].version == 2 and loaded['subject_02.R'].version == 7
    assert sorted(problems) == ['corrupt.json', 'old_schema.json', 'renamed.json']
    assert 'expected valid JSON' in problems['corrupt.json']
    assert 'unsupported schema version' in problems['old_schema.json']
    assert "expected the model 'renamed'" in problems['renamed.json']
    assert load_person_models(tmp_path / 'missing') == ({}, {})


def test_estimators_follow_scikit_learn_conventions(population, train):
    fresh = clone(population)
    assert fresh.get_params() == WeightGpr().get_params()
    assert not hasattr(fresh, 'gp_')
    assert fresh.fit(*train) is fresh
    assert fresh.kernel_params_ == population.kernel_params_
    with pytest.raises(NotFittedError, match='WeightGpr instance is not fitted'):
        WeightGpr().predict(np.zeros((1, 6)))
    with pytest.raises(NotFittedError, match='WeightGpr instance is not fitted'):
        PersonGpr(WeightGpr()).fit(np.empty((0, 6)), np.empty((0, 5)))
