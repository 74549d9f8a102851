"""The package's public API, and its classes' defaults are the ones the node runs."""

import inspect

import hybrid_predictor
from hybrid_predictor import (
    PhaseEstimator, PredictorConfig, PredictorCore, ProMP, SeedConfig, SeedingConfig,
)


def test_the_public_names_import_from_the_package():
    assert {'ProMP', 'PhaseEstimator', 'PredictorCore', 'PredictorConfig'} <= set(
        hybrid_predictor.__all__)
    for name in hybrid_predictor.__all__:
        assert getattr(hybrid_predictor, name).__module__.startswith('hybrid_predictor.')
    assert inspect.isclass(PredictorCore)


def test_class_defaults_are_the_node_defaults():
    """A Python user who writes PhaseEstimator(promp, onset) gets what the node runs."""
    config = PredictorConfig()
    prediction = config.prediction
    defaults = {name: p.default
                for name, p in inspect.signature(PhaseEstimator).parameters.items()}
    assert defaults['n_candidates'] == prediction.n_phase_candidates
    assert defaults['evidence_weight'] == prediction.phase_evidence_weight
    assert defaults['min_step_s'] == prediction.min_horizon_s
    assert defaults['minimum_jerk_kappa'] == prediction.minimum_jerk_kappa
    assert defaults['minimum_jerk_rise'] == prediction.minimum_jerk_rise
    assert defaults['map_full_every'] == prediction.phase_map_full_every
    promp = ProMP(9)
    assert (promp.n_basis, promp.noise_std_m, promp.kappa_0) == (
        config.promp.n_basis, config.promp.noise_std_m, config.promp.kappa_0)
    seed_prior = inspect.signature(ProMP.from_seed).parameters['prior_std_m'].default
    assert seed_prior == SeedConfig().prior_std_m == config.seeding.fallback_prior_std_m
    assert SeedingConfig().seed == SeedConfig()
