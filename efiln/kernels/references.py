"""The root-finding loops written the way one would first write them: one row
at a time, matrices and np.linalg, slow and meant to be read.
tests/core/test_kernels.py holds the compiled loops (efiln.kernels.roots) to them.
"""

from __future__ import annotations

import numpy as np

from efiln.kernels import roots
from efiln.kernels.algebra import solve_symmetric_reference
from efiln.kernels.roots import LM_MAX_ITER, LM_TOL, NEWTON_ITERATIONS, Weights
from efiln.physics import Layout, field_stacked


def _rows(readings: np.ndarray, weights: Weights | None):
    """Each column's reading, field weights (3,), measured z and depth weight (0: no depth)."""
    for column in range(readings.shape[1]):
        target = readings[:, column]
        if weights is None:
            yield target, np.full(3, 1.0 / np.linalg.norm(target)), 0.0, 0.0
        else:
            yield target, weights.field[:, column], weights.depth[column], weights.depth_weight[column]


def _residual_and_jacobian(layout: Layout, point, target, field_weights, depth, depth_weight):
    """The weighted residuals at one point and their Jacobian: 3x3, or 4x3 with a depth row."""
    field, jacobian = field_stacked(layout, point[:, None], jacobian=True)
    residual = (field[:, 0] - target) * field_weights
    jacobian = jacobian[:, :, 0] * field_weights[:, None]
    if depth_weight == 0:
        return residual, jacobian
    return (
        np.append(residual, (point[2] - depth) * depth_weight),
        np.vstack([jacobian, [0.0, 0.0, depth_weight]]),
    )


def _step(residual, jacobian, damping):
    """Gauss-Newton, Marquardt-damped; undamped and square, Newton's step from J itself."""
    if damping == 0 and len(residual) == 3:
        return solve_symmetric_reference(jacobian, residual)
    normal = jacobian.T @ jacobian
    normal += damping * np.diag(np.diag(normal))  # Marquardt: scale the diagonal
    return solve_symmetric_reference(normal, jacobian.T @ residual)


@np.errstate(all="ignore")  # singular and far-field steps give inf/NaN, as in the compiled loop
def levenberg_marquardt_reference(
    layout: Layout, readings, start, max_step, weights=None, max_iter=LM_MAX_ITER, tol=LM_TOL
):
    """levenberg_marquardt, one column at a time."""
    count = readings.shape[1]
    positions = np.empty((3, count))
    converged = np.zeros(count, dtype=bool)
    for column, row in enumerate(_rows(readings, weights)):
        point = start[:, column].astype(float)
        residual, jacobian = _residual_and_jacobian(layout, point, *row)
        cost = residual @ residual
        damping = 0.0
        for _ in range(max_iter if np.isfinite(cost) else 0):
            step = _step(residual, jacobian, damping)
            size = np.linalg.norm(step)
            trial = point - min(1.0, max_step / size) * step
            trial_residual, trial_jacobian = _residual_and_jacobian(layout, trial, *row)
            trial_cost = trial_residual @ trial_residual
            accepted = bool(trial_cost <= cost)
            if accepted:
                point, residual, jacobian, cost = trial, trial_residual, trial_jacobian, trial_cost
                damping = damping / roots.LM_DAMPING_DOWN
            else:
                damping = max(damping * roots.LM_DAMPING_UP, roots.LM_DAMPING_START)
            small_step = accepted and size <= tol * (1.0 + np.linalg.norm(trial))
            converged[column] = small_step or cost <= roots.EXACT_COST
            if converged[column] or damping > roots.LM_DAMPING_LIMIT:
                break
        positions[:, column] = point
    field, jacobian = field_stacked(layout, positions, jacobian=True)
    return positions, converged, field, jacobian


@np.errstate(all="ignore")  # singular and far-field steps give inf/NaN, as in the compiled loop
def newton_best_reference(layout: Layout, readings, start, max_step, weights=None, iterations=NEWTON_ITERATIONS):
    """newton_best, one column at a time."""
    best = np.empty((3, readings.shape[1]))
    for column, row in enumerate(_rows(readings, weights)):
        point = start[:, column].astype(float)
        best_point, best_cost = point, np.inf
        for _ in range(iterations):
            residual, jacobian = _residual_and_jacobian(layout, point, *row)
            cost = residual @ residual
            if cost < best_cost:
                best_point, best_cost = point, cost
            step = _step(residual, jacobian, 0.0)
            size = np.linalg.norm(step)
            point = point - min(1.0, max_step / size) * step if np.isfinite(size) else best_point
        best[:, column] = best_point
    return best
