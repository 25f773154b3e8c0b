"""The root of each reading: LM from the network's guess, and the retry of the rows it leaves unfinished."""

from __future__ import annotations

import functools

import numpy as np

from efiln.kernels import Weights, levenberg_marquardt, newton_best
from efiln.kernels.answers import row_inside, row_miss
from efiln.physics import Domain, Layout, compiled, field_stacked
from efiln.solver.readings import relative_miss
from efiln.uncertainty import CHI2_GATE_DEPTH, Depth, sigma

MAX_STEP_SHARE = 0.1  # root-finding steps are capped at this share of the domain's span
RESTART_MARGIN = 0.15  # the retry grid keeps this share of each side clear of the faces
RESTARTS_PER_AXIS = 3  # the retry grid: this many starts along each axis
RETRY_MISFIT = 1e-9  # relative misfit after LM above which a row is retried from fixed starts
# A root this far outside (share of the span) is retried: a noisy reading near
# a face may rightly root just outside, a twin roots far outside.
RETRY_OUTSIDE_SHARE = 0.1
# Noise-free, a depth-aided row weighs its field as a reading of this relative
# noise: the field then fixes the answer (a depth off by its std moves it by
# ~1e-12 m), the depth only picks among roots and checks consistency.
NOISE_FREE_LEVEL = 1e-9
# The depth-aided least-squares cost (a chi-square with 1 degree of freedom at
# the answer) beyond which a row is retried from more starts, and a retried
# row counts as converged when its best cost is within it.
RETRY_DEPTH_COST = CHI2_GATE_DEPTH

# The domain's own best fit (RootSearch.inside) is found among this many fixed uniform points.
INSIDE_SAMPLES = 4096
INSIDE_SEED = 20261221

Roots = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # positions, converged, field, Jacobian


