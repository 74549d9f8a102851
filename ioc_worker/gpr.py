"""GPR from start and end postures to cost weights: alpha* = GPR(q_s, q_e) (paper eq. 9).

The IOC gives, per observed reach, weights alpha* over the five basic costs of eq. 4 (order
:data:`COST_NAMES`, non-negative, summing to one). :class:`WeightGpr` (population) and
:class:`PersonGpr` (one person, Sec. 4.3.3) map ``(q_s, q_e)`` (arm model joints, rad) to
such weights, with mean and variance.

Coordinates: the weights are modelled in isometric log-ratio (ILR) coordinates of the
5-part simplex, ``z = V^T log(alpha)`` with ``V`` (5, 4) an orthonormal (Helmert) basis of
the sum-zero subspace, and mapped back by ``alpha = softmax(V z)``, so every prediction is
a valid weight vector. Weights are floored at ``weight_floor`` and renormalised before the
log, because the IOC may return exact zeros. The basis is isometric and the four
coordinates share one kernel, so no reference cost is singled out. The spread on the
simplex is given by the delta method (:meth:`predict`) or by samples (:meth:`sample`).

Kernel: ``k = c * RBF(x, x'; l_1..l_6) + w * delta(x, x')`` on inputs normalised by fixed
physical joint ranges (:data:`INPUT_OFFSET_RAD`, :data:`INPUT_SCALE_RAD`), not by the
training data, so one point is normalised as a thousand are; the marginal-likelihood fit is
bounded so that one to three points stay sane.

:class:`WeightGpr` has a constant mean (its data's mean log-ratio); without data it
predicts :data:`PAPER_START_WEIGHTS`, the paper's IOC start (Sec. 3.2.3). :class:`PersonGpr`
adds to the population prediction a person GP on the log-ratio residuals with prior mean
zero and kernel ``c0 + c1 * RBF(l_pop) + w`` (person-wide offset, posture-dependent
deviation, per-reach IOC scatter): few results shrink towards the population, many follow
the person. Below ``min_points_to_optimize`` results ``c0, c1, w`` keep their prior values
(the marginal likelihood cannot separate offset from scatter with one or two points).
"""

from __future__ import annotations

from typing import Any, Mapping
import warnings

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, RBF, WhiteKernel
from sklearn.utils.validation import check_is_fitted

from ioc_worker.errors import GprFitError, PersonModelError
from reach_common.json_checks import finite_number, finite_vector

COST_NAMES = ('hand_jerk', 'joint_jerk', 'torque_change', 'geodesic', 'energy')
N_COSTS = len(COST_NAMES)
N_INPUTS = 6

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
SIMPLEX_TOLERANCE = 1e-6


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


def _fit_gp(kernel, params: Mapping[str, str], x_norm: np.ndarray, y: np.ndarray,
            optimize: bool, n_restarts: int,
            random_state: int) -> tuple[GaussianProcessRegressor, dict[str, Any]]:
    """Fit one sklearn GP, quietly at hyperparameter bounds, with a hint on failure.

    ``params`` maps each kernel key to its sklearn parameter path in ``kernel``; the fitted
    values of these paths are returned as kernel hyperparameters.
    """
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
    fitted = gp.kernel_.get_params()
    return gp, {key: ([float(v) for v in np.atleast_1d(fitted[path])]
                      if key == 'length_scales' else float(fitted[path]))
                for key, path in params.items()}


