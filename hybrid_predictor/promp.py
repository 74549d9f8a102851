"""Probabilistic movement primitives over a phase variable (paper Sec. 4.1, eq. 10-12).

A trajectory of ``D`` coordinates (e.g. 6 = elbow xyz + wrist xyz, or 9 with the
shoulder) is ``y(z) = Psi(z)^T w + eps``, with ``z in [0, 1]`` the phase (time since the
movement onset over the movement duration), normalised Gaussian basis functions ``phi(z)``
(``K`` of them) and one weight block of length ``K`` per coordinate. The weights
``w in R^(D*K)`` are Gaussian, ``p(w) = N(mu_w, Sigma_w)`` (eq. 11), with the FULL
cross-covariance between coordinates.

Weight layout: coordinate-major, ``w[d*K + k]`` is basis ``k`` of coordinate ``d`` (as in
movement_primitives). Trajectories are returned as ``(n_steps, D)`` arrays; the full joint
covariance of a roll-out is ordered time-major, index ``t*D + d``.

Learning from few demonstrations (Sec. 4.3): the pair ``(mu_w, Sigma_w)`` gets a conjugate
normal-inverse-Wishart prior ``NIW(mu_0, kappa_0, Psi_0, nu_0)``. Its hyperparameters are
set through quantities a user can judge:

- ``prior_std_m``: the prior standard deviation of every coordinate at every phase; the
  prior weight covariance ``Sigma_0`` is ``prior_std_m**2`` times a squared-exponential
  correlation over the basis centres (length ``prior_length_scale`` in phase units, plus a
  small nugget), block-diagonal over coordinates (the data bring the cross-covariance);
- ``prior_strength`` ``= nu_0 - d - 1 > 0``: how many demonstrations the prior covariance
  is worth, ``Psi_0 = prior_strength * Sigma_0`` so that ``E[Sigma_w] = Sigma_0`` a priori;
- ``kappa_0``: how many demonstrations the prior mean is worth;
- ``mu_0``: the weights of a seed trajectory (``ProMP.from_seed``, Sec. 4.3.1: the
  composite-model solution), or, without a seed, the mean of the demonstrations (then
  ``kappa_0`` has no effect on the mean);
- ``end_std_m`` (optional): the seed's end point is known to within this std (the known
  target of the wrist): ``Sigma_0`` is conditioned on the end of those coordinates.

The weight distribution is the posterior mean of ``(mu_w, Sigma_w)``::

    mu_w    = (kappa_0 mu_0 + n w_bar) / (kappa_0 + n)
    Sigma_w = (Psi_0 + S + kappa_0 n / (kappa_0 + n) (w_bar - mu_0)(...)^T)
              / (prior_strength + n)

which is positive definite for every n >= 0 because ``Sigma_0`` is. The duration ``T`` of
the movement gets the analogous normal-inverse-gamma treatment (prior mean = seed duration
or the demonstrations' mean, prior sd ``duration_prior_std_s``, same pseudo-counts).

A demonstration becomes weights by ridge regression on the basis at phases
``(t - t_0) / (t_end - t_0)``. The data storage of Sec. 4.3.2 is the list of demonstration
weights and durations (sufficient for the posterior with a fixed basis); ``update`` returns
a NEW ProMP with one more demonstration, so a caller can compare successive posteriors
(KL divergence, Fig. 10E). Conditioning on an observed prefix also returns a new ProMP.

Only positions are modelled: eq. (10) stacks velocities too, but the observations here are
positions and velocities follow from the same weights.

Defaults and why: K = 10 basis functions with width = centre spacing (a ~1 s reach is
smooth), observation noise 5 mm, ``prior_std_m`` 5 cm for a ProMP learned from
demonstrations only and 3 cm around a seed (the predictor node's: targets compared by
their prefix evidence need equally wide priors), ``prior_length_scale`` 0.25, ``kappa_0``
0.1 (the seed's mean is worth a tenth of a demonstration, the node's) and
``prior_strength`` 1, duration prior sd 0.15 s.

Frame: the ProMP does not care; it models whatever coordinates it is given. The product
feeds world-frame positions (REP-103: x forward, y left, z up, metres); a seed from the
composite model must first be brought into the same frame (the arm-model frame has its
origin at the shoulder, Sec. 3.2.3).
"""

from __future__ import annotations

from collections.abc import Sequence
import copy
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve, LinAlgError
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs

from hybrid_predictor.errors import ProMPError, ProMPNotFittedError, ProMPNumericalError

# Schema tags of the JSON-serialisable states.
PROMP_SCHEMA = 'promp/1'
CONVERGENCE_SCHEMA = 'promp_convergence/1'

# Relative nugget added to the squared-exponential prior correlation: the SE matrix over
# closely spaced centres is numerically singular; 1e-2 keeps its condition number near 1e3
# (independent per-weight std of 0.1 * prior_std_m, invisible in the roll-outs).
_PRIOR_NUGGET = 1e-2

# Default number of samples of the mean trajectory handed to the IOC (Sec. 4.3.3).
_DEFAULT_N_STEPS = 100


def check_phases(phases: ArrayLike, name: str = 'phases') -> NDArray[np.float64]:
    """Validate phases: a finite 1-D array.

    Parameters
    ----------
    phases : array_like, shape (n,)
        Phase values; values outside [0, 1] are clipped to it by the basis.
    name : str
        Argument name for the error message.

    Returns
    -------
    numpy.ndarray, shape (n,)
        The phases as float64.

    Raises
    ------
    ProMPError
        Not 1-D or not finite.

    """
    values = np.asarray(phases, dtype=np.float64)
    if values.ndim == 0:
        values = values.reshape(1)
    if values.ndim != 1:
        msg = f'{name}: expected a 1-D array of phases, got shape {values.shape}'
        raise ProMPError(msg)
    if not np.all(np.isfinite(values)):
        msg = f'{name}: expected finite phases, got {values[~np.isfinite(values)][:3]}'
        raise ProMPError(msg)
    return values


def check_positions(positions_m: ArrayLike, n_rows: int | None, n_cols: int,
                    name: str = 'positions_m') -> NDArray[np.float64]:
    """Validate a finite ``(n_rows, n_cols)`` array of positions.

    Parameters
    ----------
    positions_m : array_like, shape (n_rows, n_cols)
        Positions in m.
    n_rows : int or None
        Expected number of rows; None accepts any positive number.
    n_cols : int
        Expected number of columns (coordinates).
    name : str
        Argument name for the error message.

    Returns
    -------
    numpy.ndarray, shape (n_rows, n_cols)
        The positions as float64.

    Raises
    ------
    ProMPError
        Wrong shape or non-finite values.

    """
    values = np.asarray(positions_m, dtype=np.float64)
    expected = f'({n_rows if n_rows is not None else "n"}, {n_cols})'
    if values.ndim != 2 or values.shape[1] != n_cols or values.shape[0] < 1 or (
            n_rows is not None and values.shape[0] != n_rows):
        msg = f'{name}: expected shape {expected}, got {values.shape}'
        raise ProMPError(msg)
    if not np.all(np.isfinite(values)):
        msg = f'{name}: expected finite positions, got NaN or Inf'
        raise ProMPError(msg)
    return values


