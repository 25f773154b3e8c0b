"""The Bayes bound: the least error any estimator can reach from one reading.

For each reading, the posterior under a uniform prior on the domain and the
paper's noise model (each component N(E_i(p), (level |E_i(p)|)^2), no
relative guard; with a sensor's noise floor f, variance (level |E_i|)^2 + f^2)
is summed on a fine grid. With a measured depth z_m of std z_std the
likelihood gains N(z; z_m, z_std^2), and the grid's z axis spans
z_m +- DEPTH_SPREADS z_std, where all of that mass lies. Its per-axis median has the least possible per-axis
MAE, its mean the least RMSE. The grid is a box around the true point wide
enough to hold the posterior (grown until the mass at its faces is
negligible, up to the whole domain), so it is independent of any solver.

Body-frame readings (`body_bayes_bound`): the reading m_s is in the sensor's
frame, c(p, a) = R(a)^T E(p) with R = R_ln R_nb(a) R_mount (efiln.attitude's
conventions), each channel N(c_i, (level |c_i|)^2 + f^2). The true attitude a
is unknown: given the stated one a_s with error std s, its posterior is
N(a_s, diag s^2) (the true attitude's prior flat; with `tilt_limit`, zero
where the true roll or pitch would lie beyond it, as the readings were drawn).
The likelihood of each grid point is the exact marginal over that attitude
error, not its first-order linearization: the average of the per-channel
likelihood over a fixed set of K attitude draws a_s + s * d_k
(`attitude_draws`: a low-discrepancy set of standard-normal d_k, taken with
their negatives, the same for every grid point and every reading). Its error
is the quadrature's alone and shrinks as K grows (docs/benchmarks.md gives
the bound at several K).

This module is deliberately separate from efiln.solver: it is the reference
that the solver's answers are measured against.
"""

from __future__ import annotations

from collections.abc import Callable
from statistics import NormalDist

import numba
import numpy as np

from efiln import physics
from efiln.attitude import Attitude

GRID = 72  # points per axis of each reading's box
DEPTH_SPREADS = 8.0  # with a depth, the box's z axis spans this many depth stds either side of it
ATTITUDE_DRAWS = 64  # K: attitude draws the body-frame likelihood is averaged over
# A body-frame reading's box is first grown on a coarse grid, to a stricter face mass; the posterior is
# then summed on a grid FINE_FACTOR times finer, at the points within SUPPORT_NATS of the coarse peak.
COARSE_GRID, COARSE_FACE, FINE_FACTOR, SUPPORT_NATS = 24, 2e-5, 2, 30.0
# Roberts' R3 sequence (the generalized golden ratio for three dimensions): low discrepancy at any K.
_PHI3 = 1.2207440846057596
R3 = np.array([_PHI3**-1, _PHI3**-2, _PHI3**-3])

LogLikelihood = Callable[[np.ndarray], np.ndarray]  # E on the grid (3, G, G, G) -> log-likelihood (G, G, G)


def _marginal_stats(axis_values: np.ndarray, mass: np.ndarray) -> tuple[float, float]:
    """Median and mean of a 1-D marginal on a regular grid.

    Each node's mass is spread evenly over its cell, so the median is
    interpolated inside the cell where the cumulative mass crosses 1/2.
    """
    step = axis_values[1] - axis_values[0]
    cum = np.cumsum(mass)
    i = int(np.searchsorted(cum, 0.5))
    below = cum[i - 1] if i > 0 else 0.0
    median = axis_values[i] - step / 2 + step * (0.5 - below) / max(mass[i], 1e-300)
    return float(median), float(np.sum(axis_values * mass))


