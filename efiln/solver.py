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

This module orchestrates; the work is done in two others:
efiln.kernels holds the compiled loops (root finding, flags) and the 3x3
algebra, efiln.uncertainty the noise model, the Cramer-Rao covariance and
the posterior. Internally coordinates are stacked (3, N) and 3x3 matrices
(3, 3, N), batch axis last; the loops step each row compiled, the rest is a
handful of contiguous numpy operations whatever the batch size (timings in
docs/benchmarks.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.kernels import (
    FLAG_NAMES,
    FLAG_NOISE,
    depth_cost,
    diagonal,
    flag_codes,
    levenberg_marquardt,
    levenberg_marquardt_depth,
    newton_best,
    newton_best_depth,
)
from efiln.physics import Domain, Layout, field_stacked
from efiln.uncertainty import (
    CHI2_GATE,
    CHI2_GATE_DEPTH,
    MIN_EFFECTIVE_SAMPLES,
    MIN_EFFECTIVE_SAMPLES_FALLBACK,
    RELATIVE_GUARD,
    Depth,
    chi_square,
    covariance_from_jacobian,
    fisher_covariance,
    posterior_median,
    sigma,
)

# --- Tuning constants (the solver's own; the kernels' and the uncertainty's are in theirs) ---
MAX_STEP_SHARE = 0.1  # root-finding steps are capped at this share of the domain's span
RESTART_MARGIN = 0.15  # the retry grid keeps this share of each side clear of the faces
RESTARTS_PER_AXIS = 3  # the retry grid: this many starts along each axis
RETRY_MISFIT = 1e-9  # relative misfit after LM above which a row is retried from fixed starts
# A root this far outside (share of the span) is retried: a noisy reading near
# a face may rightly root just outside, a twin roots far outside.
RETRY_OUTSIDE_SHARE = 0.1
IN_DOMAIN_TOLERANCE = 1e-9  # m: an answer on a face is in the domain
# The posterior is sampled only for rows whose centre lies within this many
# spreads of the domain and whose spread is below this share of its sides.
NEAR_SPREADS = 3
MAX_SPREAD_SHARE = 0.5
DEFAULT_Z_STD = 0.05  # m: a depth sensor's std when a reading gives none
# Noise-free, a depth-aided row weighs its field as a reading of this relative
# noise: the field then fixes the answer (a depth off by its std moves it by
# ~1e-12 m), the depth only picks among roots and checks consistency.
NOISE_FREE_LEVEL = 1e-9
# The depth-aided least-squares cost (a chi-square with 1 degree of freedom at
# the answer) beyond which a row is retried from more starts, and a retried
# row counts as converged when its best cost is within it.
RETRY_DEPTH_COST = CHI2_GATE_DEPTH

# Every combination of flags, as one shared tuple, indexed by its bits.
FLAG_SETS = tuple(
    tuple(name for bit, name in enumerate(FLAG_NAMES) if code >> bit & 1) for code in range(1 << len(FLAG_NAMES))
)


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


# A fix is valid, usable by an autopilot, when it lies in the domain, the solver
# converged, the reading is consistent with the physics, and no axis is
# uncertain beyond a bound (an unobservable direction shows as a huge std).
# One rule, for localize answers, stored fixes and the bridge alike.
# A reading below the noise floor carries noise, not a position: invalid too.
INVALIDATING_FLAGS = frozenset({"not-converged", "out-of-domain", "inconsistent-reading", "below-noise-floor"})
DEFAULT_VALID_MAX_STD = 5.0  # m, per axis; the service's EFILN_VALID_MAX_STD


def valid(in_domain: np.ndarray, flags, std: np.ndarray, max_std: float = DEFAULT_VALID_MAX_STD) -> np.ndarray:
    """The validity rule, per row: in_domain (N,), flags (N tuples), std (N, 3) in m."""
    std = np.asarray(std, dtype=np.float64).reshape(-1, 3)
    # Flags are a handful of shared tuples: judge each once, then look them up.
    judged = {f: INVALIDATING_FLAGS.isdisjoint(f) for f in set(flags)}
    clean = np.fromiter(map(judged.__getitem__, flags), dtype=bool, count=len(std))
    bounded = (std <= max_std).all(axis=1)  # NaN is not bounded (and comparing it warns of nothing)
    return np.asarray(in_domain, dtype=bool) & clean & bounded


def measured_depth(z, z_std, count: int) -> Depth:
    """The depth of each row (NaN: none) and its std, checked: ReadingsError for what cannot be one."""
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (count,):
        raise ReadingsError(f"z must hold one value per reading ({count},), got shape {z.shape}")
    if np.isinf(z).any():
        raise ReadingsError(f"z of row {int(np.argmax(np.isinf(z)))} is not finite (NaN means no depth)")
    std = np.broadcast_to(np.asarray(DEFAULT_Z_STD if z_std is None else z_std, dtype=np.float64), z.shape)
    bad = ~(np.isfinite(std) & (std > 0))
    if bad.any():
        raise ReadingsError(f"z_std of row {int(np.argmax(bad))} must be a finite number > 0 (m)")
    return Depth(z, np.ascontiguousarray(std))


@dataclass
class Fixes:
    """What `Localizer.localize` returns: one entry per reading, in order."""

    positions: np.ndarray  # (N, 3) m
    std: np.ndarray  # (N, 3) m, 1-sigma per axis
    residual: np.ndarray  # (N,) |E(p) - m| / |m|
    in_domain: np.ndarray  # (N,) bool
    flags: list[tuple[str, ...]]  # shared, immutable tuples: one per combination
    answerable: np.ndarray  # (N,) bool: position, std and residual all finite in float64
    valid: np.ndarray  # (N,) bool: `valid(in_domain, flags, std, max_std)`, the Localizer's max_std
    posterior: list[str]  # the path each answer took, one of POSTERIOR_PATHS (shared strings)
    # (N, 3, 3) or None: a covariance with the Cramer-Rao shape at each answer, at any positive scale, where
    # the path computed one there anyway (the amortized head's, with no floor nor depth); NaN rows where not
    crb_shape: np.ndarray | None = None

    def rows(self, start: int, end: int) -> Fixes:
        return Fixes(
            self.positions[start:end],
            self.std[start:end],
            self.residual[start:end],
            self.in_domain[start:end],
            self.flags[start:end],
            self.answerable[start:end],
            self.valid[start:end],
            self.posterior[start:end],
            None if self.crb_shape is None else self.crb_shape[start:end],
        )

    def put(self, index: np.ndarray, other: Fixes) -> None:
        """Overwrite the rows `index` (ascending row numbers) with `other`'s, in order."""
        for name in ("positions", "std", "residual", "in_domain", "answerable", "valid"):
            getattr(self, name)[index] = getattr(other, name)
        if self.crb_shape is not None:
            self.crb_shape[index] = np.nan if other.crb_shape is None else other.crb_shape
        for row, flags, path in zip(index.tolist(), other.flags, other.posterior, strict=True):
            self.flags[row], self.posterior[row] = flags, path

    def first_unanswerable(self) -> int | None:
        """The first row with no finite answer (readings at the edge of float64's range), or None."""
        return None if self.answerable.all() else int(np.argmin(self.answerable))


# The path an answer took (Fixes.posterior):
# - "network": refine off, the network's answer as is;
# - "root": the root of E(p) = m is the answer (noise-free, or with noise stated
#   where no posterior median explains the reading: its Cramer-Rao std);
# - "sampled": the posterior median by importance sampling (uncertainty.posterior_median);
# - "amortized": the bundle's amortized head's posterior median, with the
#   Cramer-Rao std at it, kept because it explains the reading (the chi-square gate).
POSTERIOR_PATHS = ("network", "root", "sampled", "amortized")
NETWORK, ROOT, SAMPLED, AMORTIZED = POSTERIOR_PATHS


class Localizer:
    """Network first guess + physics refinement + uncertainty, for one bundle.

    amortized: the bundle's amortized posterior head (efiln.network.AmortizedPredictor),
    or None. With noise stated inside what it covers, it answers instead of
    the sampler; rows its answer does not explain take the sampling path.
    """

    def __init__(
        self,
        predictor,
        layout: Layout,
        domain: Domain,
        floor: float = RELATIVE_GUARD,
        valid_max_std: float = DEFAULT_VALID_MAX_STD,
        amortized=None,
    ):
        self.predictor = predictor
        self.amortized = amortized
        self.layout = layout
        self.domain = domain
        self.floor = floor  # the noise model's relative guard (uncertainty.RELATIVE_GUARD), not a sensor's floor
        self.valid_max_std = valid_max_std
        lo, hi = np.asarray(domain.min), np.asarray(domain.max)
        self.span = float(np.max(hi - lo))
        self.max_step = MAX_STEP_SHARE * self.span
        axes = [
            np.linspace(a + RESTART_MARGIN * (b - a), b - RESTART_MARGIN * (b - a), RESTARTS_PER_AXIS)
            for a, b in zip(lo, hi, strict=False)
        ]
        self.restarts = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(3, -1)

    @classmethod
    def from_bundle(cls, bundle, **kwargs) -> Localizer:
        kwargs.setdefault("amortized", bundle.amortized)
        return cls(bundle.predictor, bundle.layout, bundle.domain, **kwargs)

    def localize(
        self,
        readings: np.ndarray,
        refine: bool = True,
        noise: float = 0.0,
        noise_floor: float = 0.0,
        z: np.ndarray | None = None,
        z_std: float | np.ndarray | None = None,
        amortized: bool = True,
    ) -> Fixes:
        """Positions, std, residual, in_domain, flags, validity and path for (N, 3) readings.

        noise: relative noise level; noise_floor: the sensor's absolute noise
        floor in V/m (sigma_i^2 = (noise |E_i|)^2 + noise_floor^2). z: (N,)
        measured local z, NaN where a row has none; z_std: its std in m, a
        number or (N,) (default DEFAULT_Z_STD). amortized: use the bundle's
        amortized head where it covers the request (False: the sampling
        path, the reference the head is held to).
        """
        readings = np.asarray(readings, dtype=np.float64)
        check_readings(readings)
        if not (np.isfinite(noise) and noise >= 0):
            raise ValueError("noise must be a finite number >= 0")
        if not (np.isfinite(noise_floor) and noise_floor >= 0):
            raise ValueError("noise_floor must be a finite number >= 0 (V/m)")
        depth = None if z is None else measured_depth(z, z_std, len(readings))
        # Overflow and division warnings are expected on the way (singular
        # rows, far-field trials); every result is checked, so keep logs quiet.
        head = self.amortized if amortized and refine else None
        with np.errstate(all="ignore"):
            if head is not None and noise > 0 and head.covers(float(noise), float(noise_floor), depth is not None):
                return self._amortized(readings, float(noise))
            return self._localize(readings, refine, float(noise), float(noise_floor), depth)

    def _amortized(self, readings, noise) -> Fixes:
        """The amortized head's answers, their Cramer-Rao std; the rows they do not explain, sampled.

        The head estimates the posterior median under the uniform prior on
        the domain, which lies in the domain: its answer is clipped there (a
        network's answer may stray a hair outside). It is kept where it
        explains the reading, chi-square within CHI2_GATE (the test the
        sampler's medians pass): elsewhere, a reading from outside the domain
        or a poor answer, the row takes the sampling path.
        """
        m = np.ascontiguousarray(readings.T)
        lo, hi = np.asarray(self.domain.min)[:, None], np.asarray(self.domain.max)[:, None]
        p = np.clip(np.ascontiguousarray(self.amortized.predict(readings, noise).T), lo, hi)
        e, jac = field_stacked(self.layout, p, jacobian=True)
        cov = covariance_from_jacobian(e, jac, 0.0, self.floor)  # per unit relative noise
        chi2 = np.sum(((e - m) / sigma(e, noise, self.floor)) ** 2, axis=0)  # uncertainty.chi_square, e known
        std = noise * np.sqrt(diagonal(cov))
        converged = np.ones(m.shape[1], dtype=bool)
        fixes = self._fixes(p, std, relative_miss(e, m), cov, converged, m, noise, 0.0, None, [AMORTIZED] * m.shape[1])
        fixes.crb_shape = np.moveaxis(cov, -1, 0).copy()  # per unit noise, at the answer
        rejected = np.flatnonzero(~(chi2 <= CHI2_GATE) | ~fixes.answerable)
        if rejected.size:
            fixes.put(rejected, self._localize(readings[rejected], True, noise, 0.0, None))
        return fixes

    def _localize(self, readings, refine, noise, noise_floor, depth) -> Fixes:
        m = np.ascontiguousarray(readings.T)
        guess = np.ascontiguousarray(self.predictor.predict(readings).T)
        if refine:
            p, converged, e, jac = (
                self._root(m, guess) if depth is None else self._root_aided(m, guess, noise, noise_floor, depth)
            )
        else:
            p, converged = guess, np.ones(m.shape[1], dtype=bool)
            e, jac = field_stacked(self.layout, p, jacobian=True)
        # The covariance is scale^2 x cov. Relative noise alone (no floor, no
        # depth): cov per unit noise, scale the level, and the flags read cov.
        # With a floor or a depth, which do not scale with the level: cov as
        # is (scale 1, or 0 noise-free), the flags' per unit noise at FLAG_NOISE.
        noisy = noise > 0 or noise_floor > 0
        if noise_floor == 0 and depth is None:
            cov, scale = covariance_from_jacobian(e, jac, 0.0, self.floor), noise
            flag_cov = cov
        else:
            information = None if depth is None else depth.information
            flag_cov = covariance_from_jacobian(e, jac, FLAG_NOISE, self.floor, noise_floor, information)
            flag_cov /= FLAG_NOISE * FLAG_NOISE
            cov, scale = flag_cov, 0.0
            if noisy:
                cov, scale = covariance_from_jacobian(e, jac, noise, self.floor, noise_floor, information), 1.0
        std = scale * np.sqrt(diagonal(cov))
        paths = [NETWORK if not refine else ROOT] * m.shape[1]
        if refine and noisy:
            p, std, sampled = self._posterior(m, p, std, cov, scale, noise, noise_floor, depth, guess)
            residual = self._misses(p, m)  # the answer moved off the root
            for row in np.flatnonzero(sampled).tolist():
                paths[row] = SAMPLED
        else:
            residual = relative_miss(e, m)
        return self._fixes(p, std, residual, flag_cov, converged, m, noise, noise_floor, depth, paths)

    def _fixes(self, p, std, residual, flag_cov, converged, m, noise, noise_floor, depth, paths) -> Fixes:
        """Fixes from the stacked answers: in_domain, flags, answerable and validity added."""
        positions = np.ascontiguousarray(p.T)
        in_domain = self.domain.contains(positions, tolerance=IN_DOMAIN_TOLERANCE)
        floor_share = None if noise_floor == 0 else noise_floor / np.sqrt(_squared(m))
        depth_miss = None if depth is None else np.abs(p[2] - depth.z) / depth.std
        codes = flag_codes(p, flag_cov, converged, residual, in_domain, noise, self.span, floor_share, depth_miss)
        flags = list(map(FLAG_SETS.__getitem__, codes.tolist()))
        answerable = np.isfinite(p).all(axis=0) & np.isfinite(std).all(axis=0) & np.isfinite(residual)
        std_rows = np.ascontiguousarray(std.T)
        ok = valid(in_domain, flags, std_rows, self.valid_max_std)
        return Fixes(positions, std_rows, residual, in_domain, flags, answerable, ok, paths)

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
        inside = self.domain.contains(p.T, tolerance=RETRY_OUTSIDE_SHARE * self.span)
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

    def _root_aided(self, m, guess, noise, noise_floor, depth):
        """_root for readings with a depth: rows without one go through _root as they are.

        A row with a depth solves the weighted least squares of its three
        field components (weights 1 / sigma_i at the reading, the noise model
        stated; noise-free, at NOISE_FREE_LEVEL) and (z - z_measured) / z_std,
        by depth-aided LM started from the network's x, y and the measured z.
        Rows LM leaves unfinished, outside the domain or with a cost beyond
        RETRY_DEPTH_COST are retried by Gauss-Newton from where LM stopped and
        from the retry grid's x, y at the measured z; a row keeps the lowest
        cost, preferring answers inside the domain within that cost.
        """
        aided = np.isfinite(depth.z)
        p, converged = np.empty_like(m), np.empty(m.shape[1], dtype=bool)
        e, jac = np.empty_like(m), np.empty((3, 3, m.shape[1]))
        plain = np.flatnonzero(~aided)
        if plain.size:
            p[:, plain], converged[plain], e[:, plain], jac[:, :, plain] = self._root(m[:, plain], guess[:, plain])
        rows = np.flatnonzero(aided)
        if rows.size == 0:
            return p, converged, e, jac
        mr, zm, wd = m[:, rows], depth.z[rows], 1.0 / depth.std[rows]
        level = noise if noise > 0 or noise_floor > 0 else NOISE_FREE_LEVEL
        w = 1.0 / sigma(mr, level, self.floor, noise_floor)
        start = np.vstack([guess[:2, rows], zm])
        pr, cr, er, jr = levenberg_marquardt_depth(self.layout, mr, w, zm, wd, start, self.max_step)
        cost = depth_cost(er, pr, mr, w, zm, wd)
        inside = self.domain.contains(pr.T, tolerance=RETRY_OUTSIDE_SHARE * self.span)
        retry = np.flatnonzero(~cr | (cost > RETRY_DEPTH_COST) | ~inside)
        if retry.size:
            grid = self.restarts[:2, ::RESTARTS_PER_AXIS]  # the grid's x, y (one per column of z)
            k = 1 + grid.shape[1]
            starts = np.empty((3, retry.size, k))
            starts[:, :, 0] = pr[:, retry]
            starts[:2, :, 1:] = grid[:, None, :]
            starts[2, :, 1:] = zm[retry, None]
            rep = (np.repeat(a, k, axis=-1) for a in (mr[:, retry], w[:, retry], zm[retry], wd[retry]))
            reps, repw, repz, repd = rep
            cand = newton_best_depth(self.layout, reps, repw, repz, repd, starts.reshape(3, -1), self.max_step)
            cand_cost = depth_cost(field_stacked(self.layout, cand)[0], cand, reps, repw, repz, repd)
            fits = cand_cost <= RETRY_DEPTH_COST
            rank = np.minimum(cand_cost, 1e300) - 2e300 * (fits & self.domain.contains(cand.T))
            pick = np.arange(retry.size) * k + np.argmin(rank.reshape(retry.size, k), axis=1)
            pr[:, retry] = cand[:, pick]
            cr[retry] = fits[pick]
            er[:, retry], jr[:, :, retry] = field_stacked(self.layout, pr[:, retry], jacobian=True)
        p[:, rows], converged[rows], e[:, rows], jac[:, :, rows] = pr, cr, er, jr
        return p, converged, e, jac

    def _posterior(self, m, root, std, cov, scale, noise, noise_floor, depth, guess):
        """Posterior median and spread where the reading plausibly comes from the domain.

        The proposal is centred on the root. A noisy reading can lack a root
        near its true point and fit a far twin exactly instead: rows that
        fail there are tried again centred on the network's guess (moved into
        the domain; with a depth, at the measured z). A median is kept only
        if it explains the reading (chi-square within the gate, counting the
        depth where there is one) from enough effective samples, so a
        reading from outside the domain is never pulled in: it keeps its
        root and its Cramer-Rao std. The covariance is scale^2 x cov.
        Returns positions, std and the mask of rows whose median was kept.
        """
        lo, hi = np.asarray(self.domain.min)[:, None], np.asarray(self.domain.max)[:, None]
        p, std = root.copy(), std.copy()
        pending = np.ones(root.shape[1], dtype=bool)
        if depth is not None:
            guess = np.vstack([guess[:2], np.where(np.isfinite(depth.z), depth.z, guess[2])])
            depth = Depth(
                np.where(np.isfinite(depth.z), depth.z, 0.0), np.where(np.isfinite(depth.z), depth.std, np.inf)
            )
        guess = np.clip(guess, lo, hi)
        attempts = ((root, cov, MIN_EFFECTIVE_SAMPLES), (guess, None, MIN_EFFECTIVE_SAMPLES_FALLBACK))
        for centre, centre_cov, min_ess in attempts:
            if centre_cov is None:
                centre_cov = self._covariance_at(centre, scale, noise, noise_floor, depth)
            spread = scale * np.sqrt(diagonal(centre_cov))
            near = np.all((centre >= lo - NEAR_SPREADS * spread) & (centre <= hi + NEAR_SPREADS * spread), axis=0)
            rows = np.flatnonzero(pending & near & np.all(spread < MAX_SPREAD_SHARE * (hi - lo), axis=0))
            if rows.size == 0:
                continue
            cov_rows = scale * scale * centre_cov[:, :, rows]
            if depth is None and noise_floor == 0:
                median, post_std, ess = posterior_median(
                    self.layout, self.domain, m[:, rows], centre[:, rows], cov_rows, noise, self.floor
                )
                chi2 = chi_square(self.layout, median, m[:, rows], noise, self.floor)
                gate = CHI2_GATE
            else:
                rows_depth = None if depth is None else depth.rows(rows)
                median, post_std, ess = posterior_median(
                    self.layout,
                    self.domain,
                    m[:, rows],
                    centre[:, rows],
                    cov_rows,
                    noise,
                    self.floor,
                    noise_floor=noise_floor,
                    depth=rows_depth,
                )
                chi2 = chi_square(self.layout, median, m[:, rows], noise, self.floor, noise_floor, rows_depth)
                gate = (
                    CHI2_GATE
                    if rows_depth is None
                    else np.where(np.isfinite(rows_depth.std), CHI2_GATE_DEPTH, CHI2_GATE)
                )
            good = np.all(np.isfinite(median), axis=0) & (ess >= min_ess) & (chi2 <= gate)
            p[:, rows[good]] = median[:, good]
            std[:, rows[good]] = post_std[:, good]
            pending[rows[good]] = False
        return p, std, ~pending

    def _covariance_at(self, p, scale, noise, noise_floor, depth):
        """The Cramer-Rao covariance at p, of the kind _localize made: per unit noise (scale = noise) or as is."""
        if depth is None and noise_floor == 0:
            return fisher_covariance(self.layout, p, 0.0, self.floor)
        information = None if depth is None else depth.information
        return fisher_covariance(self.layout, p, noise, self.floor, noise_floor, information)
