"""How sure an answer is: the noise model, the Cramer-Rao bound and the posterior.

- The noise model is the paper's, sigma_i = level * |E_i|, floored at
  level * NOISE_FLOOR * |E| so a vanishing component does not pose as a
  perfect one.
- The Cramer-Rao covariance at a position comes from the Jacobian and that
  noise model; computed per unit relative noise (level 0), it scales by
  level^2.
- With noise stated, the posterior under a uniform prior on the domain is
  sampled by importance sampling from a widened Laplace Gaussian: its
  per-axis median (the estimator with the least per-axis MAE) and std.
- CHI2_GATE is the one chi-square gate of the project, shared by the solver
  (does a median explain its reading?) and the tracking filter (is a fix an
  outlier?).

Coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch axis last.
"""

from __future__ import annotations

import numpy as np

from efiln.kernels import cholesky, inverse3
from efiln.physics import Domain, Layout, field_stacked

# --- Tuning constants ------------------------------------------------------------
NOISE_FLOOR = 1e-3  # sigma_i >= level * NOISE_FLOOR * |E|
# Chi-square, 3 degrees of freedom, p = 0.001 (exactly 16.266; the solver's
# reference answers were recorded with 16.3).
CHI2_GATE = 16.3
POSTERIOR_SAMPLES = 192  # importance samples per row for the posterior median
PROPOSAL_SCALE = 1.6  # proposal = the Laplace Gaussian widened by this factor
MIN_EFFECTIVE_SAMPLES = 8  # fewer and a posterior median is not trusted
# Centred on the network's guess instead (a fallback, rows in corners where
# the domain cuts off most of the proposal), any in-domain median that
# explains the reading beats a twin outside: a thinner sample will do.
MIN_EFFECTIVE_SAMPLES_FALLBACK = 2
SAMPLE_SEED = 20251213  # the fixed standard-normal set: same input, same answer
# A guard this far below the total information keeps singular rows finite and
# positive (their std then reads ~1e6 x the well-observed ones: unobservable).
INFORMATION_GUARD = 1e-12

_EYE = np.eye(3)[:, :, None]


def sigma(e: np.ndarray, level: float, floor: float = NOISE_FLOOR) -> np.ndarray:
    """Per-component noise std (3, ...) of fields e (3, ...) at relative `level`.

    level 0 gives the std per unit relative noise.
    """
    magnitude = np.sqrt(np.einsum("i...,i...->...", e, e))
    scale = level if level > 0 else 1.0
    return scale * np.maximum(np.abs(e), floor * magnitude)


def fisher_covariance(layout: Layout, p: np.ndarray, level: float, floor: float = NOISE_FLOOR) -> np.ndarray:
    """Cramer-Rao covariance (3, 3, N) at positions p (3, N).

    level 0 gives the covariance per unit relative noise (scale by level^2).
    """
    e, jac = field_stacked(layout, p, jacobian=True)
    return covariance_from_jacobian(e, jac, level, floor)


def covariance_from_jacobian(e: np.ndarray, jac: np.ndarray, level: float, floor: float = NOISE_FLOOR) -> np.ndarray:
    """fisher_covariance from the field (3, N) and Jacobian (3, 3, N) already known at the positions."""
    jw = jac / sigma(e, level, floor)[:, None, :]
    info = np.einsum("kan,kbn->abn", jw, jw)
    info += _EYE * (np.einsum("iin->n", info) * INFORMATION_GUARD + 1e-300)
    return inverse3(info)


_STANDARD_SAMPLES: dict[int, np.ndarray] = {}


def standard_samples(count: int) -> np.ndarray:
    """A fixed antithetic set of standard-normal 3-vectors (3, K): same input, same answer."""
    if count not in _STANDARD_SAMPLES:
        half = np.random.default_rng(SAMPLE_SEED).standard_normal((3, count // 2))
        _STANDARD_SAMPLES[count] = np.concatenate([half, -half], axis=1)
    return _STANDARD_SAMPLES[count]


def chi_square(
    layout: Layout, p: np.ndarray, readings: np.ndarray, level: float, floor: float = NOISE_FLOOR
) -> np.ndarray:
    """Sum of squared normalized misfits of readings (3, N) at positions p (3, N)."""
    e, _ = field_stacked(layout, p)
    return np.sum(((e - readings) / sigma(e, level, floor)) ** 2, axis=0)


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per-row weighted median of (N, K) values with (N, K) weights summing to 1."""
    order = np.argsort(values, axis=-1)
    cum = np.cumsum(np.take_along_axis(weights, order, axis=-1), axis=-1)
    idx = np.argmax(cum >= 0.5, axis=-1)
    return np.take_along_axis(values, np.take_along_axis(order, idx[:, None], axis=-1), axis=-1)[:, 0]


def posterior_median(
    layout: Layout,
    domain: Domain,
    readings: np.ndarray,
    centre: np.ndarray,
    cov: np.ndarray,
    level: float,
    floor: float = NOISE_FLOOR,
    samples: int = POSTERIOR_SAMPLES,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis posterior median and std under a uniform prior on `domain`.

    readings, centre: (3, N); cov: (3, 3, N). Importance sampling from
    N(centre, PROPOSAL_SCALE^2 cov). Returns median (3, N), std (3, N) and
    the effective sample size (N,).
    """
    z = standard_samples(samples)
    chol = cholesky(cov)
    cand = np.stack(
        [
            centre[i][:, None] + PROPOSAL_SCALE * sum(chol[i, j][:, None] * z[j][None, :] for j in range(i + 1))
            for i in range(3)
        ]
    )  # (3, N, K)
    e, _ = field_stacked(layout, cand)
    s = sigma(e, level, floor)
    resid = (readings[:, :, None] - e) / s
    logw = -0.5 * np.sum(resid * resid, axis=0) - np.sum(np.log(s), axis=0) + 0.5 * np.sum(z * z, axis=0)
    lo, hi = np.asarray(domain.min)[:, None, None], np.asarray(domain.max)[:, None, None]
    inside = np.all((cand >= lo) & (cand <= hi), axis=0)
    logw = np.where(inside & np.isfinite(logw), logw, -np.inf)
    with np.errstate(invalid="ignore"):
        logw -= logw.max(axis=-1, keepdims=True)
        w = np.exp(logw)
        w /= w.sum(axis=-1, keepdims=True)
    median = np.stack([weighted_median(cand[a], w) for a in range(3)])
    mean = np.sum(w[None] * cand, axis=-1)
    std = np.sqrt(np.sum(w[None] * (cand - mean[:, :, None]) ** 2, axis=-1))
    return median, std, 1.0 / np.sum(w * w, axis=-1)
