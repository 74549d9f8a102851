"""GPR person models: alpha* = GPR(q_s, q_e) (paper eq. 9), per person (Sec. 4.3.3).

The IOC gives, for one observed reach, a weight vector alpha* over the five basic costs of
eq. 4, in the order of :data:`COST_NAMES`, non-negative and summing to one. This module maps
the start and end postures ``(q_s, q_e)`` (arm model joints, rad) to such a weight vector
with Gaussian process regression, mean and variance, and keeps one model per person.

Coordinates
-----------
A GP on the raw weights would predict negative weights and sums other than one. The
weights are therefore modelled in isometric log-ratio (ILR) coordinates of the 5-part
simplex: ``z = V^T log(alpha)`` with ``V`` (5, 4) an orthonormal (Helmert) basis of the
sum-zero subspace, and mapped back by ``alpha = softmax(V z)``, which is always a valid
weight vector. The IOC may return exact zeros; every weight is floored at
``weight_floor`` (default 1e-4) and the vector renormalised before the log, so a zero
weight becomes "1e-4 of the total", log(2000) = 7.6 below an equal share (0.2). The ILR basis
is isometric, and all four coordinates share one kernel, so the model does not depend on
which basis or which reference cost is chosen (an additive log-ratio would single one
out). The predictive mean on the simplex is the back-transformed mean (the centre of the
logistic-normal distribution); the spread on the simplex is given by the delta method
(:meth:`predict` with ``return_cov=True``) or by samples (:meth:`sample`).

Kernel
------
``k = c * RBF(x, x'; l_1..l_6) + w * delta(x, x')`` on inputs normalised by fixed, physical
ranges (:data:`INPUT_OFFSET_RAD`, :data:`INPUT_SCALE_RAD`, the joint ranges of real reaches
mapped to [-1, 1]), not by the training data, so one or two points are normalised the same
way as a thousand. Hyperparameters are fitted by maximising the marginal likelihood within
bounds that keep one to three points sane (length scales in [0.1, 100] normalised units,
amplitude c >= 0.1, noise w >= 1e-5, in squared log-ratio units: one point cannot
claim the map is constant to better than a log-ratio std of 0.3).

Population and persons
----------------------
:class:`WeightGpr` is the population model: constant mean (the mean log-ratio of its data)
plus the GP above. With no data at all it predicts :data:`PAPER_START_WEIGHTS`, the
paper's IOC start (0.5, 1, 0.5, 0.5, 0.5) normalised (Sec. 3.2.3: joint jerk weighted 1 gave
the best results in most cases), which is also where the IOC begins its search.

:class:`PersonGpr` is a person's model: the population prediction plus a person GP on the
log-ratio residuals with prior mean zero, kernel ``c0 + c1 * RBF(l_pop) + w`` (a
person-wide offset ``c0``, a posture-dependent deviation ``c1`` with the population's
length scales, and the per-reach IOC scatter ``w``). With no personal data it returns the
population; a few results shrink towards the population (with the prior ``c0 + c1 = w``
one result moves halfway at its own posture, two results two thirds); as results
accumulate it follows the person. Below ``min_points_to_optimize`` results the person
hyperparameters are the prior ones (marginal likelihood cannot separate person offset from
scatter with one or two points); from there on ``c0, c1, w`` are fitted.

:class:`PersonModel` is the stored record (JSON schema ``person_model/1``, see
``architecture.md``): person id, version, personal training data, kernel hyperparameters,
the embedded population data, arm segment lengths and a stamp. Loading rebuilds the exact
same predictor from the stored hyperparameters without re-optimising them.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from pathlib import Path
import re
from typing import Any, Mapping
import warnings

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, RBF, WhiteKernel
from sklearn.utils.validation import check_is_fitted

from ioc_worker.errors import GprFitError, PersonModelError
from reach_common.persistence import atomic_write_text

COST_NAMES = ('hand_jerk', 'joint_jerk', 'torque_change', 'geodesic', 'energy')
N_COSTS = len(COST_NAMES)
N_INPUTS = 6
SCHEMA = 'person_model/1'

# Paper Sec. 3.2.3: the IOC starts from alpha = (0.5, 1, 0.5, 0.5, 0.5); normalised.
PAPER_START_WEIGHTS = np.array([0.5, 1.0, 0.5, 0.5, 0.5]) / 3.0

# Joint ranges of real reaches (q1 in [1.2, 2.3], q2 in [-0.2, 0.9], q3 in [0.3, 2.0] rad)
# mapped to [-1, 1]; the same for the start (first three inputs) and the end posture.
_RANGE_CENTRE_RAD = np.array([1.75, 0.35, 1.15])
_RANGE_HALF_WIDTH_RAD = np.array([0.55, 0.55, 0.85])
INPUT_OFFSET_RAD = np.concatenate([_RANGE_CENTRE_RAD, _RANGE_CENTRE_RAD])
INPUT_SCALE_RAD = np.concatenate([_RANGE_HALF_WIDTH_RAD, _RANGE_HALF_WIDTH_RAD])

DEFAULT_WEIGHT_FLOOR = 1e-4
# Exact GPs cost O(n^3) time and O(n^2) memory: 2000 points is a 32 MB kernel matrix and a
# Cholesky factorisation of well under a second; the paper has tens of reaches per person.
MAX_TRAINING_POINTS = 2000
MAX_JSON_BYTES = 5_000_000
SIMPLEX_TOLERANCE = 1e-6
_PERSON_ID_PATTERN = re.compile(r'^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$')


def _helmert_basis() -> np.ndarray:
    """Return the (5, 4) orthonormal basis of the sum-zero subspace used for the ILR."""
    basis = np.zeros((N_COSTS, N_COSTS - 1))
    for j in range(1, N_COSTS):
        basis[:j, j - 1] = 1.0 / j
        basis[j, j - 1] = -1.0
        basis[:, j - 1] /= np.linalg.norm(basis[:, j - 1])
    return basis


_ILR_BASIS = _helmert_basis()


def weights_to_log_ratio(alpha: Any, weight_floor: float = DEFAULT_WEIGHT_FLOOR) -> np.ndarray:
    """Map weight vectors to isometric log-ratio coordinates.

    Parameters
    ----------
    alpha : array_like, shape (n, 5) or (5,)
        Weights on the simplex (non-negative, summing to one).
    weight_floor : float
        Every weight is raised to at least this value and the vector renormalised before
        the log, so exact zeros from the IOC stay finite.

    Returns
    -------
    numpy.ndarray, shape (n, 4) or (4,)
        ILR coordinates ``V^T log(alpha)``.
    """
    alpha = np.asarray(alpha, dtype=float)
    floored = np.maximum(alpha, weight_floor)
    floored = floored / floored.sum(axis=-1, keepdims=True)
    return np.log(floored) @ _ILR_BASIS


def log_ratio_to_weights(z: Any) -> np.ndarray:
    """Map isometric log-ratio coordinates back to weight vectors (softmax of ``V z``).

    Parameters
    ----------
    z : array_like, shape (n, 4) or (4,)
        ILR coordinates.

    Returns
    -------
    numpy.ndarray, shape (n, 5) or (5,)
        Weights, each > 0 (barring underflow far outside any data), summing to one.
    """
    clr = np.asarray(z, dtype=float) @ _ILR_BASIS.T
    # Subtracting the maximum keeps exp() from overflowing; the ratio is unchanged.
    expo = np.exp(clr - clr.max(axis=-1, keepdims=True))
    return expo / expo.sum(axis=-1, keepdims=True)


def posture_inputs(q_start_rad: Any, q_end_rad: Any) -> np.ndarray:
    """Stack start and end postures into GPR inputs (eq. 9).

    Parameters
    ----------
    q_start_rad, q_end_rad : array_like, shape (3,) or (n, 3)
        Start and end joint angles ``(q1, q2, q3)`` of the arm model, rad.

    Returns
    -------
    numpy.ndarray, shape (n, 6)
        ``[q_s, q_e]`` per row.
    """
    q_start = np.atleast_2d(np.asarray(q_start_rad, dtype=float))
    q_end = np.atleast_2d(np.asarray(q_end_rad, dtype=float))
    if q_start.shape != q_end.shape or q_start.ndim != 2 or q_start.shape[1] != 3:
        raise PersonModelError(
            'expected q_start and q_end of shape (3,) or (n, 3) each, got '
            f'{np.shape(q_start_rad)} and {np.shape(q_end_rad)}')
    return np.hstack([q_start, q_end])


def check_inputs(x_rad: Any) -> np.ndarray:
    """Validate GPR inputs: finite, shape (n, 6); return them as a float array."""
    x = np.asarray(x_rad, dtype=float)
    if x.ndim != 2 or x.shape[1] != N_INPUTS:
        raise PersonModelError(f'expected inputs of shape (n, {N_INPUTS}), got {x.shape}')
    if not np.all(np.isfinite(x)):
        raise PersonModelError('expected finite inputs, got NaN or Inf')
    return x


def check_weights(alpha: Any) -> np.ndarray:
    """Validate weight vectors: shape (n, 5), finite, >= 0, rows summing to one.

    Rows must sum to one within :data:`SIMPLEX_TOLERANCE`; they are returned unchanged
    (the log-ratio map renormalises anyway, and leaving them bit-identical keeps a stored
    model reproducible).
    """
    a = np.asarray(alpha, dtype=float)
    if a.ndim != 2 or a.shape[1] != N_COSTS:
        raise PersonModelError(f'expected weights of shape (n, {N_COSTS}), got {a.shape}')
    if not np.all(np.isfinite(a)):
        raise PersonModelError('expected finite weights, got NaN or Inf')
    if np.any(a < 0.0):
        raise PersonModelError(f'expected weights >= 0, got minimum {a.min():.6g}')
    sums = a.sum(axis=1)
    if a.shape[0] and np.max(np.abs(sums - 1.0)) > SIMPLEX_TOLERANCE:
        worst = sums[np.argmax(np.abs(sums - 1.0))]
        raise PersonModelError(
            f'expected weights summing to 1 (+-{SIMPLEX_TOLERANCE:g}), got a row summing '
            f'to {worst:.9g}')
    return a


def _check_training_data(x_rad: Any, alpha: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validate a training set: inputs (n, 6), weights (n, 5), same n, n within limits."""
    x = check_inputs(np.reshape(x_rad, (-1, N_INPUTS)) if np.size(x_rad) == 0 else x_rad)
    a = check_weights(np.reshape(alpha, (-1, N_COSTS)) if np.size(alpha) == 0 else alpha)
    if x.shape[0] != a.shape[0]:
        raise PersonModelError(
            f'expected as many inputs as weight vectors, got {x.shape[0]} and {a.shape[0]}')
    if x.shape[0] > MAX_TRAINING_POINTS:
        raise PersonModelError(
            f'expected at most {MAX_TRAINING_POINTS} training points, got {x.shape[0]}')
    return x, a


