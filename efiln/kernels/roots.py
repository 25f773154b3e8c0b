"""Each row's root, compiled: Levenberg-Marquardt and the Newton retry, one loop each.

A row's least squares has three field residuals (E_i(p) - m_i) w_i and,
where a depth is measured, a fourth, (z - z_measured) w_d. Without weights
(`Weights` None) every w_i is 1 / |m| and there is no depth row: the cost is
the squared relative misfit, whose minimum is the root of E(p) = m. A depth
weight of 0 is a row without a depth: it adds nothing to the cost or the
step, and the row is stepped as a plain one.

The loops are compiled with numba and hand-unrolled over the three axes: at
the batch sizes the service sees, numpy would spend its time dispatching
operations on tiny arrays. Their plain twins are in efiln.kernels.references.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.jit import inlined
from efiln.kernels.algebra import solve_symmetric_entries
from efiln.physics import Layout, compiled, loop_input, point_field, store_field

# Levenberg-Marquardt: steps start undamped; a rejected step brings damping in
# (from LM_DAMPING_START, times LM_DAMPING_UP per rejection), an accepted one
# eases it (divided by LM_DAMPING_DOWN). Past LM_DAMPING_LIMIT the row gives up.
LM_MAX_ITER = 50
LM_TOL = 1e-13  # a step below this, relative to |p|, ends the row
LM_DAMPING_START = 1e-4
LM_DAMPING_UP = 4.0
LM_DAMPING_DOWN = 3.0
LM_DAMPING_LIMIT = 1e10
EXACT_COST = 1e-30  # a squared relative misfit this small is an exact fit
NEWTON_ITERATIONS = 60  # plain Newton steps per start in the fallback


@dataclass(frozen=True)
class Weights:
    """The weights of each row's residuals.

    field (3, N): 1 / sigma_i of each component; depth (N,): the measured z;
    depth_weight (N,): 1 / z_std, 0 where a row has no depth.
    """

    field: np.ndarray
    depth: np.ndarray
    depth_weight: np.ndarray

    def repeat(self, count: int) -> Weights:
        """Each row `count` times over, in place (np.repeat along the batch axis)."""
        return Weights(*(np.repeat(a, count, axis=-1) for a in (self.field, self.depth, self.depth_weight)))

    def cost(self, e: np.ndarray, p: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """The weighted cost (N,) at positions p (3, N) with fields e (3, N) there; inf where not finite."""
        depth = np.where(self.depth_weight != 0, (p[2] - self.depth) * self.depth_weight, 0.0)
        cost = np.sum(((e - readings) * self.field) ** 2, axis=0) + depth**2
        return np.where(np.isfinite(cost), cost, np.inf)


def _loop_inputs(
    layout: Layout, readings, start, max_step, weights: Weights | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, float]:
    """The loops' first arguments: readings, weights, starts, the layout's arrays and the step cap.

    The weights go stacked (5, N): the field's three, the measured z and the
    depth weight; or None, relative weights and no depth. numba compiles each
    loop once for either, None pruning the weights' branches away.
    """
    stacked = None if weights is None else np.vstack([weights.field, weights.depth, weights.depth_weight])
    return (
        loop_input(readings),
        None if stacked is None else loop_input(stacked),
        loop_input(start),
        layout.positions,
        layout.coefficients,
        float(max_step),
    )


@inlined
def _row(readings, weights, n):
    """Row n's reading and weights, (mx, my, mz, wx, wy, wz, z_measured, w_d); w_d 0: no depth."""
    mx, my, mz = readings[0, n], readings[1, n], readings[2, n]
    if weights is None:
        w = 1.0 / np.sqrt(mx * mx + my * my + mz * mz)  # relative misfits: scale-free steps and costs
        return (mx, my, mz, w, w, w, 0.0, 0.0)
    if weights[4, n] == 0:
        return (mx, my, mz, weights[0, n], weights[1, n], weights[2, n], 0.0, 0.0)
    return (mx, my, mz, weights[0, n], weights[1, n], weights[2, n], weights[3, n], weights[4, n])


@inlined
def _cost(ex, ey, ez, z, row):
    """The weighted sum of squares of the row's residuals at a point with field (ex, ey, ez)."""
    mx, my, mz, wx, wy, wz, zm, wd = row
    cost = ((ex - mx) * wx) ** 2 + ((ey - my) * wy) ** 2 + ((ez - mz) * wz) ** 2
    if wd != 0:
        cost += ((z - zm) * wd) ** 2
    return cost


@inlined
def _step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, row, lam):
    """The step to subtract from the point: Gauss-Newton, Marquardt-damped by lam.

    Undamped and with no depth the system is square, and the step is
    Newton's, J^-1 (E - m), whatever the weights: solved from the symmetric
    Jacobian itself (scaled by wx), which the normal equations would square
    the conditioning of.
    """
    mx, my, mz, wx, wy, wz, zm, wd = row
    if lam == 0 and wd == 0:
        return solve_symmetric_entries(
            xx * wx, yy * wx, zz * wx, xy * wx, xz * wx, yz * wx, (ex - mx) * wx, (ey - my) * wx, (ez - mz) * wx
        )
    rx, ry, rz = (ex - mx) * wx, (ey - my) * wy, (ez - mz) * wz
    # The weighted Jacobian's field rows (J is symmetric: row i is column i); the depth row is (0, 0, wd).
    ax, bx, cx = wx * xx, wx * xy, wx * xz
    ay, by, cy = wy * xy, wy * yy, wy * yz
    az, bz, cz = wz * xz, wz * yz, wz * zz
    normal_zz, rhs_z = cx * cx + cy * cy + cz * cz, cx * rx + cy * ry + cz * rz
    if wd != 0:
        normal_zz += wd * wd
        rhs_z += wd * ((z - zm) * wd)
    k = 1.0 + lam
    return solve_symmetric_entries(
        (ax * ax + ay * ay + az * az) * k,
        (bx * bx + by * by + bz * bz) * k,
        normal_zz * k,
        ax * bx + ay * by + az * bz,
        ax * cx + ay * cy + az * cz,
        bx * cx + by * cy + bz * cz,
        ax * rx + ay * ry + az * rz,
        bx * rx + by * ry + bz * rz,
        rhs_z,
    )