def _grown_box(layout, domain, truth, loglik: LogLikelihood, half, depth, depth_std, grid, face=1e-4):
    """The posterior exp(loglik) (times the depth's likelihood) on a grid^3 box around truth, its half widths
    `half` (m) doubled where its faces hold mass until they hold none: (half, axes, posterior)."""
    lo_d, hi_d = np.asarray(domain.min), np.asarray(domain.max)
    half = np.array(half, dtype=np.float64)
    if depth is not None:
        half[2] = np.inf  # z spans the depth's own window: the box grows in x and y only
    while True:
        lo, hi = np.maximum(truth - half, lo_d), np.minimum(truth + half, hi_d)
        if depth is not None:
            lo[2] = max(depth - DEPTH_SPREADS * depth_std, lo_d[2])
            hi[2] = min(depth + DEPTH_SPREADS * depth_std, hi_d[2])
        axes = [np.linspace(a, b, grid) for a, b in zip(lo, hi, strict=False)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        e, _ = physics.field_stacked(layout, np.stack([gx, gy, gz]))
        logp = loglik(e)
        if depth is not None:
            logp = logp - 0.5 * ((gz - depth) / depth_std) ** 2
        post = np.exp(logp - logp.max())
        post /= post.sum()
        grow = _heavy_faces(post, lo, hi, domain, face)
        if not grow.any() or np.all(half >= hi_d - lo_d):
            return half, axes, post
        half = np.where(grow, half * 2, half)


def _heavy_faces(post, lo, hi, domain, face) -> np.ndarray:
    """(3,) bool: the axes along which a face of the box that is not the domain's own holds `face` mass."""
    lo_d, hi_d = np.asarray(domain.min), np.asarray(domain.max)
    grow = np.zeros(3, dtype=bool)
    for axis in range(3):
        m = post.sum(axis=tuple(a for a in range(3) if a != axis))
        grow[axis] = max(m[0] if lo[axis] > lo_d[axis] else 0.0, m[-1] if hi[axis] < hi_d[axis] else 0.0) >= face
    return grow


def _estimates(axes, post) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (median, mean) of a posterior on a grid."""
    median, mean = [], []
    for axis in range(3):
        marginal = post.sum(axis=tuple(a for a in range(3) if a != axis))
        md, mn = _marginal_stats(axes[axis], marginal)
        median.append(md)
        mean.append(mn)
    return np.array(median), np.array(mean)


def posterior_estimates(
    layout, domain, truth, reading, level, half_width=8.0, noise_floor=0.0, depth=None, depth_std=0.05
):
    """(median, mean) for one reading; half_width in m to start the box; depth: the measured z, or None."""

    def loglik(e: np.ndarray) -> np.ndarray:
        logp = np.zeros(e.shape[1:])
        for comp, measured in zip(e, reading, strict=False):
            s = np.sqrt((level * comp) ** 2 + noise_floor**2) if noise_floor > 0 else level * np.abs(comp)
            logp += -0.5 * ((measured - comp) / s) ** 2 - np.log(s)
        return logp

    _, axes, post = _grown_box(layout, domain, truth, loglik, np.full(3, half_width), depth, depth_std, GRID)
    return _estimates(axes, post)


def _summary(truth: np.ndarray, estimates: list) -> dict:
    medians = np.array([median for median, _ in estimates])
    means = np.array([mean for _, mean in estimates])
    return {
        "points": int(len(truth)),
        "mae": np.abs(medians - truth).mean(0).tolist(),
        "rmse": np.sqrt(((means - truth) ** 2).mean(0)).tolist(),
        "median_estimates": medians,
    }


def bayes_bound(
    layout,
    domain,
    truth: np.ndarray,
    readings: np.ndarray,
    level: float,
    noise_floor: float = 0.0,
    z: np.ndarray | None = None,
    z_std: float = 0.05,
) -> dict:
    """Per-axis MAE of the posterior median and RMSE of the posterior mean.

    noise_floor: the sensor's absolute floor (V/m); z: (N,) measured depths of std z_std (m), or None.
    """
    depths = [None] * len(truth) if z is None else list(z)
    estimates = [
        posterior_estimates(layout, domain, t, r, level, noise_floor=noise_floor, depth=d, depth_std=z_std)
        for t, r, d in zip(truth, readings, depths, strict=True)
    ]
    return _summary(truth, estimates)


def attitude_draws(count: int = ATTITUDE_DRAWS) -> np.ndarray:
    """(count, 3) standard-normal draws, the R3 sequence through the normal quantile, each with its negative
    (so the set's mean is 0 and its distribution symmetric); count even."""
    if count < 2 or count % 2:
        raise ValueError("attitude draws come in pairs: an even count >= 2")
    u = np.mod(0.5 + np.outer(np.arange(1, count // 2 + 1), R3), 1.0)
    quantile = NormalDist().inv_cdf
    half = np.array([[quantile(v) for v in row] for row in u])
    return np.concatenate([half, -half])


@numba.njit(parallel=True, nogil=True, cache=True)
def _marginal_loglik(e, keep, m, rt, logw, level, floor2):  # pragma: no cover - compiled
    """log sum_k w_k L_k(p) for each column p of e (3, G): L_k the per-channel likelihood of the sensor-frame
    reading m given c = rt[k] @ E(p); a running log-sum-exp over k, so one exponential a draw."""
    out = np.empty(e.shape[1])
    for j in numba.prange(e.shape[1]):
        if not keep[j]:
            out[j] = -np.inf
            continue
        e0, e1, e2 = e[0, j], e[1, j], e[2, j]
        best, total = -np.inf, 0.0
        for k in range(rt.shape[0]):
            quad, prod = 0.0, 1.0
            for i in range(3):
                c = rt[k, i, 0] * e0 + rt[k, i, 1] * e1 + rt[k, i, 2] * e2
                s2 = level * level * c * c + floor2
                r = m[i] - c
                quad += r * r / s2
                prod *= s2
            if not prod > 0.0 or not np.isfinite(logw[k]):
                continue
            ll = logw[k] - 0.5 * quad - 0.5 * np.log(prod)
            if ll > best:
                total = total * np.exp(best - ll) + 1.0
                best = ll
            else:
                total += np.exp(ll - best)
        out[j] = best + np.log(total) if total > 0.0 else -np.inf
    return out


def _body_loglik(reading, attitude: Attitude, level, noise_floor, draws, tilt_limit):
    """log of the per-channel likelihood averaged over the attitude draws a_s + std * draws (K, 3), as a
    function of E on a grid (3, ...) and a mask of the points to sum (the others: -inf)."""
    spread = attitude.std[0]
    offsets = np.zeros((1, 3)) if not spread.any() else draws * spread  # an exact attitude needs one draw
    radians = attitude.radians[0] + offsets
    logw = np.zeros(len(radians))
    if tilt_limit is not None:
        beyond = np.any(np.abs(radians[:, :2]) > tilt_limit, axis=1)
        if not beyond.all():  # a stated tilt so far past the limit that every draw is beyond it: no limit
            logw[beyond] = -np.inf
    moved = Attitude(radians, np.zeros_like(radians), attitude.mount, attitude.heading_deg)
    rt = np.ascontiguousarray(np.swapaxes(moved.rotation(), 1, 2))  # c = R^T E, sensor from layout
    m = np.ascontiguousarray(reading, dtype=np.float64)

    def loglik(e: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        flat = np.ascontiguousarray(e.reshape(3, -1))
        keep = np.ones(flat.shape[1], dtype=bool) if mask is None else np.ascontiguousarray(mask.reshape(-1))
        out = _marginal_loglik(flat, keep, m, rt, logw, float(level), float(noise_floor) ** 2)
        return out.reshape(e.shape[1:])

    return loglik


def _support(post: np.ndarray) -> np.ndarray:
    """The fine grid's points to sum, from a coarse posterior: those in a coarse cell beside a node within
    SUPPORT_NATS of its peak (the rest holds under exp(-SUPPORT_NATS) of the peak's density)."""
    near = post > np.exp(-SUPPORT_NATS) * post.max()
    padded = np.pad(near, 1)
    n = near.shape[0]
    grown = np.zeros_like(near)
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                grown |= padded[dx : dx + n, dy : dy + n, dz : dz + n]
    fine = np.arange(FINE_FACTOR * (n - 1) + 1)
    index = np.minimum(fine // FINE_FACTOR, n - 1), np.minimum(-(-fine // FINE_FACTOR), n - 1)
    for axis in range(3):
        grown = np.take(grown, index[0], axis=axis) | np.take(grown, index[1], axis=axis)
    return grown


def body_posterior_estimates(layout, domain, truth, reading, attitude: Attitude, level, draws, noise_floor, tilt_limit):
    """(median, mean) for one sensor-frame reading with its stated attitude (a one-row Attitude); draws:
    (K, 3) standard-normal attitude draws (`attitude_draws`); tilt_limit: radians, or None.

    With an attitude error, the box is grown on a coarse grid (COARSE_GRID, a stricter test of its faces,
    whose slabs are thicker), then the posterior summed on a grid FINE_FACTOR times finer that holds the
    coarse one's nodes, at the points near the coarse mass (`_support`): where the rest would hold mass,
    the box grows again. With an exact attitude (one draw), on the layout-frame bound's grid and box."""
    loglik = _body_loglik(reading, attitude, level, noise_floor, draws, tilt_limit)
    half = np.full(3, 8.0)
    if not attitude.std.any():  # one draw: as cheap as the layout-frame bound, summed as it is
        _, axes, post = _grown_box(layout, domain, truth, loglik, half, None, 0.05, GRID)
        return _estimates(axes, post)
    while True:
        half, coarse_axes, coarse = _grown_box(
            layout, domain, truth, loglik, half, None, 0.05, COARSE_GRID, COARSE_FACE
        )
        axes = [np.linspace(a[0], a[-1], FINE_FACTOR * (COARSE_GRID - 1) + 1) for a in coarse_axes]
        e, _ = physics.field_stacked(layout, np.stack(np.meshgrid(*axes, indexing="ij")))
        logp = loglik(e, _support(coarse))
        post = np.exp(logp - logp.max())
        post /= post.sum()
        grow = _heavy_faces(post, [a[0] for a in axes], [a[-1] for a in axes], domain, 1e-4)
        if not grow.any() or np.all(half >= np.asarray(domain.max) - np.asarray(domain.min)):
            return _estimates(axes, post)
        half = np.where(grow, half * 2, half)


def body_bayes_bound(
    layout,
    domain,
    truth: np.ndarray,
    readings: np.ndarray,
    attitude: Attitude,
    level: float,
    noise_floor: float = 0.0,
    draws: int = ATTITUDE_DRAWS,
    tilt_limit_deg: float | None = None,
) -> dict:
    """The bound for sensor-frame readings (N, 3) with their stated attitude (N rows, each its std): the
    attitude error integrated over `draws` draws; tilt_limit_deg: the true roll and pitch's bound, or None."""
    unit = attitude_draws(draws)
    limit = None if tilt_limit_deg is None else np.radians(tilt_limit_deg)
    estimates = [
        body_posterior_estimates(layout, domain, t, r, attitude.rows([i]), level, unit, noise_floor, limit)
        for i, (t, r) in enumerate(zip(truth, readings, strict=True))
    ]
    return {**_summary(truth, estimates), "draws": int(draws), "grid": FINE_FACTOR * (COARSE_GRID - 1) + 1}
