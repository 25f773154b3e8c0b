"""The solver's compiled loops and its 3x3 algebra, each beside a plain reference.

Coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch axis last.
The loops that step each row (Levenberg-Marquardt, Newton, flags) are
compiled with numba and hand-unrolled over the three axes: at the batch
sizes the service sees, numpy would spend its time dispatching operations on
tiny arrays (see docs/benchmarks.md). They are the fast path; the solver
calls nothing else.

Each compiled kernel has a `*_reference` twin below it: the same algorithm
written the way one would first write it (one row at a time, matrices and
np.linalg), slow and meant to be read. tests/core/test_kernels.py holds the
compiled kernels to them.
"""

from __future__ import annotations

import numpy as np

from efiln.physics import Layout, compiled, field_stacked, loop_input, point_field, store_field

# --- Tuning constants (read by the compiled loops and their references alike) ---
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
# Flags. A direction is unobservable where 5 % noise would leave more than a
# quarter of the domain's span uncertain along it: std per unit noise > 5 x span.
UNOBSERVABLE_STD_PER_NOISE = 5.0
AZIMUTH_SHARE = 0.8  # share of the variance along the azimuth to name it so
RESIDUAL_LIMIT = 1e-6  # relative residual beyond this + RESIDUAL_NOISE_MULTIPLE x the stated noise flags a reading
RESIDUAL_NOISE_MULTIPLE = 5
# The unobservability test reads a covariance per unit relative noise at this
# reference level (UNOBSERVABLE_STD_PER_NOISE x FLAG_NOISE = a quarter of the
# span); a floor or a depth, which do not scale with the level, enter at it.
FLAG_NOISE = 0.05
# A reading whose magnitude is below this many noise floors is flagged
# below-noise-floor. Each component then has sigma >= floor, so the vector's
# noise is ~sqrt(3) floor: at 4 floors its direction is uncertain by ~25 deg,
# and a true field at (or below) the floor reads |m| < 4 floors 99.4 % of the
# time (|m|^2 / floor^2 is noncentral chi-square, 3 dof, lambda <= 1).
BELOW_FLOOR_MULTIPLE = 4.0
# Bit b of a row's flag code stands for FLAG_NAMES[b]; new flags go at the end.
FLAG_NAMES = (
    "not-converged",
    "azimuth-unobservable",
    "poorly-conditioned",
    "out-of-domain",
    "inconsistent-reading",
    "below-noise-floor",
)


# --- 3x3 algebra ---------------------------------------------------------------

# Cyclic index arrays: cofactor (i, j) = A[i+1, j+1] A[i+2, j+2] - A[i+1, j+2] A[i+2, j+1].
_R1 = np.repeat(((np.arange(3) + 1) % 3)[:, None], 3, axis=1)
_R2 = np.repeat(((np.arange(3) + 2) % 3)[:, None], 3, axis=1)
_C1, _C2 = _R1.T, _R2.T