@compiled
def _levenberg_marquardt_columns(
    readings, weights, start, positions, coefficients, max_step, max_iter, tol, p, e, jac, done
):
    for n in range(readings.shape[1]):
        row = _row(readings, weights, n)
        x, y, z = start[0, n], start[1, n], start[2, n]
        ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
        cost = _cost(ex, ey, ez, z, row)
        fitted = False
        # Undamped first (lam 0): damping any direction is costly where one is
        # weakly observed (near the paper's midplane the azimuth's curvature
        # is ~1e-6 of the others'). A step that fails brings the damping in.
        lam = 0.0
        for _ in range(max_iter if np.isfinite(cost) else 0):
            sx, sy, sz = _step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, row, lam)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            scale = min(1.0, max_step / size)
            tx, ty, tz = x - scale * sx, y - scale * sy, z - scale * sz
            trial = point_field(tx, ty, tz, positions, coefficients)
            trial_cost = _cost(trial[0], trial[1], trial[2], tz, row)
            better = trial_cost <= cost  # False for NaN; cost is finite, so inf is never better
            if better:
                x, y, z, cost = tx, ty, tz, trial_cost
                ex, ey, ez, xx, yy, zz, xy, xz, yz = trial
                lam /= LM_DAMPING_DOWN
            else:
                lam = max(lam * LM_DAMPING_UP, LM_DAMPING_START)
            fitted = (better and size <= tol * (1.0 + np.sqrt(tx * tx + ty * ty + tz * tz))) or cost <= EXACT_COST
            if fitted or lam > LM_DAMPING_LIMIT:
                break
        p[0, n], p[1, n], p[2, n] = x, y, z
        store_field(e, jac, n, ex, ey, ez, xx, yy, zz, xy, xz, yz)
        done[n] = fitted


def levenberg_marquardt(
    layout: Layout,
    readings: np.ndarray,
    start: np.ndarray,
    max_step: float,
    weights: Weights | None = None,
    max_iter: int = LM_MAX_ITER,
    tol: float = LM_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The least squares of each column's residuals, by Levenberg-Marquardt.

    readings, start: (3, N); weights: as the module says (None: relative,
    no depth: the root of E(p) = m). Steps are capped at `max_step` metres,
    so a column cannot leap off into the far field, where the misfit
    flattens out. The relative weighting has the same root as the noise
    model's and a far better-conditioned path to it. A column stops when its
    step is below `tol` relative, its fit exact, or its damping past
    LM_DAMPING_LIMIT. Returns positions (3, N), a converged mask, and the
    field (3, N) and Jacobian (3, 3, N) at the positions.
    """
    n = readings.shape[1]
    p, e, jac, converged = np.empty((3, n)), np.empty((3, n)), np.empty((3, 3, n)), np.empty(n, dtype=bool)
    _levenberg_marquardt_columns(
        *_loop_inputs(layout, readings, start, max_step, weights),
        int(max_iter),
        float(tol),
        p,
        e,
        jac,
        converged,
    )
    return p, converged, e, jac


@compiled
def _newton_columns(readings, weights, start, positions, coefficients, max_step, steps, best):
    for n in range(readings.shape[1]):
        row = _row(readings, weights, n)
        x, y, z = start[0, n], start[1, n], start[2, n]
        bx, by, bz, best_cost = x, y, z, np.inf
        for _ in range(steps):
            ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
            cost = _cost(ex, ey, ez, z, row)
            if cost < best_cost:
                bx, by, bz, best_cost = x, y, z, cost
            sx, sy, sz = _step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, row, 0.0)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            if np.isfinite(size):
                scale = min(1.0, max_step / size)
                x, y, z = x - scale * sx, y - scale * sy, z - scale * sz
            else:  # a singular step: back to the best
                x, y, z = bx, by, bz
        best[0, n], best[1, n], best[2, n] = bx, by, bz


def newton_best(
    layout: Layout,
    readings: np.ndarray,
    start: np.ndarray,
    max_step: float,
    weights: Weights | None = None,
    iterations: int = NEWTON_ITERATIONS,
) -> np.ndarray:
    """Undamped steps (capped at `max_step`) on each column's least squares, keeping its best iterate.

    The fallback for columns LM could not finish: near a weakly observed
    direction the Newton path is not monotone in the misfit (LM would reject
    its good steps and crawl), yet it lands on the root in a few steps.
    Returns the best positions (3, N).
    """
    best = np.empty((3, readings.shape[1]))
    _newton_columns(
        *_loop_inputs(layout, readings, start, max_step, weights),
        int(iterations),
        best,
    )
    return best
