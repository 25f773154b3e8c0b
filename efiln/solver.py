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

from efiln.kernels import FLAG_NAMES, diagonal, flag_codes, levenberg_marquardt, newton_best
from efiln.physics import Domain, Layout, field_stacked
from efiln.uncertainty import (
    CHI2_GATE,
    MIN_EFFECTIVE_SAMPLES,
    MIN_EFFECTIVE_SAMPLES_FALLBACK,
    NOISE_FLOOR,
    chi_square,
    covariance_from_jacobian,
    fisher_covariance,
    posterior_median,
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
INVALIDATING_FLAGS = frozenset({"not-converged", "out-of-domain", "inconsistent-reading"})
DEFAULT_VALID_MAX_STD = 5.0  # m, per axis; the service's EFILN_VALID_MAX_STD


def valid(in_domain: np.ndarray, flags, std: np.ndarray, max_std: float = DEFAULT_VALID_MAX_STD) -> np.ndarray:
    """The validity rule, per row: in_domain (N,), flags (N tuples), std (N, 3) in m."""
    std = np.asarray(std, dtype=np.float64).reshape(-1, 3)
    clean = np.fromiter((INVALIDATING_FLAGS.isdisjoint(f) for f in flags), dtype=bool, count=len(std))
    with np.errstate(invalid="ignore"):
        bounded = np.all(std <= max_std, axis=1)  # NaN is not bounded
    return np.asarray(in_domain, dtype=bool) & clean & bounded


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
        self.max_step = MAX_STEP_SHARE * self.span
        axes = [
            np.linspace(a + RESTART_MARGIN * (b - a), b - RESTART_MARGIN * (b - a), RESTARTS_PER_AXIS)
            for a, b in zip(lo, hi, strict=False)
        ]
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
        in_domain = self.domain.contains(positions, tolerance=IN_DOMAIN_TOLERANCE)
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
        attempts = ((root, unit_cov, MIN_EFFECTIVE_SAMPLES), (guess, None, MIN_EFFECTIVE_SAMPLES_FALLBACK))
        for centre, cov, min_ess in attempts:
            if cov is None:
                cov = fisher_covariance(self.layout, centre, 0.0, self.floor)
            spread = noise * np.sqrt(diagonal(cov))
            near = np.all((centre >= lo - NEAR_SPREADS * spread) & (centre <= hi + NEAR_SPREADS * spread), axis=0)
            rows = np.flatnonzero(pending & near & np.all(spread < MAX_SPREAD_SHARE * (hi - lo), axis=0))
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
        codes = flag_codes(p, unit_cov, converged, residual, in_domain, noise, self.span)
        return list(map(FLAG_SETS.__getitem__, codes.tolist()))