def inverse3(a: np.ndarray) -> np.ndarray:
    """Inverses of 3x3 matrices stacked (3, 3, N), by cofactors; inf/NaN where singular."""
    cof = a[_R1, _C1] * a[_R2, _C2] - a[_R1, _C2] * a[_R2, _C1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return cof.transpose(1, 0, 2) / np.einsum("jn,jn->n", a[0], cof[0])


def diagonal(a: np.ndarray) -> np.ndarray:
    """The diagonals (3, N) of 3x3 matrices stacked (3, 3, N)."""
    return np.einsum("iin->in", a)


def cholesky(cov: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Lower Cholesky factors of (3, 3, N) SPD matrices, as a dict (i, j) -> (N,).

    Pivots that rounding drives below zero are clipped to zero rather than
    made NaN.
    """
    a, b, c, d, e, f = cov[0, 0], cov[1, 1], cov[2, 2], cov[0, 1], cov[0, 2], cov[1, 2]
    l00 = np.sqrt(a)
    l10, l20 = d / l00, e / l00
    l11 = np.sqrt(np.maximum(b - l10 * l10, 0))
    l21 = (f - l20 * l10) / l11
    l22 = np.sqrt(np.maximum(c - l20 * l20 - l21 * l21, 0))
    return {(0, 0): l00, (1, 0): l10, (2, 0): l20, (1, 1): l11, (2, 1): l21, (2, 2): l22}


@compiled
def _solve_symmetric(xx, yy, zz, xy, xz, yz, vx, vy, vz):
    """x with A x = v for the symmetric 3x3 A given by its six entries, by
    cofactors; inf/NaN where A is singular."""
    c00, c11, c22 = yy * zz - yz * yz, xx * zz - xz * xz, xx * yy - xy * xy
    c01, c02, c12 = xz * yz - xy * zz, xy * yz - yy * xz, xy * xz - xx * yz
    det = xx * c00 + xy * c01 + xz * c02
    return (
        (c00 * vx + c01 * vy + c02 * vz) / det,
        (c01 * vx + c11 * vy + c12 * vz) / det,
        (c02 * vx + c12 * vy + c22 * vz) / det,
    )


def solve_symmetric(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The compiled solve of one symmetric 3x3 system a (3, 3) x = v (3,), from Python."""
    return np.array(_solve_symmetric(a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2], v[0], v[1], v[2]))


def solve_symmetric_reference(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """solve_symmetric by LAPACK; NaN where a is exactly singular."""
    try:
        return np.linalg.solve(a, v)
    except np.linalg.LinAlgError:
        return np.full(3, np.nan)


# --- Levenberg-Marquardt -------------------------------------------------------


@compiled
def _levenberg_marquardt_columns(
    readings, start, positions, coefficients, max_step, max_iter, tol, p, e, jac, converged
):
    for n in range(readings.shape[1]):
        mx, my, mz = readings[0, n], readings[1, n], readings[2, n]
        w = 1.0 / np.sqrt(mx * mx + my * my + mz * mz)  # relative misfits: scale-free steps and costs
        x, y, z = start[0, n], start[1, n], start[2, n]
        ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
        cost = ((ex - mx) * w) ** 2 + ((ey - my) * w) ** 2 + ((ez - mz) * w) ** 2
        fitted = False
        # Plain Newton first (lam 0): damping any direction is costly where
        # one is weakly observed (near the paper's midplane the azimuth's
        # curvature is ~1e-6 of the others'). A step that fails brings the
        # damping in.
        lam = 0.0
        for _ in range(max_iter if np.isfinite(cost) else 0):
            rx, ry, rz = (ex - mx) * w, (ey - my) * w, (ez - mz) * w
            a, b, c, d, f, g = xx * w, yy * w, zz * w, xy * w, xz * w, yz * w  # the weighted Jacobian
            if lam > 0:  # Gauss-Newton on J^T J (= J J: J is symmetric), Marquardt-damped
                k = 1.0 + lam
                sx, sy, sz = _solve_symmetric(
                    (a * a + d * d + f * f) * k,
                    (d * d + b * b + g * g) * k,
                    (f * f + g * g + c * c) * k,
                    a * d + d * b + f * g,
                    a * f + d * g + f * c,
                    d * f + b * g + g * c,
                    a * rx + d * ry + f * rz,
                    d * rx + b * ry + g * rz,
                    f * rx + g * ry + c * rz,
                )
            else:  # the same step undamped, straight from the square Jacobian
                sx, sy, sz = _solve_symmetric(a, b, c, d, f, g, rx, ry, rz)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            scale = min(1.0, max_step / size)
            tx, ty, tz = x - scale * sx, y - scale * sy, z - scale * sz
            trial = point_field(tx, ty, tz, positions, coefficients)
            trial_cost = ((trial[0] - mx) * w) ** 2 + ((trial[1] - my) * w) ** 2 + ((trial[2] - mz) * w) ** 2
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
        converged[n] = fitted


def levenberg_marquardt(
    layout: Layout,
    readings: np.ndarray,
    start: np.ndarray,
    max_step: float,
    max_iter: int = LM_MAX_ITER,
    tol: float = LM_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least squares of |E(p) - m|^2 / |m|^2 per column: the root of E(p) = m.

    readings, start: (3, N). Steps are capped at `max_step` metres, so a
    column cannot leap off into the far field, where the misfit flattens out.
    The isotropic relative weighting has the same root as the noise
    model's and a far better-conditioned path to it. A column stops when its
    step is below `tol` relative, its fit exact, or its damping past
    LM_DAMPING_LIMIT. Returns positions (3, N), a converged mask, and the
    field (3, N) and Jacobian (3, 3, N) at the positions.
    """
    n = readings.shape[1]
    p, e, jac, converged = np.empty((3, n)), np.empty((3, n)), np.empty((3, 3, n)), np.empty(n, dtype=bool)
    _levenberg_marquardt_columns(
        loop_input(readings),
        loop_input(start),
        layout.positions,
        layout.coefficients,
        float(max_step),
        int(max_iter),
        float(tol),
        p,
        e,
        jac,
        converged,
    )
    return p, converged, e, jac


@np.errstate(all="ignore")  # singular and far-field steps give inf/NaN, as in the compiled loop
def levenberg_marquardt_reference(layout: Layout, readings, start, max_step, max_iter=LM_MAX_ITER, tol=LM_TOL):
    """levenberg_marquardt, one column at a time with 3x3 matrices and np.linalg."""
    count = readings.shape[1]
    positions = np.empty((3, count))
    converged = np.zeros(count, dtype=bool)
    for column in range(count):
        target = readings[:, column]
        weight = 1.0 / np.linalg.norm(target)

        def residual_and_jacobian(point, target=target, weight=weight):
            field, jacobian = field_stacked(layout, point[:, None], jacobian=True)
            return (field[:, 0] - target) * weight, jacobian[:, :, 0] * weight

        point = start[:, column].astype(float)
        residual, jacobian = residual_and_jacobian(point)
        cost = residual @ residual
        damping = 0.0
        iterations = max_iter if np.isfinite(cost) else 0
        for _ in range(iterations):
            if damping > 0:
                normal = jacobian.T @ jacobian
                normal += damping * np.diag(np.diag(normal))  # Marquardt: scale the diagonal
                step = solve_symmetric_reference(normal, jacobian.T @ residual)
            else:
                step = solve_symmetric_reference(jacobian, residual)  # Newton: J is square
            size = np.linalg.norm(step)
            trial = point - min(1.0, max_step / size) * step
            trial_residual, trial_jacobian = residual_and_jacobian(trial)
            trial_cost = trial_residual @ trial_residual
            accepted = bool(trial_cost <= cost)
            if accepted:
                point, residual, jacobian, cost = trial, trial_residual, trial_jacobian, trial_cost
                damping = damping / LM_DAMPING_DOWN
            else:
                damping = max(damping * LM_DAMPING_UP, LM_DAMPING_START)
            small_step = accepted and size <= tol * (1.0 + np.linalg.norm(trial))
            converged[column] = small_step or cost <= EXACT_COST
            if converged[column] or damping > LM_DAMPING_LIMIT:
                break
        positions[:, column] = point
    field, jacobian = field_stacked(layout, positions, jacobian=True)
    return positions, converged, field, jacobian


# --- Depth-aided Levenberg-Marquardt --------------------------------------------
# With a measured depth a row has four residuals for three unknowns: the field's,
# each weighted by 1 / sigma_i, and (z - z_measured) / z_std. The step is
# Gauss-Newton on the normal equations (J^T J, 3x3), Marquardt-damped after a
# failed step; the loop is otherwise the one above.


@compiled
def _depth_cost(ex, ey, ez, z, mx, my, mz, zm, wx, wy, wz, wd):
    """The weighted sum of squares of the four residuals."""
    return ((ex - mx) * wx) ** 2 + ((ey - my) * wy) ** 2 + ((ez - mz) * wz) ** 2 + ((z - zm) * wd) ** 2


@compiled
def _depth_step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, mx, my, mz, zm, wx, wy, wz, wd, lam):
    """The (damped) Gauss-Newton step of the four weighted residuals."""
    rx, ry, rz, rd = (ex - mx) * wx, (ey - my) * wy, (ez - mz) * wz, (z - zm) * wd
    # The weighted Jacobian's field rows (J is symmetric: row i is column i); the depth row is (0, 0, wd).
    ax, bx, cx = wx * xx, wx * xy, wx * xz
    ay, by, cy = wy * xy, wy * yy, wy * yz
    az, bz, cz = wz * xz, wz * yz, wz * zz
    k = 1.0 + lam
    return _solve_symmetric(
        (ax * ax + ay * ay + az * az) * k,
        (bx * bx + by * by + bz * bz) * k,
        (cx * cx + cy * cy + cz * cz + wd * wd) * k,
        ax * bx + ay * by + az * bz,
        ax * cx + ay * cy + az * cz,
        bx * cx + by * cy + bz * cz,
        ax * rx + ay * ry + az * rz,
        bx * rx + by * ry + bz * rz,
        cx * rx + cy * ry + cz * rz + wd * rd,
    )


@compiled
def _levenberg_marquardt_depth_columns(
    readings,
    weights,
    depth,
    depth_weight,
    start,
    positions,
    coefficients,
    max_step,
    max_iter,
    tol,
    p,
    e,
    jac,
    converged,
):
    for n in range(readings.shape[1]):
        mx, my, mz, zm = readings[0, n], readings[1, n], readings[2, n], depth[n]
        wx, wy, wz, wd = weights[0, n], weights[1, n], weights[2, n], depth_weight[n]
        x, y, z = start[0, n], start[1, n], start[2, n]
        ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
        cost = _depth_cost(ex, ey, ez, z, mx, my, mz, zm, wx, wy, wz, wd)
        fitted = False
        lam = 0.0
        for _ in range(max_iter if np.isfinite(cost) else 0):
            sx, sy, sz = _depth_step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, mx, my, mz, zm, wx, wy, wz, wd, lam)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            scale = min(1.0, max_step / size)
            tx, ty, tz = x - scale * sx, y - scale * sy, z - scale * sz
            trial = point_field(tx, ty, tz, positions, coefficients)
            trial_cost = _depth_cost(trial[0], trial[1], trial[2], tz, mx, my, mz, zm, wx, wy, wz, wd)
            better = trial_cost <= cost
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
        converged[n] = fitted


def levenberg_marquardt_depth(
    layout: Layout,
    readings: np.ndarray,
    weights: np.ndarray,
    depth: np.ndarray,
    depth_weight: np.ndarray,
    start: np.ndarray,
    max_step: float,
    max_iter: int = LM_MAX_ITER,
    tol: float = LM_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares of the field and a measured depth per column.

    Minimizes sum_i ((E_i(p) - m_i) w_i)^2 + ((z - depth) depth_weight)^2:
    readings, weights, start (3, N); depth, depth_weight (N,). Stops, caps
    steps and returns as levenberg_marquardt does.
    """
    n = readings.shape[1]
    p, e, jac, converged = np.empty((3, n)), np.empty((3, n)), np.empty((3, 3, n)), np.empty(n, dtype=bool)
    _levenberg_marquardt_depth_columns(
        loop_input(readings),
        loop_input(weights),
        loop_input(depth),
        loop_input(depth_weight),
        loop_input(start),
        layout.positions,
        layout.coefficients,
        float(max_step),
        int(max_iter),
        float(tol),
        p,
        e,
        jac,
        converged,
    )
    return p, converged, e, jac


def _depth_residual_and_jacobian(layout, point, target, weights, depth, depth_weight):
    """The four weighted residuals and their 4x3 Jacobian at one point."""
    field, jacobian = field_stacked(layout, point[:, None], jacobian=True)
    residual = np.append((field[:, 0] - target) * weights, (point[2] - depth) * depth_weight)
    return residual, np.vstack([jacobian[:, :, 0] * weights[:, None], [0.0, 0.0, depth_weight]])


@np.errstate(all="ignore")  # singular and far-field steps give inf/NaN, as in the compiled loop
def levenberg_marquardt_depth_reference(
    layout: Layout, readings, weights, depth, depth_weight, start, max_step, max_iter=LM_MAX_ITER, tol=LM_TOL
):
    """levenberg_marquardt_depth, one column at a time with 4x3 matrices and np.linalg."""
    count = readings.shape[1]
    positions = np.empty((3, count))
    converged = np.zeros(count, dtype=bool)
    for column in range(count):
        row = (readings[:, column], weights[:, column], depth[column], depth_weight[column])
        point = start[:, column].astype(float)
        residual, jacobian = _depth_residual_and_jacobian(layout, point, *row)
        cost = residual @ residual
        damping = 0.0
        for _ in range(max_iter if np.isfinite(cost) else 0):
            normal = jacobian.T @ jacobian
            normal += damping * np.diag(np.diag(normal))
            step = solve_symmetric_reference(normal, jacobian.T @ residual)
            size = np.linalg.norm(step)
            trial = point - min(1.0, max_step / size) * step
            trial_residual, trial_jacobian = _depth_residual_and_jacobian(layout, trial, *row)
            trial_cost = trial_residual @ trial_residual
            accepted = bool(trial_cost <= cost)
            if accepted:
                point, residual, jacobian, cost = trial, trial_residual, trial_jacobian, trial_cost
                damping = damping / LM_DAMPING_DOWN
            else:
                damping = max(damping * LM_DAMPING_UP, LM_DAMPING_START)
            small_step = accepted and size <= tol * (1.0 + np.linalg.norm(trial))
            converged[column] = small_step or cost <= EXACT_COST
            if converged[column] or damping > LM_DAMPING_LIMIT:
                break
        positions[:, column] = point
    field, jacobian = field_stacked(layout, positions, jacobian=True)
    return positions, converged, field, jacobian


def depth_cost(e, p, readings, weights, depth, depth_weight) -> np.ndarray:
    """The depth-aided least-squares cost (N,) at positions p (3, N) with fields e (3, N) there."""
    cost = np.sum(((e - readings) * weights) ** 2, axis=0) + ((p[2] - depth) * depth_weight) ** 2
    return np.where(np.isfinite(cost), cost, np.inf)


# --- Newton fallback -----------------------------------------------------------


@compiled
def _newton_columns(readings, start, positions, coefficients, max_step, iterations, best):
    for n in range(readings.shape[1]):
        mx, my, mz = readings[0, n], readings[1, n], readings[2, n]
        w = 1.0 / np.sqrt(mx * mx + my * my + mz * mz)  # relative, as in LM
        x, y, z = start[0, n], start[1, n], start[2, n]
        bx, by, bz, best_cost = x, y, z, np.inf
        for _ in range(iterations):
            ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
            rx, ry, rz = (ex - mx) * w, (ey - my) * w, (ez - mz) * w
            cost = rx * rx + ry * ry + rz * rz
            if cost < best_cost:
                bx, by, bz, best_cost = x, y, z, cost
            sx, sy, sz = _solve_symmetric(xx * w, yy * w, zz * w, xy * w, xz * w, yz * w, rx, ry, rz)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            if np.isfinite(size):
                scale = min(1.0, max_step / size)
                x, y, z = x - scale * sx, y - scale * sy, z - scale * sz
            else:  # a singular step: back to the best
                x, y, z = bx, by, bz
        best[0, n], best[1, n], best[2, n] = bx, by, bz


def newton_best(
    layout: Layout, readings: np.ndarray, start: np.ndarray, max_step: float, iterations: int = NEWTON_ITERATIONS
) -> np.ndarray:
    """Plain Newton steps on E(p) = m (capped at `max_step`), keeping each column's best iterate.

    The fallback for columns LM could not finish: near a weakly observed
    direction the Newton path is not monotone in the misfit (LM would reject
    its good steps and crawl), yet it lands on the root in a few steps.
    Returns the best positions (3, N).
    """
    best = np.empty((3, readings.shape[1]))
    _newton_columns(
        loop_input(readings),
        loop_input(start),
        layout.positions,
        layout.coefficients,
        float(max_step),
        int(iterations),
        best,
    )
    return best


@np.errstate(all="ignore")  # singular and far-field steps give inf/NaN, as in the compiled loop
def newton_best_reference(
    layout: Layout, readings: np.ndarray, start: np.ndarray, max_step: float, iterations: int = NEWTON_ITERATIONS
) -> np.ndarray:
    """newton_best, one column at a time with 3x3 matrices and np.linalg."""
    best = np.empty((3, readings.shape[1]))
    for column in range(readings.shape[1]):
        target = readings[:, column]
        weight = 1.0 / np.linalg.norm(target)
        point = start[:, column].astype(float)
        best_point, best_cost = point, np.inf
        for _ in range(iterations):
            field, jacobian = field_stacked(layout, point[:, None], jacobian=True)
            residual = (field[:, 0] - target) * weight
            cost = residual @ residual
            if cost < best_cost:
                best_point, best_cost = point, cost
            step = solve_symmetric_reference(jacobian[:, :, 0] * weight, residual)
            size = np.linalg.norm(step)
            if np.isfinite(size):
                point = point - min(1.0, max_step / size) * step
            else:
                point = best_point
        best[:, column] = best_point
    return best


@compiled
def _newton_depth_columns(
    readings, weights, depth, depth_weight, start, positions, coefficients, max_step, iterations, best
):
    for n in range(readings.shape[1]):
        mx, my, mz, zm = readings[0, n], readings[1, n], readings[2, n], depth[n]
        wx, wy, wz, wd = weights[0, n], weights[1, n], weights[2, n], depth_weight[n]
        x, y, z = start[0, n], start[1, n], start[2, n]
        bx, by, bz, best_cost = x, y, z, np.inf
        for _ in range(iterations):
            ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(x, y, z, positions, coefficients)
            cost = _depth_cost(ex, ey, ez, z, mx, my, mz, zm, wx, wy, wz, wd)
            if cost < best_cost:
                bx, by, bz, best_cost = x, y, z, cost
            sx, sy, sz = _depth_step(ex, ey, ez, xx, yy, zz, xy, xz, yz, z, mx, my, mz, zm, wx, wy, wz, wd, 0.0)
            size = np.sqrt(sx * sx + sy * sy + sz * sz)
            if np.isfinite(size):
                scale = min(1.0, max_step / size)
                x, y, z = x - scale * sx, y - scale * sy, z - scale * sz
            else:
                x, y, z = bx, by, bz
        best[0, n], best[1, n], best[2, n] = bx, by, bz


def newton_best_depth(
    layout: Layout,
    readings: np.ndarray,
    weights: np.ndarray,
    depth: np.ndarray,
    depth_weight: np.ndarray,
    start: np.ndarray,
    max_step: float,
    iterations: int = NEWTON_ITERATIONS,
) -> np.ndarray:
    """newton_best for the depth-aided least squares: undamped Gauss-Newton steps, the best iterate kept."""
    best = np.empty((3, readings.shape[1]))
    _newton_depth_columns(
        loop_input(readings),
        loop_input(weights),
        loop_input(depth),
        loop_input(depth_weight),
        loop_input(start),
        layout.positions,
        layout.coefficients,
        float(max_step),
        int(iterations),
        best,
    )
    return best


@np.errstate(all="ignore")
def newton_best_depth_reference(
    layout: Layout, readings, weights, depth, depth_weight, start, max_step, iterations=NEWTON_ITERATIONS
) -> np.ndarray:
    """newton_best_depth, one column at a time with 4x3 matrices and np.linalg."""
    best = np.empty((3, readings.shape[1]))
    for column in range(readings.shape[1]):
        row = (readings[:, column], weights[:, column], depth[column], depth_weight[column])
        point = start[:, column].astype(float)
        best_point, best_cost = point, np.inf
        for _ in range(iterations):
            residual, jacobian = _depth_residual_and_jacobian(layout, point, *row)
            cost = residual @ residual
            if cost < best_cost:
                best_point, best_cost = point, cost
            step = solve_symmetric_reference(jacobian.T @ jacobian, jacobian.T @ residual)
            size = np.linalg.norm(step)
            point = point - min(1.0, max_step / size) * step if np.isfinite(size) else best_point
        best[:, column] = best_point
    return best


# --- Flags ---------------------------------------------------------------------


@compiled
def _flag_codes(p, unit_cov, converged, residual, in_domain, allowance, depth_miss, below_floor, span, codes):
    """Each row's flags as bits, in FLAG_NAMES' order."""
    for n in range(p.shape[1]):
        total = unit_cov[0, 0, n] + unit_cov[1, 1, n] + unit_cov[2, 2, n]  # >= the largest eigenvalue
        # The variance along the azimuth: the horizontal tangent (-y, x, 0).
        norm = max(np.sqrt(p[0, n] ** 2 + p[1, n] ** 2), 1e-300)
        tx, ty = -p[1, n] / norm, p[0, n] / norm
        azimuth_var = (
            tx * tx * unit_cov[0, 0, n]
            + tx * ty * (unit_cov[0, 1, n] + unit_cov[1, 0, n])
            + ty * ty * unit_cov[1, 1, n]
        )
        unobservable = not (np.sqrt(total) <= UNOBSERVABLE_STD_PER_NOISE * span)  # NaN included
        along_azimuth = azimuth_var >= AZIMUTH_SHARE * total
        codes[n] = (
            (not converged[n])
            | (unobservable and along_azimuth) << 1
            | (unobservable and not along_azimuth) << 2
            | (not in_domain[n]) << 3
            | (not (residual[n] <= allowance[n] and depth_miss[n] <= RESIDUAL_NOISE_MULTIPLE)) << 4
            | below_floor[n] << 5
        )


def residual_allowance(noise: float, floor_share: np.ndarray | None, count: int) -> np.ndarray:
    """The relative residual (N,) beyond which a reading is inconsistent.

    RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE x the reading's relative noise:
    `noise`, plus with a floor sqrt(3) floor / |m| (floor_share = floor / |m|),
    the floor's share of the vector's noise.
    """
    if floor_share is None:
        return np.full(count, RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE * noise)
    return RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE * (noise + np.sqrt(3.0) * floor_share)


def flag_codes(
    p: np.ndarray,
    unit_cov: np.ndarray,
    converged: np.ndarray,
    residual: np.ndarray,
    in_domain: np.ndarray,
    noise: float,
    span: float,
    floor_share: np.ndarray | None = None,
    depth_miss: np.ndarray | None = None,
) -> np.ndarray:
    """Each row's flags as an int64 code, bit b for FLAG_NAMES[b].

    p (3, N) positions, unit_cov (3, 3, N) their covariance per unit relative
    noise (at FLAG_NOISE where a floor or a depth enters it), converged,
    residual, in_domain (N,); span: the domain's largest side. floor_share
    (N,): noise_floor / |m| (None: no floor); depth_miss (N,):
    |z - z_measured| / z_std (None, or 0 where a row has no depth).
    """
    count = p.shape[1]
    allowance = residual_allowance(noise, floor_share, count)
    below = np.zeros(count, dtype=bool) if floor_share is None else floor_share * BELOW_FLOOR_MULTIPLE > 1.0
    miss = np.zeros(count) if depth_miss is None else loop_input(depth_miss)
    codes = np.empty(count, dtype=np.int64)
    _flag_codes(p, loop_input(unit_cov), converged, residual, in_domain, allowance, miss, below, span, codes)
    return codes


@np.errstate(invalid="ignore")  # NaN and inf covariances are flagged, not warned about
def flag_codes_reference(
    p, unit_cov, converged, residual, in_domain, noise: float, span: float, floor_share=None, depth_miss=None
) -> np.ndarray:
    """flag_codes, one row at a time, naming each flag before packing the bits."""
    codes = np.zeros(p.shape[1], dtype=np.int64)
    for row in range(p.shape[1]):
        relative_noise = noise + (0.0 if floor_share is None else np.sqrt(3.0) * floor_share[row])
        magnitude_in_floors = np.inf if floor_share is None else 1.0 / floor_share[row]
        depth_off = 0.0 if depth_miss is None else depth_miss[row]
        cov = unit_cov[:, :, row]
        x, y = p[0, row], p[1, row]
        radius = max(np.hypot(x, y), 1e-300)  # on the axis any horizontal direction will do
        azimuth = np.array([-y, x, 0.0]) / radius
        total_variance = np.trace(cov)
        azimuth_variance = azimuth @ cov @ azimuth
        unobservable = not np.sqrt(total_variance) <= UNOBSERVABLE_STD_PER_NOISE * span
        raised = {
            "not-converged": not converged[row],
            "azimuth-unobservable": unobservable and azimuth_variance >= AZIMUTH_SHARE * total_variance,
            "poorly-conditioned": unobservable and not azimuth_variance >= AZIMUTH_SHARE * total_variance,
            "out-of-domain": not in_domain[row],
            "inconsistent-reading": not (
                residual[row] <= RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE * relative_noise
                and depth_off <= RESIDUAL_NOISE_MULTIPLE
            ),
            "below-noise-floor": magnitude_in_floors < BELOW_FLOOR_MULTIPLE,
        }
        codes[row] = sum(1 << FLAG_NAMES.index(name) for name, up in raised.items() if up)
    return codes