def _fit_gp(kernel, x_norm: np.ndarray, y: np.ndarray, optimize: bool, n_restarts: int,
            random_state: int) -> GaussianProcessRegressor:
    """Fit one sklearn GP, quietly at hyperparameter bounds, with a hint on failure."""
    gp = GaussianProcessRegressor(
        kernel=kernel, optimizer='fmin_l_bfgs_b' if optimize else None,
        n_restarts_optimizer=n_restarts if optimize else 0, normalize_y=False,
        random_state=random_state)
    try:
        with warnings.catch_warnings():
            # With a handful of points hyperparameters often end on a bound; the bounds
            # are the regulariser here, so this is expected and not worth a warning.
            warnings.simplefilter('ignore', ConvergenceWarning)
            gp.fit(x_norm, y)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise GprFitError(
            f'GPR fit failed on {x_norm.shape[0]} points ({exc}); raise the lower bound '
            'of the noise level or remove duplicate inputs with conflicting weights') from exc
    return gp


class _SimplexPredictionMixin:
    """Predictions on the simplex from ``predict_log_ratio`` (shared by both GPRs)."""

    def predict(self, x_rad: Any, return_cov: bool = False):
        """Predict weight vectors alpha* = GPR(q_s, q_e) (eq. 9).

        Parameters
        ----------
        x_rad : array_like, shape (m, 6)
            Inputs ``[q_s, q_e]``, rad (see :func:`posture_inputs`).
        return_cov : bool
            Also return the delta-method covariance on the simplex.

        Returns
        -------
        mean : numpy.ndarray, shape (m, 5)
            Back-transformed predictive mean: non-negative, rows summing to one.
        cov : numpy.ndarray, shape (m, 5, 5)
            Only with ``return_cov``: ``J Sigma_z J^T`` with ``J = (diag(a) - a a^T) V``
            the Jacobian of the back-transform at the mean and ``Sigma_z = s^2 I`` the
            log-ratio predictive covariance (a new IOC result, noise included).
        """
        z_mean, z_var = self.predict_log_ratio(x_rad)
        mean = log_ratio_to_weights(z_mean)
        if not return_cov:
            return mean
        centred = (np.einsum('mi,ij->mij', mean, np.eye(N_COSTS))
                   - np.einsum('mi,mj->mij', mean, mean))
        jac = centred @ _ILR_BASIS
        cov = z_var[:, None, None] * np.einsum('mik,mjk->mij', jac, jac)
        return mean, cov

    def sample(self, x_rad: Any, n_samples: int, random_state: int = 0) -> np.ndarray:
        """Draw weight vectors from the predictive distribution (logistic normal).

        Parameters
        ----------
        x_rad : array_like, shape (m, 6)
            Inputs ``[q_s, q_e]``, rad.
        n_samples : int
            Samples per input.
        random_state : int
            Seed of the generator.

        Returns
        -------
        numpy.ndarray, shape (m, n_samples, 5)
            Samples, each a valid weight vector.
        """
        z_mean, z_var = self.predict_log_ratio(x_rad)
        rng = np.random.default_rng(random_state)
        noise = rng.standard_normal((z_mean.shape[0], n_samples, N_COSTS - 1))
        z = z_mean[:, None, :] + np.sqrt(z_var)[:, None, None] * noise
        return log_ratio_to_weights(z)


