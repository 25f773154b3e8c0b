"""The Bayes bound: the least error any estimator can reach from one reading.

For each reading, the posterior under a uniform prior on the domain and the
paper's noise model (each component N(E_i(p), (level |E_i(p)|)^2), no floor)
is summed on a fine grid. Its per-axis median has the least possible per-axis
MAE, its mean the least RMSE. The grid is a box around the true point wide
enough to hold the posterior (grown until the mass at its faces is
negligible, up to the whole domain), so it is independent of any solver.

This module is deliberately separate from efiln.solver: it is the reference
that the solver's answers are measured against.
"""

from __future__ import annotations

import numpy as np

from efiln import physics

GRID = 72  # points per axis of each reading's box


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


def posterior_estimates(layout, domain, truth, reading, level, half_width=8.0):
    """(median, mean, grown) for one reading; half_width in m to start the box."""
    lo_d, hi_d = np.asarray(domain.min), np.asarray(domain.max)
    half = np.full(3, half_width)
    while True:
        lo, hi = np.maximum(truth - half, lo_d), np.minimum(truth + half, hi_d)
        axes = [np.linspace(a, b, GRID) for a, b in zip(lo, hi, strict=False)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        e, _ = physics.field_stacked(layout, np.stack([gx, gy, gz]))
        logp = np.zeros_like(gx)
        for comp, measured in zip(e, reading, strict=False):
            s = level * np.abs(comp)
            logp += -0.5 * ((measured - comp) / s) ** 2 - np.log(s)
        post = np.exp(logp - logp.max())
        post /= post.sum()
        # Mass on the box's faces that are not the domain's own: grow if any.
        faces = []
        for axis in range(3):
            m = post.sum(axis=tuple(a for a in range(3) if a != axis))
            faces.append((m[0] if lo[axis] > lo_d[axis] else 0.0, m[-1] if hi[axis] < hi_d[axis] else 0.0))
        if max(max(f) for f in faces) < 1e-4 or np.all(half >= hi_d - lo_d):
            break
        half = np.where([max(f) >= 1e-4 for f in faces], half * 2, half)
    median, mean = [], []
    for axis in range(3):
        marginal = post.sum(axis=tuple(a for a in range(3) if a != axis))
        md, mn = _marginal_stats(axes[axis], marginal)
        median.append(md)
        mean.append(mn)
    return np.array(median), np.array(mean)


def bayes_bound(layout, domain, truth: np.ndarray, readings: np.ndarray, level: float) -> dict:
    """Per-axis MAE of the posterior median and RMSE of the posterior mean."""
    estimates = [posterior_estimates(layout, domain, t, r, level) for t, r in zip(truth, readings, strict=True)]
    medians = np.array([median for median, _ in estimates])
    means = np.array([mean for _, mean in estimates])
    return {
        "points": int(len(truth)),
        "mae": np.abs(medians - truth).mean(0).tolist(),
        "rmse": np.sqrt(((means - truth) ** 2).mean(0)).tolist(),
        "median_estimates": medians,
    }