class RootSearch:
    """Root finding over one domain: the step cap and the retry grid it implies."""

    def __init__(self, layout: Layout, domain: Domain, floor: float):
        self.layout, self.domain, self.floor = layout, domain, floor  # floor: the noise model's relative guard
        lo, hi = np.asarray(domain.min), np.asarray(domain.max)
        self.span = float(np.max(hi - lo))
        self.max_step = MAX_STEP_SHARE * self.span
        axes = [
            np.linspace(a + RESTART_MARGIN * (b - a), b - RESTART_MARGIN * (b - a), RESTARTS_PER_AXIS)
            for a, b in zip(lo, hi, strict=False)
        ]
        self.restarts = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(3, -1)
        self._retry_faces = domain.faces(RETRY_OUTSIDE_SHARE * self.span)  # a root past these faces is retried

    def _misses(self, p, m):
        return relative_miss(field_stacked(self.layout, p)[0], m)

    def plain(self, m: np.ndarray, start: np.ndarray) -> Roots:
        """LM from the network; rows left unfitted are retried from more starts.

        A row is retried when LM did not converge, stopped short of a root (a
        local minimum of the misfit, from a poor start) or found a root
        outside the domain (a reading can have a twin: on the paper's layout
        (x, y, z) and (-x, -y, 100 - z) read alike). The retry continues from
        where it stopped, with more iterations, and starts afresh from a grid
        across the domain; a row keeps the best fit, preferring roots inside.
        Returns positions, the converged mask, and the field and Jacobian there.
        """
        p, converged, e, jac = levenberg_marquardt(self.layout, m, start, self.max_step)
        unfinished = np.empty(m.shape[1], dtype=bool)
        _unfinished(m, p, e, converged, *self._retry_faces, unfinished)
        # argmax: the first row to retry, 0 where there is none (one call, where flatnonzero takes several)
        if unfinished.size == 0 or not unfinished[unfinished.argmax()]:
            return p, converged, e, jac
        retry = np.flatnonzero(unfinished)
        starts = np.concatenate([p[:, retry, None], np.repeat(self.restarts[:, None, :], retry.size, axis=1)], axis=2)
        k = starts.shape[2]
        reps = np.repeat(m[:, retry], k, axis=1)
        # The first start is where LM stopped, so the best candidate is never worse.
        cand = newton_best(self.layout, reps, starts.reshape(3, -1), self.max_step)
        cand_miss = self._misses(cand, reps)
        # Rank: a fitting root inside the domain, then any fitting root, then the misfit.
        fits = cand_miss <= RETRY_MISFIT
        rank = cand_miss - 2.0 * fits - 1.0 * (fits & self.domain.contains(cand.T))
        best = np.argmin(rank.reshape(retry.size, k), axis=1)
        pick = np.arange(retry.size) * k + best
        p[:, retry] = cand[:, pick]
        converged[retry] = fits[pick]
        e[:, retry], jac[:, :, retry] = field_stacked(self.layout, p[:, retry], jacobian=True)
        return p, converged, e, jac

    def aided(
        self,
        m: np.ndarray,
        guess: np.ndarray,
        noise: float,
        noise_floor: float,
        depth: Depth,
        field_weights: np.ndarray | None = None,
    ) -> Roots:
        """plain() for readings with a depth: rows without one go through plain() as they are.

        A row with a depth solves the weighted least squares of its three
        field components (weights 1 / sigma_i at the reading, the noise model
        stated; noise-free, at NOISE_FREE_LEVEL) and (z - z_measured) / z_std,
        by LM started from the network's x, y and the measured z. Rows LM
        leaves unfinished, outside the domain or with a cost beyond
        RETRY_DEPTH_COST are retried by Gauss-Newton from where LM stopped and
        from the retry grid's x, y at the measured z; a row keeps the lowest
        cost, preferring answers inside the domain within that cost.
        field_weights (3, N): the field's weights instead of the noise model's
        (a body-frame reading's: 1 / sqrt of its covariance's diagonal).
        """
        aided = np.isfinite(depth.z)
        p, converged = np.empty_like(m), np.empty(m.shape[1], dtype=bool)
        e, jac = np.empty_like(m), np.empty((3, 3, m.shape[1]))
        plain = np.flatnonzero(~aided)
        if plain.size:
            p[:, plain], converged[plain], e[:, plain], jac[:, :, plain] = self.plain(m[:, plain], guess[:, plain])
        rows = np.flatnonzero(aided)
        if rows.size == 0:
            return p, converged, e, jac
        mr, zm = m[:, rows], depth.z[rows]
        level = noise if noise > 0 or noise_floor > 0 else NOISE_FREE_LEVEL
        field = 1.0 / sigma(mr, level, self.floor, noise_floor) if field_weights is None else field_weights[:, rows]
        weights = Weights(field, zm, 1.0 / depth.std[rows])
        start = np.vstack([guess[:2, rows], zm])
        pr, cr, er, jr = levenberg_marquardt(self.layout, mr, start, self.max_step, weights)
        cost = weights.cost(er, pr, mr)
        inside = self.domain.contains(pr.T, tolerance=RETRY_OUTSIDE_SHARE * self.span)
        retry = np.flatnonzero(~cr | (cost > RETRY_DEPTH_COST) | ~inside)
        if retry.size:
            pr[:, retry], cr[retry] = self._retry_aided(mr[:, retry], pr[:, retry], weights, retry)
            er[:, retry], jr[:, :, retry] = field_stacked(self.layout, pr[:, retry], jacobian=True)
        p[:, rows], converged[rows], e[:, rows], jac[:, :, rows] = pr, cr, er, jr
        return p, converged, e, jac

    def _retry_aided(self, m, stopped, weights: Weights, retry) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton from where LM stopped and from the grid's x, y at the measured z: the best and if it fits."""
        grid = self.restarts[:2, ::RESTARTS_PER_AXIS]  # the grid's x, y (one per column of z)
        k = 1 + grid.shape[1]
        zm = weights.depth[retry]
        starts = np.empty((3, retry.size, k))
        starts[:, :, 0] = stopped
        starts[:2, :, 1:] = grid[:, None, :]
        starts[2, :, 1:] = zm[:, None]
        reps = np.repeat(m, k, axis=1)
        rep_weights = Weights(weights.field[:, retry], zm, weights.depth_weight[retry]).repeat(k)
        cand = newton_best(self.layout, reps, starts.reshape(3, -1), self.max_step, rep_weights)
        cand_cost = rep_weights.cost(field_stacked(self.layout, cand)[0], cand, reps)
        fits = cand_cost <= RETRY_DEPTH_COST
        rank = np.minimum(cand_cost, 1e300) - 2e300 * (fits & self.domain.contains(cand.T))
        pick = np.arange(retry.size) * k + np.argmin(rank.reshape(retry.size, k), axis=1)
        return cand[:, pick], fits[pick]

    def inside(self, m: np.ndarray, precision_diagonal: np.ndarray) -> np.ndarray:
        """For readings (3, N) no proposal around their root or guess explains: the domain's best fit (3, N).

        The point of a fixed uniform sample of the domain with the least weighted misfit
        (precision_diagonal (3, N): 1 / sigma_i^2 of each component). A centre for the posterior, not an
        answer: the roots of such readings (a far twin) say nothing of where inside it lies.
        """
        grid, e = self._inside_points
        cost = np.einsum("in,ink->nk", precision_diagonal, (e[:, None, :] - m[:, :, None]) ** 2)
        return grid[:, np.argmin(np.where(np.isfinite(cost), cost, np.inf), axis=1)]

    @functools.cached_property
    def _inside_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The fixed uniform points (3, K) of `inside` and their field (3, K), drawn once."""
        grid = np.random.default_rng(INSIDE_SEED).uniform(self.domain.min, self.domain.max, (INSIDE_SAMPLES, 3)).T
        return grid, field_stacked(self.layout, grid)[0]


@compiled
def _unfinished(m, p, e, converged, lo, hi, unfinished):
    """Each row plain() retries: not converged, its misfit past RETRY_MISFIT, or outside the faces lo, hi
    (one pass for what readings.relative_miss and Domain.contains would take a dozen array operations)."""
    for n in range(m.shape[1]):
        unfinished[n] = not converged[n] or not row_miss(e, m, n) <= RETRY_MISFIT or not row_inside(p, n, lo, hi)