def basis_centres(n_basis: int) -> NDArray[np.float64]:
    """Return the centres of ``n_basis`` basis functions, evenly spaced over [0, 1], (K,)."""
    return np.linspace(0.0, 1.0, n_basis)


def default_width(n_basis: int) -> float:
    """Return the default basis width (std in phase units): the spacing of the centres."""
    return 1.0 / (n_basis - 1)


def normalized_basis(phases: ArrayLike, n_basis: int, width: float) -> NDArray[np.float64]:
    """Evaluate normalised Gaussian basis functions ``phi(z)`` (eq. 10).

    Parameters
    ----------
    phases : array_like, shape (n,)
        Phases z; clipped to [0, 1] (before the onset the arm is at the start, after the
        end at the target).
    n_basis : int
        Number of basis functions K, centres evenly spaced over [0, 1].
    width : float
        Standard deviation of each Gaussian, in phase units (>= 1/20 of the centre
        spacing, so that the nearest activation never underflows).

    Returns
    -------
    numpy.ndarray, shape (n, K)
        Rows sum to one.

    """
    z = check_phases(phases)
    if not (isinstance(n_basis, (int, np.integer)) and n_basis >= 2):
        msg = f'n_basis: expected an integer >= 2, got {n_basis!r}'
        raise ProMPError(msg)
    check_width(width, n_basis)
    return _basis_unchecked(z, basis_centres(n_basis), 1.0 / width)


def check_width(width: float, n_basis: int) -> None:
    """Check a basis width: finite and at least 1/20 of the centre spacing.

    Raises
    ------
    ProMPError
        Otherwise (narrower Gaussians would underflow between centres).

    """
    minimum = default_width(n_basis) / 20.0
    if not (isinstance(width, (int, float, np.floating)) and math.isfinite(width)
            and width >= minimum):
        msg = (f'width: expected a finite basis width >= {minimum:.4g} (1/20 of the centre '
               f'spacing), got {width!r}')
        raise ProMPError(msg)


def _basis_unchecked(z: NDArray[np.float64], centres: NDArray[np.float64],
                     inv_width: float) -> NDArray[np.float64]:
    # The hot path of online prediction: as few numpy calls as possible. With width >=
    # spacing / 20 the nearest centre's exponent is >= -50, so no max-shift is needed.
    # minimum(maximum()) is np.clip without its dispatch overhead (same values).
    activations = np.subtract.outer(np.minimum(np.maximum(z, 0.0), 1.0), centres)
    activations *= activations
    activations *= -0.5 * inv_width * inv_width
    np.exp(activations, out=activations)
    activations /= activations.sum(axis=1, keepdims=True)
    return activations


def group_blocks(full: NDArray[np.float64], group_size: int) -> NDArray[np.float64]:
    """Cut per-step D x D covariances into the blocks of each point.

    Parameters
    ----------
    full : numpy.ndarray, shape (n, D, D)
    group_size : int
        Coordinates per point (3 for xyz), a divisor of D.

    Returns
    -------
    numpy.ndarray, shape (n, D // group_size, group_size, group_size)

    """
    n_groups = full.shape[1] // group_size
    out = np.empty((full.shape[0], n_groups, group_size, group_size))
    for j in range(n_groups):
        s = slice(j * group_size, (j + 1) * group_size)
        out[:, j] = full[:, s, s]
    return out


def _cholesky(matrix: NDArray[np.float64], what: str) -> tuple[NDArray[np.float64], bool]:
    try:
        return cho_factor(matrix, lower=True, check_finite=False)
    except LinAlgError as err:
        msg = (f'{what}: expected a positive-definite matrix, Cholesky failed ({err}); '
               f'increase noise_std_m or prior_std_m, or check the observations')
        raise ProMPNumericalError(msg) from err