class WeightGpr(_SimplexPredictionMixin, BaseEstimator):
    """Population GPR from postures to cost weights, alpha* = GPR(q_s, q_e) (eq. 9).

    Parameters
    ----------
    kernel : dict or None
        Hyperparameters ``{'amplitude': c, 'length_scales': [6], 'noise_level': w}`` of
        ``c * RBF + w`` (log-ratio units squared; length scales in normalised input units).
        None starts from amplitude 1, length scales 1, noise 0.01; without training data
        ``c + w`` is the prior log-ratio variance (std ~1: weights within a factor ~e).
    optimize : bool
        Fit the hyperparameters by marginal likelihood (starting from ``kernel``); False
        uses ``kernel`` as given (how a stored model is rebuilt).
    prior_weights : array_like, shape (5,), or None
        Prediction when there is no training data; None is :data:`PAPER_START_WEIGHTS`.
    weight_floor : float
        Floor before the log (see :func:`weights_to_log_ratio`).
    input_offset_rad, input_scale_rad : array_like, shape (6,), or None
        Inputs are normalised as ``(x - offset) / scale``; None are the physical ranges
        :data:`INPUT_OFFSET_RAD`, :data:`INPUT_SCALE_RAD`.
    length_scale_bounds, amplitude_bounds, noise_bounds : tuple of float
        Bounds for the marginal-likelihood fit.
    n_restarts_optimizer : int
        Extra optimiser starts drawn from the bounds (seeded by ``random_state``).
    random_state : int
        Seed of the restarts.
    """

    def __init__(self, kernel: Mapping[str, Any] | None = None, optimize: bool = True,
                 prior_weights: Any = None, weight_floor: float = DEFAULT_WEIGHT_FLOOR,
                 input_offset_rad: Any = None, input_scale_rad: Any = None,
                 length_scale_bounds: tuple[float, float] = (0.1, 100.0),
                 amplitude_bounds: tuple[float, float] = (1e-1, 1e2),
                 noise_bounds: tuple[float, float] = (1e-5, 1e1),
                 n_restarts_optimizer: int = 2, random_state: int = 0) -> None:
        """Store the hyperparameters; nothing is computed before :meth:`fit`."""
        self.kernel = kernel
        self.optimize = optimize
        self.prior_weights = prior_weights
        self.weight_floor = weight_floor
        self.input_offset_rad = input_offset_rad
        self.input_scale_rad = input_scale_rad
        self.length_scale_bounds = length_scale_bounds
        self.amplitude_bounds = amplitude_bounds
        self.noise_bounds = noise_bounds
        self.n_restarts_optimizer = n_restarts_optimizer
        self.random_state = random_state

    def normalise_inputs(self, x_rad: np.ndarray) -> np.ndarray:
        """Map inputs (m, 6) in rad to normalised units, (x - offset) / scale."""
        return (x_rad - self.input_offset_) / self.input_scale_

    def fit(self, x_rad: Any, alpha: Any) -> WeightGpr:
        """Fit the GPR to IOC results.

        Parameters
        ----------
        x_rad : array_like, shape (n, 6)
            Inputs ``[q_s, q_e]``, rad; n may be 0 (the model is then the prior).
        alpha : array_like, shape (n, 5)
            IOC weight vectors on the simplex.

        Returns
        -------
        WeightGpr
            self, fitted.
        """
        x, a = _check_training_data(x_rad, alpha)
        prior = PAPER_START_WEIGHTS if self.prior_weights is None else self.prior_weights
        self.prior_weights_ = check_weights(np.reshape(prior, (1, N_COSTS)))[0]
        self.input_offset_ = np.asarray(
            INPUT_OFFSET_RAD if self.input_offset_rad is None else self.input_offset_rad,
            dtype=float).reshape(N_INPUTS)
        self.input_scale_ = np.asarray(
            INPUT_SCALE_RAD if self.input_scale_rad is None else self.input_scale_rad,
            dtype=float).reshape(N_INPUTS)
        if not np.all(self.input_scale_ > 0.0):
            raise PersonModelError(f'expected input scales > 0, got {self.input_scale_}')
        if not 0.0 < self.weight_floor < 1.0 / N_COSTS:
            raise PersonModelError(
                f'expected weight_floor in (0, {1.0 / N_COSTS}), got {self.weight_floor}')
        self.x_train_rad_ = x
        self.alpha_train_ = a
        start = {'amplitude': 1.0, 'length_scales': [1.0] * N_INPUTS, 'noise_level': 1e-2}
        start.update(self.kernel or {})
        self.kernel_params_ = _check_kernel_params(start, _POPULATION_KERNEL_KEYS)
        if x.shape[0] == 0:
            self.mean_log_ratio_ = weights_to_log_ratio(self.prior_weights_, self.weight_floor)
            self.gp_ = None
            return self
        z = weights_to_log_ratio(a, self.weight_floor)
        # Constant mean = the data's mean log-ratio: far from data the model falls back to
        # the population average, not to an arbitrary prior.
        self.mean_log_ratio_ = z.mean(axis=0)
        fixed = not self.optimize
        kernel = (
            ConstantKernel(self.kernel_params_['amplitude'],
                           'fixed' if fixed else self.amplitude_bounds)
            * RBF(np.array(self.kernel_params_['length_scales']),
                  'fixed' if fixed else self.length_scale_bounds)
            + WhiteKernel(self.kernel_params_['noise_level'],
                          'fixed' if fixed else self.noise_bounds))
        self.gp_ = _fit_gp(kernel, self.normalise_inputs(x), z - self.mean_log_ratio_,
                           self.optimize, self.n_restarts_optimizer, self.random_state)
        fitted = self.gp_.kernel_
        self.kernel_params_ = {
            'amplitude': float(fitted.k1.k1.constant_value),
            'length_scales': [float(v) for v in np.atleast_1d(fitted.k1.k2.length_scale)],
            'noise_level': float(fitted.k2.noise_level),
        }
        return self

    def predict_log_ratio(self, x_rad: Any,
                          include_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predict in ILR coordinates.

        Parameters
        ----------
        x_rad : array_like, shape (m, 6)
            Inputs ``[q_s, q_e]``, rad.
        include_noise : bool
            True: variance of a new IOC result (latent + white noise); False: variance of
            the latent map only.

        Returns
        -------
        mean : numpy.ndarray, shape (m, 4)
            Predictive mean of the ILR coordinates.
        var : numpy.ndarray, shape (m,)
            Predictive variance, the same for each of the four coordinates (shared kernel).
        """
        check_is_fitted(self, 'kernel_params_')
        x = check_inputs(x_rad)
        noise = self.kernel_params_['noise_level']
        if self.gp_ is None:
            mean = np.tile(self.mean_log_ratio_, (x.shape[0], 1))
            var = np.full(x.shape[0], self.kernel_params_['amplitude'])
        else:
            resid, std = self.gp_.predict(self.normalise_inputs(x), return_std=True)
            std = np.asarray(std)
            std = std[:, 0] if std.ndim == 2 else std
            mean = self.mean_log_ratio_ + np.reshape(resid, (x.shape[0], N_COSTS - 1))
            # sklearn's std includes the WhiteKernel term; remove it for the latent map.
            var = np.maximum(std ** 2 - noise, 0.0)
        return mean, var + noise if include_noise else var

    def to_dict(self) -> dict[str, Any]:
        """Return the fitted model as plain JSON-ready data (training data, kernel)."""
        return {
            'prior_weights': self.prior_weights_.tolist(),
            'inputs_rad': self.x_train_rad_.tolist(),
            'outputs': self.alpha_train_.tolist(),
            'kernel': dict(self.kernel_params_),
        }


class PersonGpr(_SimplexPredictionMixin, BaseEstimator):
    """A person's GPR: population mean plus a person GP on log-ratio residuals (Sec. 4.3.3).

    Parameters
    ----------
    population : WeightGpr
        Fitted population model; its input normalisation, weight floor and length scales
        are reused.
    kernel : dict or None
        ``{'offset_variance': c0, 'amplitude': c1, 'length_scales': [6],
        'noise_level': w}`` of ``c0 + c1 * RBF + w``. None: the prior values below and the
        population's length scales.
    optimize : bool or None
        Fit ``c0, c1, w`` by marginal likelihood (length scales stay the population's).
        None: only with at least ``min_points_to_optimize`` personal results.
    min_points_to_optimize : int
        See ``optimize``.
    prior_offset_variance, prior_amplitude, prior_noise_level : float
        Prior hyperparameters (log-ratio units squared). The defaults, 0.125 + 0.125 =
        0.25 = w, say "persons differ from the population about as much as one person's
        reaches scatter" (log-ratio std 0.5, weights a factor ~1.6 apart): one result moves
        the prediction halfway at its posture, a quarter of the way beyond the length
        scales.
    amplitude_bounds, noise_bounds : tuple of float
        Bounds of ``c0, c1`` and of ``w`` for the fit.
    n_restarts_optimizer, random_state : int
        Extra optimiser starts and their seed.
    """

    def __init__(self, population: WeightGpr, kernel: Mapping[str, Any] | None = None,
                 optimize: bool | None = None, min_points_to_optimize: int = 5,
                 prior_offset_variance: float = 0.125, prior_amplitude: float = 0.125,
                 prior_noise_level: float = 0.25,
                 amplitude_bounds: tuple[float, float] = (1e-4, 1e2),
                 noise_bounds: tuple[float, float] = (1e-5, 1e1),
                 n_restarts_optimizer: int = 1, random_state: int = 0) -> None:
        """Store the hyperparameters; nothing is computed before :meth:`fit`."""
        self.population = population
        self.kernel = kernel
        self.optimize = optimize
        self.min_points_to_optimize = min_points_to_optimize
        self.prior_offset_variance = prior_offset_variance
        self.prior_amplitude = prior_amplitude
        self.prior_noise_level = prior_noise_level
        self.amplitude_bounds = amplitude_bounds
        self.noise_bounds = noise_bounds
        self.n_restarts_optimizer = n_restarts_optimizer
        self.random_state = random_state

    def fit(self, x_rad: Any, alpha: Any) -> PersonGpr:
        """Fit the person GP to the person's IOC results.

        Parameters
        ----------
        x_rad : array_like, shape (n, 6)
            Inputs ``[q_s, q_e]``, rad; n may be 0 (the model is then the population).
        alpha : array_like, shape (n, 5)
            The person's IOC weight vectors on the simplex.

        Returns
        -------
        PersonGpr
            self, fitted.
        """
        x, a = _check_training_data(x_rad, alpha)
        pop = self.population
        check_is_fitted(pop, 'kernel_params_')
        self.x_train_rad_ = x
        self.alpha_train_ = a
        start = {
            'offset_variance': self.prior_offset_variance,
            'amplitude': self.prior_amplitude,
            'length_scales': list(pop.kernel_params_['length_scales']),
            'noise_level': self.prior_noise_level,
        }
        start.update(self.kernel or {})
        self.kernel_params_ = _check_kernel_params(start, _PERSON_KERNEL_KEYS)
        optimize = self.optimize
        if optimize is None:
            optimize = x.shape[0] >= self.min_points_to_optimize
        self.optimized_ = bool(optimize and x.shape[0] > 0)
        if x.shape[0] == 0:
            self.gp_ = None
            return self
        # Residuals w.r.t. the population mean; the person GP has prior mean zero, which is
        # what shrinks a person with few results towards the population.
        residual = (weights_to_log_ratio(a, pop.weight_floor)
                    - pop.predict_log_ratio(x)[0])
        amp_bounds = self.amplitude_bounds if optimize else 'fixed'
        kernel = (
            ConstantKernel(self.kernel_params_['offset_variance'], amp_bounds)
            + ConstantKernel(self.kernel_params_['amplitude'], amp_bounds)
            * RBF(np.array(self.kernel_params_['length_scales']), 'fixed')
            + WhiteKernel(self.kernel_params_['noise_level'],
                          self.noise_bounds if optimize else 'fixed'))
        self.gp_ = _fit_gp(kernel, pop.normalise_inputs(x), residual, optimize,
                           self.n_restarts_optimizer, self.random_state)
        fitted = self.gp_.kernel_
        self.kernel_params_ = {
            'offset_variance': float(fitted.k1.k1.constant_value),
            'amplitude': float(fitted.k1.k2.k1.constant_value),
            'length_scales': [float(v) for v in np.atleast_1d(fitted.k1.k2.k2.length_scale)],
            'noise_level': float(fitted.k2.noise_level),
        }
        return self

    def predict_log_ratio(self, x_rad: Any,
                          include_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predict in ILR coordinates: population mean + person residual.

        Parameters
        ----------
        x_rad : array_like, shape (m, 6)
            Inputs ``[q_s, q_e]``, rad.
        include_noise : bool
            True: variance of a new IOC result of this person; False: latent only.

        Returns
        -------
        mean : numpy.ndarray, shape (m, 4)
            Predictive mean of the ILR coordinates.
        var : numpy.ndarray, shape (m,)
            Population latent variance + person GP variance (their correlation through the
            residuals is neglected).
        """
        check_is_fitted(self, 'kernel_params_')
        x = check_inputs(x_rad)
        pop_mean, pop_var = self.population.predict_log_ratio(x, include_noise=False)
        params = self.kernel_params_
        noise = params['noise_level']
        if self.gp_ is None:
            resid = np.zeros_like(pop_mean)
            var = np.full(x.shape[0], params['offset_variance'] + params['amplitude'])
        else:
            resid, std = self.gp_.predict(self.population.normalise_inputs(x),
                                          return_std=True)
            std = np.asarray(std)
            std = std[:, 0] if std.ndim == 2 else std
            resid = np.reshape(resid, pop_mean.shape)
            var = np.maximum(std ** 2 - noise, 0.0)
        var = pop_var + var
        return pop_mean + resid, var + noise if include_noise else var


_POPULATION_KERNEL_KEYS = ('amplitude', 'length_scales', 'noise_level')
_PERSON_KERNEL_KEYS = ('offset_variance', 'amplitude', 'length_scales', 'noise_level')


def _check_kernel_params(params: Mapping[str, Any], keys: tuple[str, ...],
                         where: str = 'kernel') -> dict[str, Any]:
    """Validate kernel hyperparameters: exactly ``keys``, positive finite numbers."""
    if not isinstance(params, Mapping):
        raise PersonModelError(f'expected {where} to be an object, got {type(params).__name__}')
    if set(params) != set(keys):
        raise PersonModelError(f'expected {where} keys {sorted(keys)}, got {sorted(params)}')
    out: dict[str, Any] = {}
    for key in keys:
        if key == 'length_scales':
            values = _number_list(params[key], f'{where}.{key}', N_INPUTS)
            out[key] = values
        else:
            out[key] = _number(params[key], f'{where}.{key}')
            values = [out[key]]
        if min(values) <= 0.0:
            raise PersonModelError(f'expected {where}.{key} > 0, got {params[key]}')
    return out


def _number(value: Any, where: str) -> float:
    """Return ``value`` as float if it is a finite JSON number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise PersonModelError(f'expected {where} to be a number, got {type(value).__name__}')
    if not math.isfinite(value):
        raise PersonModelError(f'expected {where} to be finite, got {value}')
    return float(value)


def _number_list(value: Any, where: str, length: int) -> list[float]:
    """Return ``value`` as a list of ``length`` finite floats."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        got = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
        raise PersonModelError(f'expected {where} to be a list of {length} numbers, got {got}')
    return [_number(v, f'{where}[{i}]') for i, v in enumerate(value)]


def _matrix(value: Any, where: str, n_cols: int) -> np.ndarray:
    """Return ``value`` (list of rows of ``n_cols`` finite numbers) as an (n, n_cols) array."""
    if not isinstance(value, list):
        raise PersonModelError(f'expected {where} to be a list of rows, got '
                               f'{type(value).__name__}')
    if len(value) > MAX_TRAINING_POINTS:
        raise PersonModelError(
            f'expected at most {MAX_TRAINING_POINTS} training points in {where}, got '
            f'{len(value)}')
    rows = [_number_list(row, f'{where}[{i}]', n_cols) for i, row in enumerate(value)]
    return np.array(rows, dtype=float).reshape(len(rows), n_cols)


_JSON_TYPE_NAMES = {bool: 'boolean', int: 'integer', float: 'number', str: 'string',
                    list: 'array', dict: 'object', type(None): 'null'}


def _json_type_name(kind: type | tuple[type, ...]) -> str:
    """Name a Python type (or tuple of them) by its JSON type."""
    if isinstance(kind, tuple):
        return 'number' if float in kind else ' or '.join(map(_json_type_name, kind))
    return _JSON_TYPE_NAMES.get(kind, kind.__name__)


def _require(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...],
             where: str) -> Any:
    """Return ``data[key]``, checking that it exists and has the expected JSON type."""
    path = f'{where}{key}'
    if key not in data:
        raise PersonModelError(f'expected key {path!r}, it is missing')
    value = data[key]
    # bool is an int in Python but not a number in a JSON message.
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise PersonModelError(
            f'expected {path!r} of type {_json_type_name(kind)}, got '
            f'{_json_type_name(type(value))}')
    return value


def check_person_model_dict(data: Any) -> dict[str, Any]:
    """Validate a decoded ``person_model/1`` message; return the normalised content.

    Checks the schema string, required keys and their types, finite numbers, consistent
    shapes, outputs on the simplex and the training-set size limit.

    Parameters
    ----------
    data : Any
        The decoded JSON.

    Returns
    -------
    dict
        ``person_id`` (str), ``version`` (int), ``stamp`` (float), ``upper_arm_m``,
        ``forearm_m`` (float), ``inputs_rad`` (n, 6), ``outputs`` (n, 5), ``kernel``,
        ``weight_floor``, ``input_offset_rad`` (6,), ``input_scale_rad`` (6,) and
        ``population`` (``prior_weights`` (5,), ``inputs_rad``, ``outputs``, ``kernel``).

    Raises
    ------
    PersonModelError
        Stating what was expected and what was found.
    """
    if not isinstance(data, Mapping):
        raise PersonModelError(f'expected a JSON object, got {type(data).__name__}')
    schema = data.get('schema')
    if schema != SCHEMA:
        if isinstance(schema, str) and schema.startswith('person_model/'):
            raise PersonModelError(
                f'unsupported schema version {schema!r}: this code reads {SCHEMA!r} only')
        raise PersonModelError(f'expected schema {SCHEMA!r}, got {schema!r}')
    person_id = _require(data, 'person_id', str, '')
    if not _PERSON_ID_PATTERN.match(person_id):
        raise PersonModelError(
            f'expected person_id of 1-64 characters [A-Za-z0-9_.-] not starting with a '
            f'dot or dash, got {person_id!r}')
    version = _require(data, 'version', int, '')
    if version < 0:
        raise PersonModelError(f'expected version >= 0, got {version}')
    out: dict[str, Any] = {'person_id': person_id, 'version': version,
                           'stamp': _number(_require(data, 'stamp', (int, float), ''),
                                            'stamp')}
    arm = _require(data, 'arm', dict, '')
    for key in ('upper_arm_m', 'forearm_m'):
        value = _number(_require(arm, key, (int, float), 'arm.'), f'arm.{key}')
        if not 0.0 < value < 2.0:
            raise PersonModelError(f'expected arm.{key} in (0, 2) m, got {value}')
        out[key] = value
    gpr = _require(data, 'gpr', dict, '')
    names = _require(gpr, 'cost_names', list, 'gpr.')
    if tuple(names) != COST_NAMES:
        raise PersonModelError(f'expected gpr.cost_names {list(COST_NAMES)}, got {names}')
    out['weight_floor'] = _number(_require(gpr, 'weight_floor', (int, float), 'gpr.'),
                                  'gpr.weight_floor')
    if not 0.0 < out['weight_floor'] < 1.0 / N_COSTS:
        raise PersonModelError(
            f'expected gpr.weight_floor in (0, {1.0 / N_COSTS}), got {out["weight_floor"]}')
    for key in ('input_offset_rad', 'input_scale_rad'):
        out[key] = np.array(_number_list(_require(gpr, key, list, 'gpr.'), f'gpr.{key}',
                                         N_INPUTS))
    if np.any(out['input_scale_rad'] <= 0.0):
        raise PersonModelError(f'expected gpr.input_scale_rad > 0, got '
                               f'{out["input_scale_rad"].tolist()}')
    out['inputs_rad'], out['outputs'] = _check_data_block(gpr, 'gpr.')
    out['kernel'] = _check_kernel_params(_require(gpr, 'kernel', dict, 'gpr.'),
                                         _PERSON_KERNEL_KEYS, 'gpr.kernel')
    pop = _require(gpr, 'population', dict, 'gpr.')
    prior = _number_list(_require(pop, 'prior_weights', list, 'gpr.population.'),
                         'gpr.population.prior_weights', N_COSTS)
    pop_x, pop_a = _check_data_block(pop, 'gpr.population.')
    out['population'] = {
        'prior_weights': _check_simplex(np.array([prior]), 'gpr.population.prior_weights')[0],
        'inputs_rad': pop_x, 'outputs': pop_a,
        'kernel': _check_kernel_params(_require(pop, 'kernel', dict, 'gpr.population.'),
                                       _POPULATION_KERNEL_KEYS, 'gpr.population.kernel'),
    }
    return out


def _check_simplex(a: np.ndarray, where: str) -> np.ndarray:
    """Check rows of ``a`` are on the simplex, naming ``where`` in the error."""
    try:
        return check_weights(a)
    except PersonModelError as exc:
        raise PersonModelError(f'{where}: {exc}') from exc


def _check_data_block(block: Mapping[str, Any], where: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``inputs_rad`` (n, 6) and ``outputs`` (n, 5, on the simplex) of a block."""
    x = _matrix(_require(block, 'inputs_rad', list, where), f'{where}inputs_rad', N_INPUTS)
    a = _matrix(_require(block, 'outputs', list, where), f'{where}outputs', N_COSTS)
    if x.shape[0] != a.shape[0]:
        raise PersonModelError(
            f'expected as many {where}inputs_rad as {where}outputs rows, got {x.shape[0]} '
            f'and {a.shape[0]}')
    return x, _check_simplex(a, f'{where}outputs')


class PersonModel:
    """A person's weight model and its stored record (schema ``person_model/1``).

    Immutable by convention: :meth:`update` returns a new model with version + 1 and
    leaves this one untouched, so a predictor may keep using a model while the IOC worker
    builds its successor.

    Parameters
    ----------
    person_id : str
        1-64 characters ``[A-Za-z0-9_.-]``, not starting with a dot or dash (it names the
        stored file).
    version : int
        Monotonic per person; 0 is the model without personal data.
    gpr : PersonGpr
        Fitted person GPR (it holds the population model and the personal data).
    upper_arm_m, forearm_m : float
        Arm segment lengths, m.
    stamp : float
        Time of the last update, s.
    """

    def __init__(self, person_id: str, version: int, gpr: PersonGpr, upper_arm_m: float,
                 forearm_m: float, stamp: float) -> None:
        """Store the fields (see the class docstring)."""
        self.person_id = person_id
        self.version = version
        self.gpr = gpr
        self.upper_arm_m = upper_arm_m
        self.forearm_m = forearm_m
        self.stamp = stamp

    @classmethod
    def new(cls, person_id: str, population: WeightGpr, upper_arm_m: float,
            forearm_m: float, stamp: float = 0.0) -> PersonModel:
        """Start a person at version 0 with no personal data (predicts the population)."""
        gpr = PersonGpr(population).fit(np.empty((0, N_INPUTS)), np.empty((0, N_COSTS)))
        model = cls(person_id, 0, gpr, float(upper_arm_m), float(forearm_m), float(stamp))
        check_person_model_dict(model.to_dict())
        return model

    @property
    def population(self) -> WeightGpr:
        """The fitted population model this person's model builds on."""
        return self.gpr.population

    @property
    def inputs_rad(self) -> np.ndarray:
        """Personal training inputs ``[q_s, q_e]``, shape (n, 6), rad."""
        return self.gpr.x_train_rad_

    @property
    def outputs(self) -> np.ndarray:
        """Personal IOC weight vectors, shape (n, 5), on the simplex."""
        return self.gpr.alpha_train_

    def predict(self, q_start_rad: Any, q_end_rad: Any, return_cov: bool = False):
        """Predict alpha* for start/end postures (eq. 9); see :meth:`PersonGpr.predict`.

        Parameters
        ----------
        q_start_rad, q_end_rad : array_like, shape (3,) or (m, 3)
            Start and end joint angles, rad.
        return_cov : bool
            Also return the (m, 5, 5) delta-method covariance on the simplex.

        Returns
        -------
        numpy.ndarray, shape (m, 5), and with ``return_cov`` shape (m, 5, 5)
            Mean weights (rows on the simplex) and covariance.
        """
        return self.gpr.predict(posture_inputs(q_start_rad, q_end_rad), return_cov)

    def update(self, q_start_rad: Any, q_end_rad: Any, alpha: Any,
               stamp: float) -> PersonModel:
        """Add one IOC result and refit the person GP (Sec. 4.3.3).

        Parameters
        ----------
        q_start_rad, q_end_rad : array_like, shape (3,)
            Start and end postures of the reach, rad.
        alpha : array_like, shape (5,)
            Its IOC weight vector on the simplex.
        stamp : float
            Time of the update, s.

        Returns
        -------
        PersonModel
            A new model with version + 1; this one is unchanged.
        """
        x_new = posture_inputs(q_start_rad, q_end_rad)
        a_new = check_weights(np.atleast_2d(np.asarray(alpha, dtype=float)))
        if x_new.shape[0] != 1 or a_new.shape[0] != 1:
            raise PersonModelError(
                f'expected one IOC result (3,), (3,), (5,), got {x_new.shape[0]} postures '
                f'and {a_new.shape[0]} weight vectors')
        old = self.gpr
        # optimize=None: the usual rule (fit from min_points_to_optimize results on), also
        # for a loaded model whose stored kernel was held fixed when it was rebuilt.
        gpr = PersonGpr(
            old.population, optimize=None,
            min_points_to_optimize=old.min_points_to_optimize,
            prior_offset_variance=old.prior_offset_variance,
            prior_amplitude=old.prior_amplitude, prior_noise_level=old.prior_noise_level,
            amplitude_bounds=old.amplitude_bounds, noise_bounds=old.noise_bounds,
            n_restarts_optimizer=old.n_restarts_optimizer, random_state=old.random_state,
        ).fit(np.vstack([self.inputs_rad, x_new]), np.vstack([self.outputs, a_new]))
        return PersonModel(self.person_id, self.version + 1, gpr, self.upper_arm_m,
                           self.forearm_m, _number(stamp, 'stamp'))

    def to_dict(self) -> dict[str, Any]:
        """Return the ``person_model/1`` message as plain data."""
        pop = self.gpr.population
        return {
            'schema': SCHEMA,
            'person_id': self.person_id,
            'version': int(self.version),
            'stamp': float(self.stamp),
            'arm': {'upper_arm_m': float(self.upper_arm_m), 'forearm_m': float(self.forearm_m)},
            'gpr': {
                'cost_names': list(COST_NAMES),
                'weight_floor': float(pop.weight_floor),
                'input_offset_rad': pop.input_offset_.tolist(),
                'input_scale_rad': pop.input_scale_.tolist(),
                'inputs_rad': self.inputs_rad.tolist(),
                'outputs': self.outputs.tolist(),
                'kernel': dict(self.gpr.kernel_params_),
                'population': pop.to_dict(),
            },
        }

    def to_json(self) -> str:
        """Serialise to JSON text (float repr round-trips exactly)."""
        return json.dumps(self.to_dict(), allow_nan=False, separators=(',', ':'))

    @classmethod
    def from_dict(cls, data: Any) -> PersonModel:
        """Rebuild a model from a ``person_model/1`` message, without re-optimising.

        Both GPs are refitted with the stored hyperparameters held fixed, which reproduces
        the stored predictor exactly.
        """
        content = check_person_model_dict(data)
        pop_data = content['population']
        population = WeightGpr(
            kernel=pop_data['kernel'], optimize=False, prior_weights=pop_data['prior_weights'],
            weight_floor=content['weight_floor'],
            input_offset_rad=content['input_offset_rad'],
            input_scale_rad=content['input_scale_rad'],
        ).fit(pop_data['inputs_rad'], pop_data['outputs'])
        gpr = PersonGpr(population, kernel=content['kernel'], optimize=False).fit(
            content['inputs_rad'], content['outputs'])
        return cls(content['person_id'], content['version'], gpr, content['upper_arm_m'],
                   content['forearm_m'], content['stamp'])

    @classmethod
    def from_json(cls, text: str | bytes) -> PersonModel:
        """Parse and validate JSON text (at most :data:`MAX_JSON_BYTES`), then rebuild."""
        size = len(text.encode('utf-8') if isinstance(text, str) else text)
        if size > MAX_JSON_BYTES:
            raise PersonModelError(
                f'expected a person_model JSON of at most {MAX_JSON_BYTES} bytes, got {size}')
        try:
            data = json.loads(text, parse_constant=_reject_constant)
        except json.JSONDecodeError as exc:
            raise PersonModelError(f'expected valid JSON, got: {exc}') from exc
        return cls.from_dict(data)


def _reject_constant(name: str) -> None:
    """Refuse the non-standard JSON constants NaN and Infinity."""
    raise PersonModelError(f'expected finite numbers, got {name}')


def _stored_version(path: Path) -> int | None:
    """Return the version stored in ``path``, or None if it is missing or unreadable."""
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            return None
        data = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    version = data.get('version') if isinstance(data, dict) else None
    return version if isinstance(version, int) and not isinstance(version, bool) else None


def save_person_model(directory: str | os.PathLike, model: PersonModel) -> bool:
    """Write ``<directory>/<person_id>.json`` atomically unless it holds a newer version.

    A lock file per person (``.<person_id>.lock``) makes compare-and-replace atomic across
    processes. A corrupt existing file is replaced.

    Parameters
    ----------
    directory : path-like
        Model store folder (created if missing).
    model : PersonModel
        Model to store.

    Returns
    -------
    bool
        True if written; False if the stored version is the same or newer (kept).
    """
    text = model.to_json()
    check_person_model_dict(json.loads(text))
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f'{model.person_id}.json'
    with open(folder / f'.{model.person_id}.lock', 'a', encoding='utf-8') as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        stored = _stored_version(path)
        if stored is not None and stored >= model.version:
            return False
        atomic_write_text(path, text)
    return True


def load_person_models(
        directory: str | os.PathLike) -> tuple[dict[str, PersonModel], dict[str, str]]:
    """Load every ``*.json`` person model of a folder, skipping bad files.

    Parameters
    ----------
    directory : path-like
        Model store folder; a missing folder holds no models.

    Returns
    -------
    models : dict of str to PersonModel
        By person id.
    problems : dict of str to str
        File name -> why it was skipped (unreadable, invalid, or its person_id does not
        match the file name).
    """
    folder = Path(directory)
    models: dict[str, PersonModel] = {}
    problems: dict[str, str] = {}
    if not folder.is_dir():
        return models, problems
    for path in sorted(folder.glob('*.json')):
        try:
            if path.stat().st_size > MAX_JSON_BYTES:
                raise PersonModelError(
                    f'expected at most {MAX_JSON_BYTES} bytes, got {path.stat().st_size}')
            model = PersonModel.from_json(path.read_bytes())
            if model.person_id != path.stem:
                raise PersonModelError(
                    f'expected person_id {path.stem!r} (the file name), got '
                    f'{model.person_id!r}')
        except (OSError, UnicodeDecodeError, PersonModelError, GprFitError) as exc:
            problems[path.name] = str(exc)
            continue
        models[model.person_id] = model
    return models, problems