class _SimplexPredictionMixin:
    """Predictions of both GPRs; each supplies ``_log_ratio_base`` (its prior and inputs)."""

    def predict_log_ratio(self, x_rad: Any,
                          include_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predict in ILR coordinates.

        Parameters
        ----------
        x_rad : array_like, shape (m, 6)
            Inputs ``[q_s, q_e]``, rad.
        include_noise : bool
            True: variance of a new IOC result (latent + white noise); False: latent only.

        Returns
        -------
        mean : numpy.ndarray, shape (m, 4)
            Predictive mean of the ILR coordinates.
        var : numpy.ndarray, shape (m,)
            Predictive variance, the same for the four coordinates (shared kernel); a
            person's adds the population's latent variance (their correlation through the
            residuals is neglected).
        """
        check_is_fitted(self, 'kernel_params_')
        x = check_inputs(x_rad)
        mean, base_var, prior_var, x_norm = self._log_ratio_base(x)
        noise = self.kernel_params_['noise_level']
        if self.gp_ is None:
            var = np.full(x.shape[0], prior_var)
        else:
            resid, std = self.gp_.predict(x_norm, return_std=True)
            std = np.asarray(std)
            std = std[:, 0] if std.ndim == 2 else std
            mean = mean + np.reshape(resid, mean.shape)
            # sklearn's std includes the WhiteKernel term; remove it for the latent map.
            var = np.maximum(std ** 2 - noise, 0.0)
        var = base_var + var
        return mean, var + noise if include_noise else var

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
        """Fit the GPR to IOC results; return self.

        Parameters
        ----------
        x_rad : array_like, shape (n, 6)
            Inputs ``[q_s, q_e]``, rad; n may be 0 (the model is then the prior).
        alpha : array_like, shape (n, 5)
            IOC weight vectors on the simplex.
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
        self.kernel_params_ = check_kernel_params(start, POPULATION_KERNEL_KEYS)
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
        self.gp_, self.kernel_params_ = _fit_gp(
            kernel, {'amplitude': 'k1__k1__constant_value', 'length_scales':
                     'k1__k2__length_scale', 'noise_level': 'k2__noise_level'},
            self.normalise_inputs(x), z - self.mean_log_ratio_, self.optimize,
            self.n_restarts_optimizer, self.random_state)
        return self

    def _log_ratio_base(self, x: np.ndarray) -> tuple[np.ndarray, Any, float, np.ndarray]:
        """Return the constant mean (m, 4), no base variance, the prior variance, x_norm."""
        mean = np.tile(self.mean_log_ratio_, (x.shape[0], 1))
        return mean, 0.0, self.kernel_params_['amplitude'], self.normalise_inputs(x)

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
        """Fit the person GP to the person's IOC results; return self.

        Parameters
        ----------
        x_rad : array_like, shape (n, 6)
            Inputs ``[q_s, q_e]``, rad; n may be 0 (the model is then the population).
        alpha : array_like, shape (n, 5)
            The person's IOC weight vectors on the simplex.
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
        self.kernel_params_ = check_kernel_params(start, PERSON_KERNEL_KEYS)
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
        self.gp_, self.kernel_params_ = _fit_gp(
            kernel, {'offset_variance': 'k1__k1__constant_value',
                     'amplitude': 'k1__k2__k1__constant_value',
                     'length_scales': 'k1__k2__k2__length_scale',
                     'noise_level': 'k2__noise_level'},
            pop.normalise_inputs(x), residual, optimize, self.n_restarts_optimizer,
            self.random_state)
        return self

    def _log_ratio_base(self, x: np.ndarray) -> tuple[np.ndarray, Any, float, np.ndarray]:
        """Return the population's latent mean (m, 4) and variance (m,), c0 + c1, x_norm."""
        pop_mean, pop_var = self.population.predict_log_ratio(x, include_noise=False)
        params = self.kernel_params_
        return (pop_mean, pop_var, params['offset_variance'] + params['amplitude'],
                self.population.normalise_inputs(x))


POPULATION_KERNEL_KEYS = ('amplitude', 'length_scales', 'noise_level')
PERSON_KERNEL_KEYS = ('offset_variance', 'amplitude', 'length_scales', 'noise_level')


def check_kernel_params(params: Mapping[str, Any], keys: tuple[str, ...],
                        where: str = 'kernel') -> dict[str, Any]:
    """Validate kernel hyperparameters: exactly ``keys``, positive finite numbers.

    ``length_scales`` is a list of :data:`N_INPUTS` numbers, every other key one number.
    """
    if not isinstance(params, Mapping):
        raise PersonModelError(f'expected {where} to be an object, got {type(params).__name__}')
    if set(params) != set(keys):
        raise PersonModelError(f'expected {where} keys {sorted(keys)}, got {sorted(params)}')
    out: dict[str, Any] = {}
    for key in keys:
        name = f'{where}.{key}'
        if key == 'length_scales':
            values = finite_vector(params[key], name, N_INPUTS, PersonModelError).tolist()
            out[key] = values
        else:
            out[key] = finite_number(params[key], name, PersonModelError)
            values = [out[key]]
        if min(values) <= 0.0:
            raise PersonModelError(f'expected {name} > 0, got {params[key]}')
    return out
