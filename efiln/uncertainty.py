"""How sure an answer is: the noise model, the Cramer-Rao bound and the posterior.

- The noise model is the paper's, sigma_i = level * |E_i|, guarded at
  level * RELATIVE_GUARD * |E| so a vanishing component does not pose as a
  perfect one; with a sensor's absolute noise floor f (V/m),
  sigma_i^2 = (level * |E_i|)^2 + f^2.
- The Cramer-Rao covariance at a position comes from the Jacobian and that
  noise model; with no floor and no depth it is computed per unit relative
  noise (level 0) and scales by level^2. A depth measured with std z_std
  adds 1 / z_std^2 to the information on the z axis.
- With noise stated, the posterior under a uniform prior on the domain is
  sampled by importance sampling from a widened Laplace Gaussian: its
  per-axis median (the estimator with the least per-axis MAE) and std. A
  measured depth multiplies the likelihood by its Gaussian.
- CHI2_GATE is the one chi-square gate of the project, shared by the solver
  (does a median explain its reading?) and the tracking filter (is a fix an
  outlier?); CHI2_GATE_DEPTH is the same p = 0.001 with a depth's fourth
  degree of freedom.

Coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch axis last.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.kernels import cholesky, inverse3
from efiln.physics import Domain, Layout, field_stacked

# --- Tuning constants ------------------------------------------------------------
RELATIVE_GUARD = 1e-3  # sigma_i >= level * RELATIVE_GUARD * |E| (not a sensor's floor: that is noise_floor)
# The chi-square quantiles at p = 0.001, scipy.stats.chi2.ppf(0.999, dof):
# 3 degrees of freedom (the field's components), and 4 (with a depth). The
# core does not import scipy; tests/core/test_uncertainty.py checks them.
CHI2_GATE = 16.266236196238129
CHI2_GATE_DEPTH = 18.46682695290317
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


@dataclass(frozen=True)
class Depth:
    """Measured local z (N,) of some rows, with its std (N,) in m: every row of it has one."""

    z: np.ndarray
    std: np.ndarray

    def rows(self, index) -> Depth:
        return Depth(self.z[index], self.std[index])

    @property
    def information(self) -> np.ndarray:
        """1 / std^2: what the depth adds to the information on the z axis (0 where a row's z is NaN)."""
        return np.where(np.isfinite(self.z), 1.0 / (self.std * self.std), 0.0)

    def miss(self, z: np.ndarray) -> np.ndarray:
        """|z - z_measured| / std (N,) of positions' z; 0 where a row's z is NaN (no depth to miss)."""
        return np.where(np.isfinite(self.z), np.abs(z - self.z) / self.std, 0.0)


def sigma(e: np.ndarray, level: float, guard: float = RELATIVE_GUARD, noise_floor: float = 0.0) -> np.ndarray:
    """Per-component noise std (3, ...) of fields e (3, ...) at relative `level`.

    With no noise_floor, level 0 gives the std per unit relative noise. With
    a noise_floor (V/m), sigma_i = sqrt((level |E_i|)^2 + noise_floor^2) at
    the level as stated, 0 included (a floor alone).
    """
    magnitude = np.sqrt(np.einsum("i...,i...->...", e, e))
    if noise_floor > 0:
        relative = level * np.maximum(np.abs(e), guard * magnitude)
        return np.sqrt(relative * relative + noise_floor * noise_floor)
    scale = level if level > 0 else 1.0
    return scale * np.maximum(np.abs(e), guard * magnitude)


def fisher_covariance(
    layout: Layout,
    p: np.ndarray,
    level: float,
    guard: float = RELATIVE_GUARD,
    noise_floor: float = 0.0,
    depth_information: np.ndarray | None = None,
) -> np.ndarray:
    """Cramer-Rao covariance (3, 3, N) at positions p (3, N).

    With no noise_floor, level 0 gives the covariance per unit relative noise
    (scale by level^2). depth_information (N,): 1 / z_std^2 where a row's
    depth is measured, 0 where not.
    """
    e, jac = field_stacked(layout, p, jacobian=True)
    return covariance_from_jacobian(e, jac, level, guard, noise_floor, depth_information)


def covariance_from_precision(
    jac: np.ndarray, precision: np.ndarray, depth_information: np.ndarray | None = None
) -> np.ndarray:
    """The Cramer-Rao covariance (3, 3, N) of readings whose noise has a full covariance, its inverse
    `precision` (3, 3, N) known (a body-frame reading's, efiln.attitude): (J^T P J + depth)^-1."""
    info = np.einsum("kan,kln,lbn->abn", jac, precision, jac)
    if depth_information is not None:
        info[2, 2] += depth_information
    info += _EYE * (np.einsum("iin->n", info) * INFORMATION_GUARD + 1e-300)
    return inverse3(info)


def covariance_from_jacobian(
    e: np.ndarray,
    jac: np.ndarray,
    level: float,
    guard: float = RELATIVE_GUARD,
    noise_floor: float = 0.0,
    depth_information: np.ndarray | None = None,
) -> np.ndarray:
    """fisher_covariance from the field (3, N) and Jacobian (3, 3, N) already known at the positions."""
    jw = jac / sigma(e, level, guard, noise_floor)[:, None, :]
    info = np.einsum("kan,kbn->abn", jw, jw)
    if depth_information is not None:
        info[2, 2] += depth_information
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
    layout: Layout,
    p: np.ndarray,
    readings: np.ndarray,
    level: float,
    guard: float = RELATIVE_GUARD,
    noise_floor: float = 0.0,
    depth: Depth | None = None,
    precision: np.ndarray | None = None,
) -> np.ndarray:
    """Sum of squared normalized misfits of readings (3, N) at positions p (3, N), and of the depth if given.

    precision (3, 3, N): the inverse of each reading's full noise covariance, instead of the noise model."""
    e, _ = field_stacked(layout, p)
    if precision is None:
        total = np.sum(((e - readings) / sigma(e, level, guard, noise_floor)) ** 2, axis=0)
    else:
        total = quadratic(precision, e - readings)
    if depth is not None:
        total = total + ((p[2] - depth.z) / depth.std) ** 2
    return total


