"""Probabilistic movement primitives over a phase variable (paper Sec. 4.1, eq. 10-12).

``y(z) = Psi(z)^T w + eps`` for ``D`` coordinates (6 = elbow + wrist xyz, 9 with the
shoulder), phase ``z in [0, 1]`` (time since onset / duration), ``K`` normalised Gaussian
basis functions ``phi(z)`` per coordinate and ``p(w) = N(mu_w, Sigma_w)`` (eq. 11) with the
full cross-covariance. Only positions are modelled (velocities follow from the weights).

Layout: ``w[d*K + k]`` is basis ``k`` of coordinate ``d`` (as in movement_primitives);
trajectories are ``(n_steps, D)``; a roll-out's joint covariance is time-major, ``t*D + d``.

Prior (Sec. 4.3): ``(mu_w, Sigma_w) ~ NIW(mu_0, kappa_0, Psi_0, nu_0)`` set through

- ``prior_std_m``: prior std of every coordinate at every phase; ``Sigma_0`` is its square
  times a squared-exponential correlation over the centres (``prior_length_scale``, phase
  units, plus a nugget), block-diagonal over coordinates;
- ``prior_strength = nu_0 - d - 1 > 0``: demonstrations the prior covariance is worth
  (``Psi_0 = prior_strength * Sigma_0``, so ``E[Sigma_w] = Sigma_0``);
- ``kappa_0``: demonstrations the prior mean is worth;
- ``mu_0``: a seed's weights (``ProMP.from_seed``, Sec. 4.3.1), else the demonstrations'
  mean (then ``kappa_0`` does not affect the mean);
- ``end_std_m`` (optional): ``Sigma_0`` conditioned on a known end point (wrist target).

The weight distribution is the posterior mean, positive definite for every n >= 0::

    mu_w    = (kappa_0 mu_0 + n w_bar) / (kappa_0 + n)
    Sigma_w = (Psi_0 + S + kappa_0 n / (kappa_0 + n) (w_bar - mu_0)(...)^T)
              / (prior_strength + n)

The duration gets the normal-inverse-gamma analogue (prior sd ``duration_prior_std_s``).
Demonstrations become weights by ridge regression at phases ``(t - t_0) / (t_end - t_0)``;
their weights and durations are the data storage (Sec. 4.3.2). ``update`` and conditioning
return NEW ProMPs, so successive posteriors can be compared (KL divergence, Fig. 10E).

Defaults: K = 10, width = centre spacing, noise 5 mm, ``prior_std_m`` 5 cm (3 cm around a
seed: targets compared by prefix evidence need equally wide priors), length scale 0.25,
``kappa_0`` 0.1, ``prior_strength`` 1, duration prior sd 0.15 s.

Frame-agnostic; the product feeds world-frame positions (REP-103, m), so a composite-model
seed must first leave the shoulder-origin arm frame (Sec. 3.2.3).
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

# Relative nugget on the SE prior correlation, which is numerically singular over close
# centres (an independent per-weight std of 0.1 * prior_std_m).
_PRIOR_NUGGET = 1e-2

# Default number of samples of the mean trajectory handed to the IOC (Sec. 4.3.3).
_DEFAULT_N_STEPS = 100


def check_phases(phases: ArrayLike, name: str = 'phases') -> NDArray[np.float64]:
    """Return ``phases`` as a finite float64 (n,) array (the basis clips to [0, 1]).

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
    """Return positions (m) as a finite float64 ``(n_rows, n_cols)`` array.

    ``n_rows`` None accepts any positive number of rows.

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
        Clipped to [0, 1] (at the start before onset, at the target after the end).
    n_basis : int
        K, centres evenly spaced over [0, 1].
    width : float
        Gaussian std, phase units (>= 1/20 of the centre spacing, see :func:`check_width`).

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
    # Online hot path. width >= spacing / 20 keeps the nearest exponent >= -50 (no
    # max-shift); minimum(maximum()) is np.clip without its dispatch overhead.
    activations = np.subtract.outer(np.minimum(np.maximum(z, 0.0), 1.0), centres)
    activations *= activations
    activations *= -0.5 * inv_width * inv_width
    np.exp(activations, out=activations)
    activations /= activations.sum(axis=1, keepdims=True)
    return activations


def group_blocks(full: NDArray[np.float64], group_size: int) -> NDArray[np.float64]:
    """Cut (n, D, D) covariances into per-point blocks, (n, D // g, g, g); g divides D."""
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
    """Return the lower Cholesky factor of an SPD matrix (LAPACK ``potrf``).

    ``cho_factor`` without its wrapper overhead; the upper triangle is garbage.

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
    """Return the symmetric inverse of A from its lower Cholesky factor (LAPACK ``potri``)."""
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
    n_dims, n_basis : int
        D and K (>= 2); the other priors are explained in the module docstring.
    width : float, optional
        Basis std, phase units; default the centre spacing ``1 / (K - 1)``.
    ridge : float
        Ridge coefficient of the demonstration -> weights regression.
    noise_std_m : float or sequence of float
        Observation noise std per coordinate (``Sigma_y``, eq. 10), m.
    prior_std_m, prior_length_scale, kappa_0, prior_strength, duration_prior_std_s : float
        m, phase units, demonstrations, demonstrations, s.
    end_std_m : float, optional
        Std of the known end (phase 1) of the ``end_dims`` coordinates (default all), m;
        changes ``Sigma_0`` only, not the mean.
    end_dims : sequence of int, optional

    Attributes
    ----------
    weight_mean_ : numpy.ndarray, shape (D*K,)
    weight_cov_ : numpy.ndarray, shape (D*K, D*K)
    duration_mean_s_, duration_std_s_ : float
        Posterior duration mean and spread over movements, s.
    demo_weights_ : numpy.ndarray, shape (n_demos, D*K)
    demo_durations_s_ : numpy.ndarray, shape (n_demos,)
        The data storage (Sec. 4.3.2).
    prior_mean_ : numpy.ndarray, shape (D*K,), or None
    prior_duration_s_ : float or None
        Seed weights and duration; None = the demonstrations' mean.
    conditioned_ : bool
        Result of a conditioning (no storage; ``update`` is refused).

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
        """Return D*K, the length of the weight vector."""
        return self.n_dims * self.n_basis

    @property
    def basis_width(self) -> float:
        """Return the basis width in use (std, phase units)."""
        return default_width(self.n_basis) if self.width is None else self.width

    @property
    def noise_std_per_dim_m(self) -> NDArray[np.float64]:
        """Return the observation noise std per coordinate, (D,) m."""
        # Cached (runs per conditioning); recomputed if the attribute was reset.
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
        """Return the prior weight covariance ``Sigma_0``, (D*K, D*K)."""
        centres = basis_centres(self.n_basis)
        diff = (centres[:, None] - centres[None, :]) / self.prior_length_scale
        block = np.exp(-0.5 * diff ** 2) + _PRIOR_NUGGET * np.eye(self.n_basis)
        block /= 1.0 + _PRIOR_NUGGET
        block *= self.prior_std_m ** 2
        cov = np.kron(np.eye(self.n_dims), block)
        if self.end_std_m is not None:
            # Known end (eq. 12 at phase 1): same rank-one update on each known block.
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
            Strictly increasing, s, from onset (first) to end (last).
        positions_m : array_like, shape (n, D)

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

        Replaces the data storage, keeps the prior (seed). ``times_s[i]`` (n_i,) s and
        ``positions_m[i]`` (n_i, D) m as in :meth:`weights_from_demo`. Returns self.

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

        This ProMP is unchanged; arguments as in :meth:`weights_from_demo`.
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
            The composite model's ``t*_alpha``, evenly sampled from onset to end, m.
        duration_s : float
            Seed duration (the prior mean duration), s.
        prior_std_m : float
            Prior std around the seed, m.
        **hyperparameters
            Other constructor arguments.

        Returns
        -------
        ProMP
            Zero demonstrations: mean = seed weights, covariance = Sigma_0.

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
        """Set the weight distribution directly, as if conditioned; return self.

        ``mean`` (D*K,), ``cov`` (D*K, D*K) positive definite, durations in s.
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
        """Return mean positions for a precomputed basis ``phi`` (n, K), (n, D) (eq. 12)."""
        self._check_fitted()
        return phi @ self.weight_mean_.reshape(self.n_dims, self.n_basis).T

    def cov_blocks_from_basis(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the per-step covariance for a basis (n, K), (n, D, D) m^2, eq. 12 w/o Sigma_y."""
        self._check_fitted()
        n, k = phi.shape
        d = self.n_dims
        # cov[t, a, b] = sum_kl phi[t, k] phi[t, l] S[a, k, b, l] as one GEMM.
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(n, k * k)
        cov = self.weight_cov_.reshape(d, k, d, k).transpose(1, 3, 0, 2).reshape(k * k, d * d)
        return (outer @ cov).reshape(n, d, d)

    def mean_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Return mean positions at phases, (n, D) m (eq. 12)."""
        return self.mean_from_basis(self.basis(phases))

    def var_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Return per-coordinate variance at phases, (n, D) m^2."""
        blocks = self.cov_blocks_from_basis(self.basis(phases))
        return np.maximum(np.diagonal(blocks, axis1=1, axis2=2), 0.0)

    def cov_blocks(self, phases: ArrayLike, group_size: int = 3) -> NDArray[np.float64]:
        """Return per-point covariance blocks at phases, (n, D // g, g, g) m^2.

        ``group_size`` g (3 for xyz) must divide D; block ``[t, j]`` is point j (0 = elbow).
        """
        return self._group_blocks(self.cov_blocks_from_basis(self.basis(phases)), group_size)

    def _group_blocks(self, full: NDArray[np.float64], group_size: int) -> NDArray[np.float64]:
        if group_size < 1 or self.n_dims % group_size:
            msg = f'group_size: expected a divisor of n_dims={self.n_dims}, got {group_size}'
            raise ProMPError(msg)
        return group_blocks(full, group_size)

    def trajectory_basis(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Return the joint observation matrix of a roll-out, time-major, (n*D, D*K)."""
        phi = self.basis(phases)
        n = phi.shape[0]
        psi = np.zeros((n, self.n_dims, self.n_dims, self.n_basis))
        for d in range(self.n_dims):
            psi[:, d, d, :] = phi
        return psi.reshape(n * self.n_dims, self.n_weights)

    def cov_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        """Return the joint covariance of positions at phases, (n*D, n*D) m^2, time-major."""
        self._check_fitted()
        psi = self.trajectory_basis(phases)
        cov = psi @ self.weight_cov_ @ psi.T
        return 0.5 * (cov + cov.T)

    def rollout(self, phases: ArrayLike,
                group_size: int = 3) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return mean (n, D) m and per-point covariance blocks (n, G, g, g) m^2."""
        phi = self.basis(phases)
        return (self.mean_from_basis(phi),
                self._group_blocks(self.cov_blocks_from_basis(phi), group_size))

    def sample_trajectories(self, phases: ArrayLike, n_samples: int,
                            rng: np.random.Generator) -> NDArray[np.float64]:
        """Draw trajectories from ``N(mu_w, Sigma_w)``, (n_samples, n, D) m."""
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
        """Return the mean trajectory ``t_m`` over the mean duration (Sec. 4.3.3, IOC input).

        ``n_samples`` (>= 2) even samples: times (n_samples,) s from 0 to
        ``duration_mean_s_`` and positions (n_samples, D) m.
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

        ``Lambda = Sigma_w^-1 + H^T R^-1 H`` (D*K, D*K), ``eta = Sigma_w^-1 mu_w + H^T R^-1 y``
        (D*K,); O(m K^2) as ``H^T R^-1 H`` is block-diagonal. ``phi`` (m, K), ``positions_m``
        (m, len(dims)), ``noise_std_m`` (len(dims),).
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
        positions_m : array_like, shape (m, len(dims))
            m.
        dims : sequence of int, optional
            Observed coordinates; default all D.
        noise_std_m : float or sequence of float (D,), optional
            Default the ProMP's ``noise_std_m``.
        method : {'information', 'standard'}
            Same result: a (D*K)^2 Cholesky of the precision, or the gain form with the
            ``(m*len(dims))^2`` innovation covariance.

        Returns
        -------
        ProMP
            New, ``conditioned_`` True, same duration distribution.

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

        For a conditioning done elsewhere (the phase estimator), once per sample online: a
        shallow copy. ``mean`` (D*K,), ``cov`` (D*K, D*K) must be SPD (caller's duty).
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
        """Return ``log N(y | H mu_w, H Sigma_w H^T + R)`` (natural log) of observations.

        Information form, O((D*K)^3) for any m; arguments as in :meth:`condition_position`.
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
        """Return the JSON state: storage if learned, weight distribution if conditioned."""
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

    ``lam`` (D*K, D*K) and ``eta`` (D*K,), optionally with a leading batch axis C (e.g.
    candidate durations) shared by ``gram = sum phi phi^T`` (K, K) and ``proj = sum phi y^T``
    (K, len(dims)); ``inv_var`` is ``1 / sigma_d^2`` of the observed ``dims``.
    """
    n_weights = lam.shape[-1]
    n_dims = n_weights // n_basis
    batch = lam.shape[:-2]
    # One fancy-indexed add for all observed coordinates.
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
    """Return ``KL(p || q)`` (nats, >= 0) of the weight distributions of two ProMPs.

    Both fitted, same weight count; Fig. 10E compares each update with its predecessor.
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

    Converged once ``KL(new || previous) / (D*K)`` (per weight: the KL grows with the
    dimension) stayed below ``threshold`` (nats, > 0) for ``n_consecutive`` (>= 1) updates.
    ``kl_history_`` holds the total KL (nats) of each update.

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
        """Return the JSON state; the previous posterior is not included (persist it apart)."""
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