def cholesky_lower(matrix: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    """Lower Cholesky factor of a symmetric positive-definite matrix (LAPACK ``potrf``).

    The same factorisation as ``scipy.linalg.cho_factor`` without its wrapper overhead
    (about 15 us per call here, a tenth of the per-sample budget); the upper triangle of the
    result is garbage, as with ``cho_factor``.

    Raises
    ------
    ProMPNumericalError
        The matrix is not positive definite; ``what`` names it in the message.

    """
    lower, info = dpotrf(matrix, lower=1, clean=0, overwrite_a=0)
    if info != 0:
        msg = (f'{what}: expected a positive-definite matrix, Cholesky failed (LAPACK info '
               f'{info}); increase noise_std_m or prior_std_m, or check the observations')
        raise ProMPNumericalError(msg)
    return lower


def cholesky_solve(lower: NDArray[np.float64], rhs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Solve ``A x = rhs`` from the lower Cholesky factor of A (LAPACK ``potrs``)."""
    solution, _ = dpotrs(lower, rhs, lower=1)
    return solution


def inverse_from_cholesky(lower: NDArray[np.float64]) -> NDArray[np.float64]:
    """Symmetric inverse of A from its lower Cholesky factor (LAPACK ``potri``), (n, n)."""
    inverse, _ = dpotri(lower, lower=1)
    # potri fills the lower triangle only.
    return np.tril(inverse) + np.tril(inverse, -1).T


def _as_noise(noise_std_m: float | Sequence[float] | NDArray[np.float64],
              n_dims: int) -> NDArray[np.float64]:
    noise = np.asarray(noise_std_m, dtype=np.float64)
    if noise.ndim == 0:
        noise = np.full(n_dims, float(noise))
    if noise.shape != (n_dims,) or not np.all(np.isfinite(noise)) or np.any(noise <= 0.0):
        msg = (f'noise_std_m: expected a positive scalar or {n_dims} positive values, '
               f'got {noise_std_m!r}')
        raise ProMPError(msg)
    return noise


class ProMP:
    """ProMP over ``n_dims`` coordinates with a normal-inverse-Wishart prior.

    Parameters
    ----------
    n_dims : int
        Number of coordinates D (6 = elbow + wrist, 9 with the shoulder).
    n_basis : int
        Basis functions per coordinate K (>= 2).
    width : float, optional
        Basis width (std in phase units); default the centre spacing ``1 / (K - 1)``.
    ridge : float
        Ridge coefficient of the demonstration -> weights regression (basis values are in
        [0, 1], so it is relative to about ``n_samples / K``).
    noise_std_m : float or sequence of float
        Observation noise std per coordinate (eq. 10: ``Sigma_y``), m; the default 5 mm is
        about the marker-reconstruction error of the dataset.
    prior_std_m : float
        Prior std of each coordinate at every phase, m (see the module docstring).
    prior_length_scale : float
        Correlation length of the prior over the basis centres, phase units.
    kappa_0 : float
        Prior mean worth, in demonstrations (> 0).
    prior_strength : float
        Prior covariance worth, in demonstrations: ``nu_0 - d - 1`` (> 0).
    duration_prior_std_s : float
        Prior std of the movement duration, s.
    end_std_m : float, optional
        The prior mean's end point is known to within this std, m (a known target): the
        prior covariance ``Sigma_0`` is conditioned on an observation of the end (phase 1)
        of the ``end_dims`` coordinates with this noise. Only the covariance changes
        (conditioning on the prior mean's own end moves no mean). None (default): no such
        knowledge.
    end_dims : sequence of int, optional
        Coordinates whose end is known; default all.

    Attributes
    ----------
    weight_mean_ : numpy.ndarray, shape (D*K,)
    weight_cov_ : numpy.ndarray, shape (D*K, D*K)
    duration_mean_s_, duration_std_s_ : float
        Posterior mean duration and its std (spread of T over movements), s.
    demo_weights_ : numpy.ndarray, shape (n_demos, D*K)
        The data storage (Sec. 4.3.2): weights of all demonstrations so far.
    demo_durations_s_ : numpy.ndarray, shape (n_demos,)
    prior_mean_ : numpy.ndarray, shape (D*K,), or None
        Seed weights mu_0; None = the demonstrations' mean.
    prior_duration_s_ : float or None
        Seed duration; None = the demonstrations' mean.
    conditioned_ : bool
        True for the result of a conditioning (no storage; ``update`` is refused).

    """

    def __init__(self, n_dims: int, n_basis: int = 10, width: float | None = None,
                 ridge: float = 1e-6, noise_std_m: float | Sequence[float] = 0.005,
                 prior_std_m: float = 0.05, prior_length_scale: float = 0.25,
                 kappa_0: float = 0.1, prior_strength: float = 1.0,
                 duration_prior_std_s: float = 0.15, end_std_m: float | None = None,
                 end_dims: Sequence[int] | None = None) -> None:
        """Store and check the hyperparameters (no fitted state)."""
        if not isinstance(n_dims, (int, np.integer)) or n_dims < 1:
            msg = f'n_dims: expected a positive integer, got {n_dims!r}'
            raise ProMPError(msg)
        if not isinstance(n_basis, (int, np.integer)) or n_basis < 2:
            msg = f'n_basis: expected an integer >= 2, got {n_basis!r}'
            raise ProMPError(msg)
        for name, value in (('ridge', ridge), ('prior_std_m', prior_std_m),
                            ('prior_length_scale', prior_length_scale),
                            ('kappa_0', kappa_0), ('prior_strength', prior_strength),
                            ('duration_prior_std_s', duration_prior_std_s)):
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value)
                    and (value > 0.0 or (name == 'ridge' and value == 0.0))):
                msg = f'{name}: expected a finite positive number, got {value!r}'
                raise ProMPError(msg)
        self.n_dims = int(n_dims)
        self.n_basis = int(n_basis)
        if width is not None:
            check_width(width, int(n_basis))
        self.width = None if width is None else float(width)
        self._centres = basis_centres(self.n_basis)
        self._inv_width = 1.0 / self.basis_width
        self.ridge = float(ridge)
        self.noise_std_m = noise_std_m
        self._noise_cache = (noise_std_m, _as_noise(noise_std_m, self.n_dims))
        self.prior_std_m = float(prior_std_m)
        self.prior_length_scale = float(prior_length_scale)
        self.kappa_0 = float(kappa_0)
        self.prior_strength = float(prior_strength)
        self.duration_prior_std_s = float(duration_prior_std_s)
        if end_std_m is not None and not (
                isinstance(end_std_m, (int, float, np.floating)) and math.isfinite(end_std_m)
                and end_std_m > 0.0):
            msg = f'end_std_m: expected None or a finite positive std, got {end_std_m!r}'
            raise ProMPError(msg)
        self.end_std_m = None if end_std_m is None else float(end_std_m)
        if end_dims is not None:
            dims = [int(d) for d in np.asarray(end_dims).reshape(-1)]
            if not dims or len(set(dims)) != len(dims) or min(dims) < 0 or max(dims) >= n_dims:
                msg = f'end_dims: expected distinct indices in [0, {n_dims}), got {end_dims!r}'
                raise ProMPError(msg)
            end_dims = tuple(dims)
        self.end_dims = end_dims
        self.prior_mean_: NDArray[np.float64] | None = None
        self.prior_duration_s_: float | None = None
        self.conditioned_ = False
        self._precision_cache: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    # ------------------------------------------------------------------ basics

    @property
    def n_weights(self) -> int:
        """Length of the weight vector, D*K."""
        return self.n_dims * self.n_basis

    @property
    def basis_width(self) -> float:
        """Basis width actually used (std in phase units)."""
        return default_width(self.n_basis) if self.width is None else self.width

    @property
    def noise_std_per_dim_m(self) -> NDArray[np.float64]:
        """Observation noise std per coordinate, (D,) m."""
        # Cached because it runs per conditioning; recomputed if the attribute was reset.
        if self._noise_cache[0] is not self.noise_std_m:
            self._noise_cache = (self.noise_std_m, _as_noise(self.noise_std_m, self.n_dims))
        return self._noise_cache[1]

    def hyperparameters(self) -> dict[str, Any]:
        """Return the constructor arguments (JSON-serialisable)."""
        noise = np.asarray(self.noise_std_m, dtype=np.float64)
        return {
            'n_dims': self.n_dims, 'n_basis': self.n_basis, 'width': self.width,
            'ridge': self.ridge,
            'noise_std_m': float(noise) if noise.ndim == 0 else noise.tolist(),
            'prior_std_m': self.prior_std_m, 'prior_length_scale': self.prior_length_scale,
            'kappa_0': self.kappa_0, 'prior_strength': self.prior_strength,
            'duration_prior_std_s': self.duration_prior_std_s,
            'end_std_m': self.end_std_m,
            'end_dims': None if self.end_dims is None else list(self.end_dims),
        }

    def basis(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Evaluate this ProMP's basis at phases, (n, K); precompute it for a fixed grid."""
        return self.basis_unchecked(check_phases(phases))

    def basis_unchecked(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`basis` without the checks (the realtime path): ``z`` (n,) finite float64."""
        return _basis_unchecked(z, self._centres, self._inv_width)

    def _check_fitted(self) -> None:
        if not hasattr(self, 'weight_mean_'):
            msg = ('ProMP: expected a fitted weight distribution, got none; call fit() with '
                   'demonstrations or build it with ProMP.from_seed()')
            raise ProMPNotFittedError(msg)

    def prior_cov(self) -> NDArray[np.float64]:
        """Prior weight covariance ``Sigma_0`` (see the module docstring), (D*K, D*K)."""
        centres = basis_centres(self.n_basis)
        diff = (centres[:, None] - centres[None, :]) / self.prior_length_scale
        block = np.exp(-0.5 * diff ** 2) + _PRIOR_NUGGET * np.eye(self.n_basis)
        block /= 1.0 + _PRIOR_NUGGET
        block *= self.prior_std_m ** 2
        cov = np.kron(np.eye(self.n_dims), block)
        if self.end_std_m is not None:
            # Known end (eq. 12 conditioning at phase 1): the prior is block-diagonal, so
            # each known coordinate's block gets the same rank-one update.
            phi = self.basis_unchecked(np.ones(1))[0]
            gain = block @ phi
            known = block - np.outer(gain, gain) / (phi @ gain + self.end_std_m ** 2)
            known = 0.5 * (known + known.T)
            k = self.n_basis
            for d in (range(self.n_dims) if self.end_dims is None else self.end_dims):
                cov[d * k:(d + 1) * k, d * k:(d + 1) * k] = known
        return cov

    # ------------------------------------------------------------------ learning

    def weights_from_demo(self, times_s: ArrayLike,
                          positions_m: ArrayLike) -> tuple[NDArray[np.float64], float]:
        """Regress one demonstration on the basis (ridge), time-normalised.

        Parameters
        ----------
        times_s : array_like, shape (n,)
            Strictly increasing sample times, s; the demonstration spans onset (first) to
            end (last), so its duration is ``times_s[-1] - times_s[0]``.
        positions_m : array_like, shape (n, D)
            Positions, m.

        Returns
        -------
        weights : numpy.ndarray, shape (D*K,)
        duration_s : float

        """
        times = np.asarray(times_s, dtype=np.float64)
        if times.ndim != 1 or times.shape[0] < 2 or not np.all(np.isfinite(times)):
            msg = f'times_s: expected a finite 1-D array of >= 2 times, got shape {times.shape}'
            raise ProMPError(msg)
        if np.any(np.diff(times) <= 0.0):
            msg = 'times_s: expected strictly increasing times, got a non-increasing step'
            raise ProMPError(msg)
        positions = check_positions(positions_m, times.shape[0], self.n_dims)
        duration_s = float(times[-1] - times[0])
        phi = self.basis((times - times[0]) / duration_s)
        gram = phi.T @ phi + self.ridge * np.eye(self.n_basis)
        factor = _cholesky(gram, 'ridge regression Gram matrix')
        weights = cho_solve(factor, phi.T @ positions, check_finite=False)  # (K, D)
        return np.ascontiguousarray(weights.T).reshape(-1), duration_s

    def fit(self, times_s: Sequence[ArrayLike],
            positions_m: Sequence[ArrayLike]) -> ProMP:
        """Learn the weight and duration distributions from demonstrations.

        Replaces the data storage by these demonstrations; the prior (seed) is kept.

        Parameters
        ----------
        times_s : sequence of array_like, each shape (n_i,)
            Sample times of each demonstration (onset to end), s.
        positions_m : sequence of array_like, each shape (n_i, D)
            Positions of each demonstration, m.

        Returns
        -------
        ProMP
            self.

        Raises
        ------
        ProMPError
            Different numbers of time and position arrays, a malformed demonstration, or
            no demonstration and no seed.

        """
        if len(times_s) != len(positions_m):
            msg = (f'fit: expected as many time arrays as position arrays, got '
                   f'{len(times_s)} and {len(positions_m)}')
            raise ProMPError(msg)
        pairs = [self.weights_from_demo(t, y) for t, y in zip(times_s, positions_m)]
        weights = (np.array([w for w, _ in pairs]) if pairs
                   else np.empty((0, self.n_weights)))
        durations = np.array([d for _, d in pairs], dtype=np.float64)
        self._set_storage(weights, durations)
        return self

    def imitate(self, times_s: Sequence[ArrayLike],
                positions_m: Sequence[ArrayLike]) -> ProMP:
        """Learn from demonstrations; alias of :meth:`fit` (movement_primitives' name)."""
        return self.fit(times_s, positions_m)

    def update(self, times_s: ArrayLike, positions_m: ArrayLike) -> ProMP:
        """Return a NEW ProMP whose storage holds one more demonstration (Sec. 4.3.2).

        The posterior is recomputed from the prior and all stored demonstrations; this
        ProMP is unchanged, so the caller can compare the two (``kl_divergence``).

        Parameters
        ----------
        times_s : array_like, shape (n,)
        positions_m : array_like, shape (n, D)

        Returns
        -------
        ProMP

        """
        if self.conditioned_:
            msg = ('update: expected a learned ProMP, got a conditioned one; update the '
                   'ProMP it was conditioned from')
            raise ProMPError(msg)
        weights, duration_s = self.weights_from_demo(times_s, positions_m)
        stored = getattr(self, 'demo_weights_', np.empty((0, self.n_weights)))
        durations = getattr(self, 'demo_durations_s_', np.empty(0))
        new = self._blank_copy()
        new._set_storage(np.vstack([stored, weights[None, :]]),
                         np.append(durations, duration_s))
        return new

    @classmethod
    def from_seed(cls, seed_positions_m: ArrayLike, duration_s: float, *,
                  prior_std_m: float = 0.03, **hyperparameters: Any) -> ProMP:
        """Build a prior ProMP from one seed trajectory with a wide variance (Sec. 4.3.1).

        Parameters
        ----------
        seed_positions_m : array_like, shape (n, D)
            Seed trajectory (the composite model's ``t*_alpha``), sampled evenly from onset
            to end, m.
        duration_s : float
            Duration of the seed movement, s: the prior mean of the duration.
        prior_std_m : float
            Prior std around the seed, m (wide: the seed carries no variance information).
        **hyperparameters
            Other constructor arguments (``n_basis``, ``kappa_0``, ...).

        Returns
        -------
        ProMP
            Fitted with zero demonstrations: mean = seed weights, covariance = Sigma_0.

        """
        seed = np.asarray(seed_positions_m, dtype=np.float64)
        if seed.ndim != 2 or seed.shape[0] < 2:
            msg = f'seed_positions_m: expected shape (n >= 2, D), got {seed.shape}'
            raise ProMPError(msg)
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            msg = f'duration_s: expected a finite positive duration, got {duration_s!r}'
            raise ProMPError(msg)
        promp = cls(seed.shape[1], prior_std_m=prior_std_m, **hyperparameters)
        times = np.linspace(0.0, duration_s, seed.shape[0])
        promp.prior_mean_, _ = promp.weights_from_demo(times, seed)
        promp.prior_duration_s_ = float(duration_s)
        return promp.fit([], [])

    def _blank_copy(self) -> ProMP:
        new = type(self)(**self.hyperparameters())
        new.prior_mean_ = None if self.prior_mean_ is None else self.prior_mean_.copy()
        new.prior_duration_s_ = self.prior_duration_s_
        return new

    def _set_storage(self, weights: NDArray[np.float64], durations: NDArray[np.float64]) -> None:
        n_demos = weights.shape[0]
        if n_demos == 0 and self.prior_mean_ is None:
            msg = 'fit: expected at least one demonstration or a seed (from_seed), got neither'
            raise ProMPError(msg)
        self.demo_weights_ = weights
        self.demo_durations_s_ = durations
        self._precision_cache = None
        self.conditioned_ = False
        mu_0 = weights.mean(axis=0) if self.prior_mean_ is None else self.prior_mean_
        cov = self.prior_strength * self.prior_cov()
        if n_demos:
            w_bar = weights.mean(axis=0)
            centred = weights - w_bar
            shift = w_bar - mu_0
            cov = (cov + centred.T @ centred
                   + (self.kappa_0 * n_demos / (self.kappa_0 + n_demos)) * np.outer(shift, shift))
            mean = (self.kappa_0 * mu_0 + n_demos * w_bar) / (self.kappa_0 + n_demos)
        else:
            mean = mu_0.copy()
        self.weight_mean_ = mean
        # Posterior mean of Sigma under the inverse Wishart: Psi_n / (nu_n - d - 1).
        self.weight_cov_ = 0.5 * (cov + cov.T) / (self.prior_strength + n_demos)
        # The same conjugate update for the duration (normal-inverse-gamma analogue).
        t_0 = (float(durations.mean()) if self.prior_duration_s_ is None
               else self.prior_duration_s_)
        scatter = self.prior_strength * self.duration_prior_std_s ** 2
        if n_demos:
            t_bar = float(durations.mean())
            scatter += float(np.sum((durations - t_bar) ** 2))
            scatter += self.kappa_0 * n_demos / (self.kappa_0 + n_demos) * (t_bar - t_0) ** 2
            t_mean = (self.kappa_0 * t_0 + n_demos * t_bar) / (self.kappa_0 + n_demos)
        else:
            t_mean = t_0
        self.duration_mean_s_ = float(t_mean)
        self.duration_std_s_ = float(math.sqrt(scatter / (self.prior_strength + n_demos)))

    @property
    def n_demos_(self) -> int:
        """Number of stored demonstrations."""
        self._check_fitted()
        return int(getattr(self, 'demo_weights_', np.empty((0, 0))).shape[0])

    def from_weight_distribution(self, mean: ArrayLike, cov: ArrayLike,
                                 duration_mean_s: float = 1.0,
                                 duration_std_s: float = 0.15) -> ProMP:
        """Set the weight distribution directly (no storage, like a conditioned ProMP).

        Parameters
        ----------
        mean : array_like, shape (D*K,)
        cov : array_like, shape (D*K, D*K)
            Positive definite.
        duration_mean_s, duration_std_s : float
            Duration distribution, s.

        Returns
        -------
        ProMP
            self.

        """
        mean = np.asarray(mean, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        d = self.n_weights
        if mean.shape != (d,) or cov.shape != (d, d):
            msg = (f'from_weight_distribution: expected mean ({d},) and cov ({d}, {d}), got '
                   f'{mean.shape} and {cov.shape}')
            raise ProMPError(msg)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            msg = 'from_weight_distribution: expected finite mean and cov, got NaN or Inf'
            raise ProMPError(msg)
        _cholesky(cov, 'weight covariance')
        self.weight_mean_ = mean.copy()
        self.weight_cov_ = 0.5 * (cov + cov.T)
        self.duration_mean_s_ = float(duration_mean_s)
        self.duration_std_s_ = float(duration_std_s)
        self.demo_weights_ = np.empty((0, d))
        self.demo_durations_s_ = np.empty(0)
        self.conditioned_ = True
        self._precision_cache = None
        return self

    # ------------------------------------------------------------------ roll-out

    def weight_precision(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return ``Sigma_w^-1`` and ``Sigma_w^-1 mu_w`` (cached), (d, d) and (d,)."""
        self._check_fitted()
        if self._precision_cache is None:
            factor = _cholesky(self.weight_cov_, 'weight covariance')
            precision = cho_solve(factor, np.eye(self.n_weights), check_finite=False)
            precision = 0.5 * (precision + precision.T)
            self._precision_cache = (precision, precision @ self.weight_mean_)
        return self._precision_cache

    def mean_from_basis(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Mean positions for a precomputed basis ``phi`` (n, K) -> (n, D) (eq. 12)."""
        self._check_fitted()
        return phi @ self.weight_mean_.reshape(self.n_dims, self.n_basis).T

    def cov_blocks_from_basis(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per-step D x D covariance for a precomputed basis (n, K) -> (n, D, D), m^2.

        Eq. (12) without ``Sigma_y``: the uncertainty of the movement itself.
        """
        self._check_fitted()
        n, k = phi.shape
        d = self.n_dims
        # cov[t, a, b] = sum_kl phi[t, k] phi[t, l] S[a, k, b, l]: one GEMM of the per-step
        # outer products (n, K*K) with S reordered to (K*K, D*D), instead of D*D small ones.
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(n, k * k)
        cov = self.weight_cov_.reshape(d, k, d, k).transpose(1, 3, 0, 2).reshape(k * k, d * d)
        return (outer @ cov).reshape(n, d, d)

    def mean_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Mean positions at phases, (n, D) m (eq. 12)."""
        return self.mean_from_basis(self.basis(phases))

    def var_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Per-coordinate variance at phases, (n, D) m^2 (eq. 12 without Sigma_y)."""
        blocks = self.cov_blocks_from_basis(self.basis(phases))
        return np.maximum(np.diagonal(blocks, axis1=1, axis2=2), 0.0)

    def cov_blocks(self, phases: ArrayLike, group_size: int = 3) -> NDArray[np.float64]:
        """Per-step covariance of each point (groups of ``group_size`` coordinates).

        Parameters
        ----------
        phases : array_like, shape (n,)
        group_size : int
            Coordinates per point (3 for xyz); must divide D.

        Returns
        -------
        numpy.ndarray, shape (n, D // group_size, group_size, group_size)
            m^2; block ``[t, j]`` is the covariance of point j (e.g. 0 = elbow, 1 = wrist).

        """
        return self._group_blocks(self.cov_blocks_from_basis(self.basis(phases)), group_size)

    def _group_blocks(self, full: NDArray[np.float64], group_size: int) -> NDArray[np.float64]:
        if group_size < 1 or self.n_dims % group_size:
            msg = f'group_size: expected a divisor of n_dims={self.n_dims}, got {group_size}'
            raise ProMPError(msg)
        return group_blocks(full, group_size)

    def trajectory_basis(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Joint observation matrix of a roll-out, time-major rows, (n*D, D*K)."""
        phi = self.basis(phases)
        n = phi.shape[0]
        psi = np.zeros((n, self.n_dims, self.n_dims, self.n_basis))
        for d in range(self.n_dims):
            psi[:, d, d, :] = phi
        return psi.reshape(n * self.n_dims, self.n_weights)

    def cov_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Full joint covariance of the positions at phases, (n*D, n*D) m^2, time-major."""
        self._check_fitted()
        psi = self.trajectory_basis(phases)
        cov = psi @ self.weight_cov_ @ psi.T
        return 0.5 * (cov + cov.T)

    def rollout(self, phases: ArrayLike,
                group_size: int = 3) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and per-point covariance blocks at phases: (n, D) m and (n, G, g, g) m^2."""
        phi = self.basis(phases)
        return (self.mean_from_basis(phi),
                self._group_blocks(self.cov_blocks_from_basis(phi), group_size))

    def sample_trajectories(self, phases: ArrayLike, n_samples: int,
                            rng: np.random.Generator) -> NDArray[np.float64]:
        """Draw trajectories: weights from ``N(mu_w, Sigma_w)``, (n_samples, n, D) m."""
        self._check_fitted()
        factor = _cholesky(self.weight_cov_, 'weight covariance')[0]
        lower = np.tril(factor)
        weights = self.weight_mean_ + rng.standard_normal((n_samples, self.n_weights)) @ lower.T
        phi = self.basis(phases)
        return np.einsum('tk,sdk->std', phi,
                         weights.reshape(n_samples, self.n_dims, self.n_basis))

    def mean_duration_trajectory(
            self, n_samples: int = _DEFAULT_N_STEPS
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean trajectory ``t_m`` over the mean duration (Sec. 4.3.3, input of the IOC).

        Parameters
        ----------
        n_samples : int
            Evenly spaced samples from onset to end (>= 2).

        Returns
        -------
        times_s : numpy.ndarray, shape (n_samples,)
            From 0 to ``duration_mean_s_``.
        positions_m : numpy.ndarray, shape (n_samples, D)

        """
        self._check_fitted()
        if n_samples < 2:
            msg = f'n_samples: expected >= 2, got {n_samples}'
            raise ProMPError(msg)
        phases = np.linspace(0.0, 1.0, n_samples)
        return phases * self.duration_mean_s_, self.mean_trajectory(phases)

    # ------------------------------------------------------------------ conditioning

    def _observation_setup(self, phases: ArrayLike, positions_m: ArrayLike,
                           dims: Sequence[int] | None, noise_std_m: Any
                           ) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                      NDArray[np.int64], NDArray[np.float64]]:
        self._check_fitted()
        z = check_phases(phases)
        if dims is None:
            dim_index = np.arange(self.n_dims)
        else:
            dim_index = np.asarray(dims, dtype=np.int64).reshape(-1)
        if dims is not None and (
                dim_index.size == 0 or np.any(dim_index < 0)
                or np.any(dim_index >= self.n_dims)
                or np.unique(dim_index).size != dim_index.size):
            msg = f'dims: expected distinct indices in [0, {self.n_dims}), got {dims!r}'
            raise ProMPError(msg)
        y = check_positions(positions_m, z.shape[0], dim_index.size)
        noise = (self.noise_std_per_dim_m if noise_std_m is None
                 else _as_noise(noise_std_m, self.n_dims))
        return self.basis_unchecked(z), y, dim_index, noise[dim_index]

    def posterior_information(
            self, phi: NDArray[np.float64], positions_m: NDArray[np.float64],
            dims: NDArray[np.int64], noise_std_m: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Return the posterior precision, information vector and ``y^T R^-1 y``.

        ``Lambda = Sigma_w^-1 + H^T R^-1 H`` and ``eta = Sigma_w^-1 mu_w + H^T R^-1 y``;
        ``H^T R^-1 H`` is block-diagonal (``phi^T phi / sigma_d^2`` on each observed
        coordinate), so this costs O(m K^2) plus one copy of the precision.

        Parameters
        ----------
        phi : numpy.ndarray, shape (m, K)
            Basis at the observed phases.
        positions_m : numpy.ndarray, shape (m, len(dims))
        dims : numpy.ndarray of int, shape (len(dims),)
            Observed coordinates.
        noise_std_m : numpy.ndarray, shape (len(dims),)

        Returns
        -------
        precision : numpy.ndarray, shape (D*K, D*K)
        info_vector : numpy.ndarray, shape (D*K,)
        weighted_sq : float

        """
        precision, precision_mean = self.weight_precision()
        inv_var = 1.0 / noise_std_m ** 2
        lam = precision.copy()
        eta = precision_mean.copy()
        add_observation_information(lam, eta, phi.T @ phi, phi.T @ positions_m, dims,
                                    inv_var, self.n_basis)
        return lam, eta, float(np.sum(positions_m ** 2 * inv_var))

    def condition_position(self, phases: ArrayLike, positions_m: ArrayLike, *,
                           dims: Sequence[int] | None = None,
                           noise_std_m: float | Sequence[float] | None = None,
                           method: str = 'information') -> ProMP:
        """Condition on observed positions at phases (batch Gaussian conditioning).

        Parameters
        ----------
        phases : array_like, shape (m,)
            Phases of the observations (time since onset / duration).
        positions_m : array_like, shape (m, len(dims))
            Observed positions, m.
        dims : sequence of int, optional
            Observed coordinates; default all D.
        noise_std_m : float or sequence of float (D,), optional
            Observation noise std; default the ProMP's ``noise_std_m``.
        method : {'information', 'standard'}
            ``'information'``: ``Sigma' = (Sigma_w^-1 + H^T R^-1 H)^-1``, a (D*K)^2 Cholesky
            whatever m is; ``'standard'``: gain form with the ``(m*len(dims))^2``
            innovation covariance ``H Sigma_w H^T + R``. Both give the same result.

        Returns
        -------
        ProMP
            A new, conditioned ProMP (``conditioned_`` True) with the same duration
            distribution.

        """
        phi, y, dim_index, noise = self._observation_setup(phases, positions_m, dims,
                                                           noise_std_m)
        if method == 'information':
            mean, cov = self._condition_information(phi, y, dim_index, noise)
        elif method == 'standard':
            mean, cov = self._condition_standard(phi, y, dim_index, noise)
        else:
            msg = f"method: expected 'information' or 'standard', got {method!r}"
            raise ProMPError(msg)
        return self.with_weight_distribution(mean, cov)

    def with_weight_distribution(self, mean: NDArray[np.float64],
                                 cov: NDArray[np.float64]) -> ProMP:
        """Return a NEW conditioned ProMP with this weight distribution (not validated).

        For results of a conditioning done elsewhere (the phase estimator's information
        form): a shallow copy keeps the hyperparameters, the prior and the duration
        distribution without re-validating them, as this runs once per sample online.

        Parameters
        ----------
        mean : numpy.ndarray, shape (D*K,)
        cov : numpy.ndarray, shape (D*K, D*K)
            Symmetric positive definite (the caller's responsibility).

        Returns
        -------
        ProMP
            ``conditioned_`` True, no storage.

        """
        new = copy.copy(self)
        new.weight_mean_ = mean
        new.weight_cov_ = cov
        new.demo_weights_ = np.empty((0, self.n_weights))
        new.demo_durations_s_ = np.empty(0)
        new.conditioned_ = True
        new._precision_cache = None
        return new

    def _condition_information(self, phi, y, dim_index, noise):
        lam, eta, _ = self.posterior_information(phi, y, dim_index, noise)
        lower = cholesky_lower(lam, 'posterior precision')
        return cholesky_solve(lower, eta), inverse_from_cholesky(lower)

    def _observation_matrix(self, phi, dim_index):
        m, k = phi.shape
        h = np.zeros((m, dim_index.size, self.n_weights))
        for j, d in enumerate(dim_index):
            h[:, j, d * k:(d + 1) * k] = phi
        return h.reshape(m * dim_index.size, self.n_weights)

    def _condition_standard(self, phi, y, dim_index, noise):
        h = self._observation_matrix(phi, dim_index)
        cov_h = self.weight_cov_ @ h.T  # (d, m*dims)
        innovation = h @ cov_h + np.diag(np.tile(noise ** 2, phi.shape[0]))
        factor = _cholesky(innovation, 'innovation covariance')
        residual = y.reshape(-1) - h @ self.weight_mean_
        mean = self.weight_mean_ + cov_h @ cho_solve(factor, residual, check_finite=False)
        cov = self.weight_cov_ - cov_h @ cho_solve(factor, cov_h.T, check_finite=False)
        return mean, 0.5 * (cov + cov.T)

    def log_marginal_likelihood(self, phases: ArrayLike, positions_m: ArrayLike, *,
                                dims: Sequence[int] | None = None,
                                noise_std_m: float | Sequence[float] | None = None) -> float:
        """Log density of observations under the ProMP, ``log N(y | H mu_w, H Sigma_w H^T + R)``.

        Computed in information form (matrix determinant lemma), O((D*K)^3) for any m.

        Parameters
        ----------
        phases : array_like, shape (m,)
        positions_m : array_like, shape (m, len(dims))
        dims, noise_std_m
            As in :meth:`condition_position`.

        Returns
        -------
        float
            Natural log.

        """
        phi, y, dim_index, noise = self._observation_setup(phases, positions_m, dims,
                                                           noise_std_m)
        precision, precision_mean = self.weight_precision()
        lam, eta, weighted_sq = self.posterior_information(phi, y, dim_index, noise)
        factor = _cholesky(lam, 'posterior precision')
        logdet_post = 2.0 * float(np.sum(np.log(np.diag(factor[0]))))
        logdet_prior = -_logdet_spd(precision)
        n_obs = y.size
        logdet_noise = 2.0 * phi.shape[0] * float(np.sum(np.log(noise)))
        quad = (weighted_sq + float(self.weight_mean_ @ precision_mean)
                - float(eta @ cho_solve(factor, eta, check_finite=False)))
        return -0.5 * (n_obs * math.log(2.0 * math.pi) + logdet_noise + logdet_prior
                       + logdet_post + quad)

    # ------------------------------------------------------------------ persistence

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON-serialisable state (hyperparameters, prior, storage).

        A learned ProMP is stored by its data storage (the posterior is recomputed on
        load); a conditioned one by its weight distribution.
        """
        self._check_fitted()
        state: dict[str, Any] = {
            'schema': PROMP_SCHEMA,
            'hyperparameters': self.hyperparameters(),
            'prior_mean': None if self.prior_mean_ is None else self.prior_mean_.tolist(),
            'prior_duration_s': self.prior_duration_s_,
            'demo_weights': self.demo_weights_.tolist(),
            'demo_durations_s': self.demo_durations_s_.tolist(),
            'conditioned': self.conditioned_,
        }
        if self.conditioned_:
            state['weight_mean'] = self.weight_mean_.tolist()
            state['weight_cov'] = self.weight_cov_.tolist()
            state['duration_mean_s'] = self.duration_mean_s_
            state['duration_std_s'] = self.duration_std_s_
        return state

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> ProMP:
        """Rebuild a ProMP from :meth:`to_dict` output.

        Raises
        ------
        ProMPError
            Wrong schema, missing keys or inconsistent shapes.

        """
        if not isinstance(state, dict) or state.get('schema') != PROMP_SCHEMA:
            got = state.get('schema') if isinstance(state, dict) else type(state).__name__
            msg = f'from_dict: expected schema {PROMP_SCHEMA!r}, got {got!r}'
            raise ProMPError(msg)
        try:
            promp = cls(**state['hyperparameters'])
            d = promp.n_weights
            if state['prior_mean'] is not None:
                prior = np.asarray(state['prior_mean'], dtype=np.float64)
                if prior.shape != (d,):
                    msg = f'from_dict: expected prior_mean of shape ({d},), got {prior.shape}'
                    raise ProMPError(msg)
                promp.prior_mean_ = prior
            if state['prior_duration_s'] is not None:
                promp.prior_duration_s_ = float(state['prior_duration_s'])
            if state['conditioned']:
                return promp.from_weight_distribution(
                    state['weight_mean'], state['weight_cov'], state['duration_mean_s'],
                    state['duration_std_s'])
            weights = np.asarray(state['demo_weights'], dtype=np.float64).reshape(-1, d)
            durations = np.asarray(state['demo_durations_s'], dtype=np.float64)
        except (KeyError, TypeError) as err:
            msg = f'from_dict: expected a complete {PROMP_SCHEMA} state, got an error: {err!r}'
            raise ProMPError(msg) from err
        if durations.shape != (weights.shape[0],):
            msg = (f'from_dict: expected one duration per stored demonstration '
                   f'({weights.shape[0]}), got {durations.shape}')
            raise ProMPError(msg)
        promp._set_storage(weights, durations)
        return promp


def add_observation_information(lam: NDArray[np.float64], eta: NDArray[np.float64],
                                gram: NDArray[np.float64], proj: NDArray[np.float64],
                                dims: NDArray[np.int64], inv_var: NDArray[np.float64],
                                n_basis: int) -> None:
    """Add ``H^T R^-1 H`` and ``H^T R^-1 y`` of observations in place.

    Parameters
    ----------
    lam : numpy.ndarray, shape (D*K, D*K) or (C, D*K, D*K)
        Precision(s), updated in place (C: a batch, e.g. candidate durations).
    eta : numpy.ndarray, shape (D*K,) or (C, D*K)
        Information vector(s), updated in place.
    gram : numpy.ndarray, shape (K, K) or (C, K, K)
        ``sum_i phi_i phi_i^T`` over the observed samples.
    proj : numpy.ndarray, shape (K, len(dims)) or (C, K, len(dims))
        ``sum_i phi_i y_i^T``.
    dims : numpy.ndarray of int, shape (len(dims),)
    inv_var : numpy.ndarray, shape (len(dims),)
        ``1 / sigma_d^2`` of the observed coordinates.
    n_basis : int

    """
    n_weights = lam.shape[-1]
    n_dims = n_weights // n_basis
    batch = lam.shape[:-2]
    # One fancy-indexed add for all observed coordinates instead of a loop over them.
    lam_blocks = lam.reshape(batch + (n_dims, n_basis, n_dims, n_basis))
    eta_blocks = eta.reshape(batch + (n_dims, n_basis))
    scaled_gram = gram[..., None, :, :] * inv_var[:, None, None]  # (..., len(dims), K, K)
    scaled_proj = np.swapaxes(proj * inv_var, -1, -2)  # (..., len(dims), K)
    if batch:
        # Advanced indices split by a slice move to the front: (len(dims), C, K, K).
        lam_blocks[:, dims, :, dims, :] += np.moveaxis(scaled_gram, -3, 0)
    else:
        lam_blocks[dims, :, dims, :] += scaled_gram
    eta_blocks[..., dims, :] += scaled_proj


def _logdet_spd(matrix: NDArray[np.float64]) -> float:
    factor = _cholesky(matrix, 'log-determinant')
    return 2.0 * float(np.sum(np.log(np.diag(factor[0]))))


def kl_divergence(p: ProMP, q: ProMP) -> float:
    """KL divergence ``KL(p || q)`` between the weight distributions of two ProMPs, nats.

    ``0.5 [tr(Sq^-1 Sp) + (mu_q - mu_p)^T Sq^-1 (mu_q - mu_p) - d + ln det Sq - ln det Sp]``
    (Fig. 10E compares each updated distribution with the previous one).

    Parameters
    ----------
    p, q : ProMP
        Fitted, with the same number of weights.

    Returns
    -------
    float
        >= 0; 0 for identical distributions.

    """
    p._check_fitted()
    q._check_fitted()
    if p.n_weights != q.n_weights:
        msg = f'kl_divergence: expected the same weight count, got {p.n_weights} and {q.n_weights}'
        raise ProMPError(msg)
    factor_q = _cholesky(q.weight_cov_, 'weight covariance of q')
    factor_p = _cholesky(p.weight_cov_, 'weight covariance of p')
    diff = q.weight_mean_ - p.weight_mean_
    trace = float(np.trace(cho_solve(factor_q, p.weight_cov_, check_finite=False)))
    maha = float(diff @ cho_solve(factor_q, diff, check_finite=False))
    logdet_q = 2.0 * float(np.sum(np.log(np.diag(factor_q[0]))))
    logdet_p = 2.0 * float(np.sum(np.log(np.diag(factor_p[0]))))
    return max(0.5 * (trace + maha - p.n_weights + logdet_q - logdet_p), 0.0)


class ConvergenceMonitor:
    """Decide when successive ProMP posteriors have converged (Sec. 4.3.3, Fig. 10E).

    Rule: converged once the KL divergence between each posterior and the previous one,
    divided by the number of weights D*K, has stayed below ``threshold`` for
    ``n_consecutive`` consecutive updates. Per weight, because the KL of a d-dimensional
    Gaussian grows with d. For a stationary stream the successive KL per weight falls
    roughly like ``1 / (2 n^2)`` plus the scatter of single demonstrations, so the defaults
    (0.01 nats per weight, 3 in a row) fire after about 10-15 updates, the paper's
    "after around 10 iterations" (Fig. 10E); a stream whose behaviour keeps wandering
    (each movement far outside the current distribution) keeps the KL above it.

    Parameters
    ----------
    threshold : float
        KL per weight, nats (> 0).
    n_consecutive : int
        Consecutive updates below the threshold (>= 1).

    Attributes
    ----------
    kl_history_ : list of float
        ``KL(new || previous)`` (total, nats) of each update against its predecessor.

    """

    def __init__(self, threshold: float = 0.01, n_consecutive: int = 3) -> None:
        """Store the rule's parameters."""
        if not (math.isfinite(threshold) and threshold > 0.0):
            msg = f'threshold: expected a finite positive KL per weight, got {threshold!r}'
            raise ProMPError(msg)
        if not isinstance(n_consecutive, (int, np.integer)) or n_consecutive < 1:
            msg = f'n_consecutive: expected an integer >= 1, got {n_consecutive!r}'
            raise ProMPError(msg)
        self.threshold = float(threshold)
        self.n_consecutive = int(n_consecutive)
        self.kl_history_: list[float] = []
        self._previous: ProMP | None = None

    def push(self, promp: ProMP) -> bool:
        """Record the newest posterior; return whether the rule is met now."""
        if self._previous is not None:
            self.kl_history_.append(kl_divergence(promp, self._previous))
        self._previous = promp
        return self.converged(promp.n_weights)

    def converged(self, n_weights: int) -> bool:
        """Return whether the last ``n_consecutive`` KL values per weight are below threshold."""
        recent = self.kl_history_[-self.n_consecutive:]
        return (len(recent) == self.n_consecutive
                and all(kl / n_weights < self.threshold for kl in recent))

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON-serialisable state (rule parameters and KL history).

        The previous posterior is not included: persist the ProMP itself with
        :meth:`ProMP.to_dict` and hand it back to :meth:`from_dict`.
        """
        return {'schema': CONVERGENCE_SCHEMA, 'threshold': self.threshold,
                'n_consecutive': self.n_consecutive, 'kl_history': list(self.kl_history_)}

    @classmethod
    def from_dict(cls, state: dict[str, Any],
                  previous: ProMP | None = None) -> ConvergenceMonitor:
        """Rebuild a monitor from :meth:`to_dict` output and the last posterior pushed.

        Raises
        ------
        ProMPError
            Wrong schema or malformed values.

        """
        if not isinstance(state, dict) or state.get('schema') != CONVERGENCE_SCHEMA:
            got = state.get('schema') if isinstance(state, dict) else type(state).__name__
            msg = f'from_dict: expected schema {CONVERGENCE_SCHEMA!r}, got {got!r}'
            raise ProMPError(msg)
        try:
            monitor = cls(float(state['threshold']), int(state['n_consecutive']))
            history = [float(kl) for kl in state['kl_history']]
        except (KeyError, TypeError, ValueError) as err:
            msg = f'from_dict: expected a complete {CONVERGENCE_SCHEMA} state, got {err!r}'
            raise ProMPError(msg) from err
        if not all(math.isfinite(kl) and kl >= 0.0 for kl in history):
            msg = 'from_dict: expected finite non-negative KL values in kl_history'
            raise ProMPError(msg)
        monitor.kl_history_ = history
        monitor._previous = previous
        return monitor