def quadratic(precision: np.ndarray, r: np.ndarray) -> np.ndarray:
    """r^T P r of vectors r (3, ...) with symmetric P (3, 3, ...), its six entries summed out (an einsum
    over three operands costs several times as much)."""
    r0, r1, r2 = r
    return (
        precision[0, 0] * r0 * r0
        + precision[1, 1] * r1 * r1
        + precision[2, 2] * r2 * r2
        + 2.0 * (precision[0, 1] * r0 * r1 + precision[0, 2] * r0 * r2 + precision[1, 2] * r1 * r2)
    )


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
    guard: float = RELATIVE_GUARD,
    samples: int = POSTERIOR_SAMPLES,
    noise_floor: float = 0.0,
    depth: Depth | None = None,
    precision: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis posterior median and std under a uniform prior on `domain`.

    readings, centre: (3, N); cov: (3, 3, N). Importance sampling from
    N(centre, PROPOSAL_SCALE^2 cov); a measured depth multiplies the
    likelihood by N(z; depth.z, depth.std^2). precision (3, 3, N): the
    inverse of each reading's full noise covariance (constant per reading),
    instead of the noise model. Returns median (3, N), std (3, N) and the
    effective sample size (N,).
    """
    cand, w = posterior_samples(
        layout, domain, readings, centre, cov, level, guard, samples, noise_floor, depth, precision
    )
    return posterior_summary(cand, w)


def posterior_summary(cand: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis median (3, N), std (3, N) and effective sample size (N,) of weighted samples (3, N, K)."""
    median = np.stack([weighted_median(cand[a], w) for a in range(3)])
    mean = np.sum(w[None] * cand, axis=-1)
    std = np.sqrt(np.sum(w[None] * (cand - mean[:, :, None]) ** 2, axis=-1))
    return median, std, 1.0 / np.sum(w * w, axis=-1)


def posterior_samples(
    layout: Layout,
    domain: Domain,
    readings: np.ndarray,
    centre: np.ndarray,
    cov: np.ndarray,
    level: float,
    guard: float = RELATIVE_GUARD,
    samples: int = POSTERIOR_SAMPLES,
    noise_floor: float = 0.0,
    depth: Depth | None = None,
    precision: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """posterior_median's importance samples (3, N, K) and their normalized weights (N, K)."""
    z = standard_samples(samples)
    chol = cholesky(cov)
    cand = np.stack(
        [
            centre[i][:, None] + PROPOSAL_SCALE * sum(chol[i, j][:, None] * z[j][None, :] for j in range(i + 1))
            for i in range(3)
        ]
    )  # (3, N, K)
    e, _ = field_stacked(layout, cand)
    if precision is None:
        s = sigma(e, level, guard, noise_floor)
        resid = (readings[:, :, None] - e) / s
        logw = -0.5 * np.sum(resid * resid, axis=0) - np.sum(np.log(s), axis=0) + 0.5 * np.sum(z * z, axis=0)
    else:
        logw = -0.5 * quadratic(precision[:, :, :, None], readings[:, :, None] - e) + 0.5 * np.sum(z * z, axis=0)
    if depth is not None:
        logw -= 0.5 * ((cand[2] - depth.z[:, None]) / depth.std[:, None]) ** 2
    lo, hi = np.asarray(domain.min)[:, None, None], np.asarray(domain.max)[:, None, None]
    inside = np.all((cand >= lo) & (cand <= hi), axis=0)
    logw = np.where(inside & np.isfinite(logw), logw, -np.inf)
    with np.errstate(invalid="ignore"):
        logw -= logw.max(axis=-1, keepdims=True)
        w = np.exp(logw)
        w /= w.sum(axis=-1, keepdims=True)
    return cand, w
