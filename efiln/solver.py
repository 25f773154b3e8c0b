"""From readings to positions with an honest error bar.

The network gives a first guess; the forward model is known exactly, so the
solver finishes the job:

1. Levenberg-Marquardt on E(p) = m, batched over rows, float64, started from
   the network. Three readings, three unknowns: noise-free, the root is the
   true point to float64 precision. Rows it cannot finish (a poor start, a
   far twin root) are retried with plain Newton steps from where it stopped
   and from a grid of starts across the domain.
2. The Cramer-Rao covariance at the answer, from the Jacobian and the noise
   model sigma_i = level * |E_i| (the paper's), floored at floor * |E| so a
   vanishing component does not pose as a perfect one.
3. With noise stated, the answer is the per-axis posterior median under a
   uniform prior on the domain (the estimator with the least per-axis MAE),
   by importance sampling around the root with its Laplace covariance (or
   around the network's guess when the root is a far twin), and the std is
   the posterior's. Noise-free, the root itself is the answer.
4. Flags: a direction the readings do not fix (on the paper's layout, the
   azimuth on the plane z = 50), out-of-domain answers, rows that did not
   converge, readings that Coulomb's law cannot produce.

Internally coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch
axis last. The loops that step each row (root finding, flags) are compiled
with numba, row by row; the rest is a handful of contiguous numpy operations
whatever the batch size. A batch of 8 costs ~150 us in all, where numpy
alone spent ~600 us dispatching operations on tiny arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.physics import Domain, Layout, compiled, field_stacked, loop_input, point_field, store_field

NOISE_FLOOR = 1e-3  # sigma_i >= level * NOISE_FLOOR * |E|
# A direction is unobservable where 5 % noise would leave more than a quarter
# of the domain's span uncertain along it: std per unit noise > 5 x span.
UNOBSERVABLE_STD_PER_NOISE = 5.0
AZIMUTH_SHARE = 0.8  # share of the variance along the azimuth to name it so
RESIDUAL_LIMIT = 1e-6  # relative residual beyond 5 x the stated noise flags a reading
POSTERIOR_SAMPLES = 192  # importance samples per row for the posterior median
PROPOSAL_SCALE = 1.6  # proposal = the Laplace Gaussian widened by this factor
MIN_EFFECTIVE_SAMPLES = 8
FLAG_NAMES = ("not-converged", "azimuth-unobservable", "poorly-conditioned", "out-of-domain", "inconsistent-reading")
CHI2_GATE = 16.3  # chi-square, 3 degrees of freedom, p = 0.001
RETRY_MISFIT = 1e-9  # relative misfit after LM above which a row is retried from fixed starts

_EYE = np.eye(3)[:, :, None]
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
    return np.einsum("iin->in", a)


def sigma(e, level: float, floor: float = NOISE_FLOOR):
    """Per-component noise std (3, ...) of fields e (3, ...) at relative `level`.

    level 0 gives the std per unit relative noise.
    """
    magnitude = np.sqrt(np.einsum("i...,i...->...", e, e))
    scale = level if level > 0 else 1.0
    return scale * np.maximum(np.abs(e), floor * magnitude)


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
                lam /= 3
            else:
                lam = max(lam * 4, 1e-4)
            fitted = (better and size <= tol * (1.0 + np.sqrt(tx * tx + ty * ty + tz * tz))) or cost <= 1e-30
            if fitted or lam > 1e10:
                break
        p[0, n], p[1, n], p[2, n] = x, y, z
        store_field(e, jac, n, ex, ey, ez, xx, yy, zz, xy, xz, yz)
        converged[n] = fitted


def levenberg_marquardt(
    layout: Layout, readings: np.ndarray, start: np.ndarray, max_step: float, max_iter: int = 50, tol: float = 1e-13
):
    """Least squares of |E(p) - m|^2 / |m|^2 per column: the root of E(p) = m.

    readings, start: (3, N). Steps are capped at `max_step` metres, so a
    column cannot leap off into the far field, where the misfit flattens out.
    The isotropic relative weighting has the same root as the noise
    model's and a far better-conditioned path to it. A column stops when its
    step is below `tol` relative, its fit exact, or its damping past 1e10.
    Compiled, one column at a time: at a batch of 8, numpy would spend ~40x
    longer dispatching operations on tiny arrays than computing. Returns
    positions (3, N), a converged mask, and the field (3, N) and Jacobian
    (3, 3, N) at the positions.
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


