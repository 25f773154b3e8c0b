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

This module is deliberately separate from efiln.solver: it is the reference
that the solver's answers are measured against.
"""

from __future__ import annotations

import numpy as np

from efiln import physics

GRID = 72  # points per axis of each reading's box
DEPTH_SPREADS = 8.0  # with a depth, the box's z axis spans this many depth stds either side of it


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


def posterior_estimates(
    layout, domain, truth, reading, level, half_width=8.0, noise_floor=0.0, depth=None, depth_std=0.05
):
    """(median, mean) for one reading; half_width in m to start the box; depth: the measured z, or None."""
    lo_d, hi_d = np.asarray(domain.min), np.asarray(domain.max)
    half = np.full(3, half_width)
    if depth is not None:
        half[2] = np.inf  # z spans the depth's own window: the box grows in x and y only
    while True:
        lo, hi = np.maximum(truth - half, lo_d), np.minimum(truth + half, hi_d)
        if depth is not None:
            lo[2] = max(depth - DEPTH_SPREADS * depth_std, lo_d[2])
            hi[2] = min(depth + DEPTH_SPREADS * depth_std, hi_d[2])
        axes = [np.linspace(a, b, GRID) for a, b in zip(lo, hi, strict=False)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        e, _ = physics.field_stacked(layout, np.stack([gx, gy, gz]))
        logp = np.zeros_like(gx)
        for comp, measured in zip(e, reading, strict=False):
            s = np.sqrt((level * comp) ** 2 + noise_floor**2) if noise_floor > 0 else level * np.abs(comp)
            logp += -0.5 * ((measured - comp) / s) ** 2 - np.log(s)
        if depth is not None:
            logp += -0.5 * ((gz - depth) / depth_std) ** 2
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
    medians = np.array([median for median, _ in estimates])
    means = np.array([mean for _, mean in estimates])
    return {
        "points": int(len(truth)),
        "mae": np.abs(medians - truth).mean(0).tolist(),
        "rmse": np.sqrt(((means - truth) ** 2).mean(0)).tolist(),
        "median_estimates": medians,
    }