def newton_best(layout: Layout, readings: np.ndarray, start: np.ndarray, max_step: float, iterations: int = 60):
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


def fisher_covariance(layout: Layout, p: np.ndarray, level: float, floor: float = NOISE_FLOOR) -> np.ndarray:
    """Cramer-Rao covariance (3, 3, N) at positions p (3, N).

    level 0 gives the covariance per unit relative noise (scale by level^2).
    """
    return covariance_from_jacobian(*field_stacked(layout, p, jacobian=True), level, floor)


def covariance_from_jacobian(e: np.ndarray, jac: np.ndarray, level: float, floor: float = NOISE_FLOOR) -> np.ndarray:
    """fisher_covariance from the field (3, N) and Jacobian (3, 3, N) already known at the positions."""
    jw = jac / sigma(e, level, floor)[:, None, :]
    info = np.einsum("kan,kbn->abn", jw, jw)
    # A guard 1e-12 below the total information keeps singular rows finite and
    # positive (their std then reads ~1e6 x the well-observed ones: unobservable).
    info += _EYE * (np.einsum("iin->n", info) * 1e-12 + 1e-300)
    return inverse3(info)


_STANDARD_SAMPLES: dict[int, np.ndarray] = {}


def standard_samples(count: int) -> np.ndarray:
    """A fixed antithetic set of standard-normal 3-vectors (3, K): same input, same answer."""
    if count not in _STANDARD_SAMPLES:
        half = np.random.default_rng(20251213).standard_normal((3, count // 2))
        _STANDARD_SAMPLES[count] = np.concatenate([half, -half], axis=1)
    return _STANDARD_SAMPLES[count]


def cholesky(cov: np.ndarray) -> dict:
    """Lower Cholesky factors of (3, 3, N) SPD matrices, as a dict (i, j) -> (N,)."""
    a, b, c, d, e, f = cov[0, 0], cov[1, 1], cov[2, 2], cov[0, 1], cov[0, 2], cov[1, 2]
    l00 = np.sqrt(a)
    l10, l20 = d / l00, e / l00
    l11 = np.sqrt(np.maximum(b - l10 * l10, 0))
    l21 = (f - l20 * l10) / l11
    l22 = np.sqrt(np.maximum(c - l20 * l20 - l21 * l21, 0))
    return {(0, 0): l00, (1, 0): l10, (2, 0): l20, (1, 1): l11, (2, 1): l21, (2, 2): l22}


def chi_square(layout: Layout, p: np.ndarray, readings: np.ndarray, level: float, floor: float = NOISE_FLOOR):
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
    layout, domain: Domain, readings, centre, cov, level, floor=NOISE_FLOOR, samples=POSTERIOR_SAMPLES
):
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


def _squared(v: np.ndarray) -> np.ndarray:
    """Squared length of each column of v (3, N)."""
    return np.einsum("in,in->n", v, v)


def relative_miss(e: np.ndarray, m: np.ndarray) -> np.ndarray:
    """|e - m| / |m| per column of (3, N) fields; inf where not finite."""
    miss = np.sqrt(_squared(e - m) / _squared(m))
    return np.where(np.isfinite(miss), miss, np.inf)


class ReadingsError(ValueError):
    """Readings that carry no answer: the caller's input, not a fault of the solver."""


def check_readings(readings: np.ndarray) -> None:
    """Raise ReadingsError, naming the first bad row, for readings that carry no answer."""
    if readings.ndim != 2 or readings.shape[1] != 3:
        raise ReadingsError(f"readings must be N x 3, got shape {readings.shape}")
    finite = np.isfinite(readings).all(axis=1)
    if not finite.all():
        raise ReadingsError(f"row {int(np.argmin(finite))} is not finite")
    squared = np.einsum("ni,ni->n", readings, readings)
    zero = ~(squared > 0)
    if zero.any():
        raise ReadingsError(
            f"row {int(np.argmax(zero))} is a zero field (or too small to square in float64): it carries no position"
        )
    huge = ~np.isfinite(squared)
    if huge.any():
        raise ReadingsError(f"row {int(np.argmax(huge))} is too large to square in float64 (|E| >= 1e154 V/m)")


@dataclass
class Fixes:
    """What `Localizer.localize` returns: one entry per reading, in order."""

    positions: np.ndarray  # (N, 3) m
    std: np.ndarray  # (N, 3) m, 1-sigma per axis
    residual: np.ndarray  # (N,) |E(p) - m| / |m|
    in_domain: np.ndarray  # (N,) bool
    flags: list[tuple[str, ...]]  # shared, immutable tuples: one per combination
    answerable: np.ndarray  # (N,) bool: position, std and residual all finite in float64

    def rows(self, start: int, end: int) -> Fixes:
        return Fixes(
            self.positions[start:end],
            self.std[start:end],
            self.residual[start:end],
            self.in_domain[start:end],
            self.flags[start:end],
            self.answerable[start:end],
        )

    def first_unanswerable(self) -> int | None:
        """The first row with no finite answer (readings at the edge of float64's range), or None."""
        return None if self.answerable.all() else int(np.argmin(self.answerable))


class Localizer:
    """Network first guess + physics refinement + uncertainty, for one bundle."""

    def __init__(self, predictor, layout: Layout, domain: Domain, floor: float = NOISE_FLOOR):
        self.predictor = predictor
        self.layout = layout
        self.domain = domain
        self.floor = floor
        lo, hi = np.asarray(domain.min), np.asarray(domain.max)
        self.span = float(np.max(hi - lo))
        self.max_step = 0.1 * self.span
        axes = [np.linspace(a + 0.15 * (b - a), b - 0.15 * (b - a), 3) for a, b in zip(lo, hi, strict=False)]
        self.restarts = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(3, -1)

    @classmethod
    def from_bundle(cls, bundle, **kwargs) -> Localizer:
        return cls(bundle.predictor, bundle.layout, bundle.domain, **kwargs)

    def localize(self, readings: np.ndarray, refine: bool = True, noise: float = 0.0) -> Fixes:
        """Positions, std, residual, in_domain and flags for (N, 3) readings."""
        readings = np.asarray(readings, dtype=np.float64)
        check_readings(readings)
        if not (np.isfinite(noise) and noise >= 0):
            raise ValueError("noise must be a finite number >= 0")
        # Overflow and division warnings are expected on the way (singular
        # rows, far-field trials); every result is checked, so keep logs quiet.
        with np.errstate(all="ignore"):
            return self._localize(readings, refine, noise)

    def _localize(self, readings, refine, noise) -> Fixes:
        m = np.ascontiguousarray(readings.T)
        guess = np.ascontiguousarray(self.predictor.predict(readings).T)
        if refine:
            p, converged, e, jac = self._root(m, guess)
        else:
            p, converged = guess, np.ones(m.shape[1], dtype=bool)
            e, jac = field_stacked(self.layout, p, jacobian=True)
        unit_cov = covariance_from_jacobian(e, jac, 0.0, self.floor)
        std = noise * np.sqrt(diagonal(unit_cov))
        if refine and noise > 0:
            p, std = self._posterior(m, p, std, unit_cov, noise, guess)
            residual = self._misses(p, m)  # the answer moved off the root
        else:
            residual = relative_miss(e, m)
        positions = np.ascontiguousarray(p.T)
        in_domain = self.domain.contains(positions, tolerance=1e-9)
        flags = self._flags(p, unit_cov, converged, residual, in_domain, noise)
        answerable = np.isfinite(p).all(axis=0) & np.isfinite(std).all(axis=0) & np.isfinite(residual)
        return Fixes(positions, np.ascontiguousarray(std.T), residual, in_domain, flags, answerable)

    def misfit(self, positions: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """Relative misfit |E(p) - m| / |m| of (N, 3) positions against (N, 3) readings."""
        p = np.ascontiguousarray(np.asarray(positions, dtype=np.float64).T)
        m = np.ascontiguousarray(np.asarray(readings, dtype=np.float64).T)
        with np.errstate(all="ignore"):
            return self._misses(p, m)

    def _misses(self, p, m):
        """Relative misfit |E(p) - m| / |m| per column; inf where not finite."""
        return relative_miss(field_stacked(self.layout, p)[0], m)

    def _root(self, m, start):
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
        miss = relative_miss(e, m)
        # Far outside only: a noisy reading near a face may rightly root just outside.
        inside = self.domain.contains(p.T, tolerance=0.1 * self.span)
        retry = np.flatnonzero(~converged | (miss > RETRY_MISFIT) | ~inside)
        if retry.size == 0:
            return p, converged, e, jac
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

    def _posterior(self, m, root, std, unit_cov, noise, guess):
        """Posterior median and spread where the reading plausibly comes from the domain.

        The proposal is centred on the root. A noisy reading can lack a root
        near its true point and fit a far twin exactly instead: rows that
        fail there are tried again centred on the network's guess (moved into
        the domain). A median is kept only if it explains the reading
        (chi-square within the gate) from enough effective samples, so a
        reading from outside the domain is never pulled in: it keeps its
        root and its Cramer-Rao std.
        """
        lo, hi = np.asarray(self.domain.min)[:, None], np.asarray(self.domain.max)[:, None]
        p, std = root.copy(), std.copy()
        pending = np.ones(root.shape[1], dtype=bool)
        guess = np.clip(guess, lo, hi)
        # The fallback takes a thinner sample: its rows sit in corners, where
        # the domain cuts off most of the proposal, and any in-domain median
        # that explains the reading beats a twin outside.
        for centre, cov, min_ess in ((root, unit_cov, MIN_EFFECTIVE_SAMPLES), (guess, None, 2)):
            if cov is None:
                cov = fisher_covariance(self.layout, centre, 0.0, self.floor)
            spread = noise * np.sqrt(diagonal(cov))
            near = np.all((centre >= lo - 3 * spread) & (centre <= hi + 3 * spread), axis=0)
            rows = np.flatnonzero(pending & near & np.all(spread < 0.5 * (hi - lo), axis=0))
            if rows.size == 0:
                continue
            cov_rows = noise * noise * cov[:, :, rows]
            median, post_std, ess = posterior_median(
                self.layout, self.domain, m[:, rows], centre[:, rows], cov_rows, noise, self.floor
            )
            good = np.all(np.isfinite(median), axis=0) & (ess >= min_ess)
            good &= chi_square(self.layout, median, m[:, rows], noise, self.floor) <= CHI2_GATE
            p[:, rows[good]] = median[:, good]
            std[:, rows[good]] = post_std[:, good]
            pending[rows[good]] = False
        return p, std

    def _flags(self, p, unit_cov, converged, residual, in_domain, noise) -> list[tuple[str, ...]]:
        """Per-row flags: each row gets the shared tuple of its combination."""
        codes = np.empty(p.shape[1], dtype=np.int64)
        _flag_codes(p, loop_input(unit_cov), converged, residual, in_domain, float(noise), self.span, codes)
        return list(map(FLAG_SETS.__getitem__, codes.tolist()))


# Every combination of flags, as one shared tuple, indexed by its bits.
FLAG_SETS = tuple(
    tuple(name for bit, name in enumerate(FLAG_NAMES) if code >> bit & 1) for code in range(1 << len(FLAG_NAMES))
)


@compiled
def _flag_codes(p, unit_cov, converged, residual, in_domain, noise, span, codes):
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
            | (not (residual[n] <= RESIDUAL_LIMIT + 5 * noise)) << 4
        )
