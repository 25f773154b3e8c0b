"""The Localizer: a bundle's network guess, refined to the root, with its uncertainty and flags.

The steps, over whole batches: the network's first guess; the root of
E(p) = m (efiln.solver.search); the Cramer-Rao covariance there and, with
noise stated, the posterior median (efiln.solver.posterior), or the bundle's
amortized head where it covers the request; each answer's flags
(efiln.kernels.flags) and validity (efiln.solver.fixes).
"""

from __future__ import annotations

import math

import numpy as np

from efiln.attitude import Attitude, NoiseParts
from efiln.kernels import FLAG_NOISE, diagonal, flag_codes, inverse3
from efiln.kernels.answers import root_answers
from efiln.physics import Domain, Layout, field_stacked
from efiln.solver.fixes import (
    AMORTIZED,
    DEFAULT_VALID_MAX_STD,
    FLAG_SETS,
    NETWORK,
    ROOT,
    SAMPLED,
    Fixes,
    merged,
    valid,
    valid_codes,
)
from efiln.solver.posterior import posterior_medians
from efiln.solver.readings import (
    ReadingsError,
    check_readings,
    corrected,
    depth_rows,
    measured_depth,
    relative_miss,
    source_scales,
    squared,
)
from efiln.solver.sampling import Sampler
from efiln.solver.search import RootSearch
from efiln.uncertainty import (
    CHI2_GATE,
    INFORMATION_GUARD,
    RELATIVE_GUARD,
    chi_square,
    covariance_from_jacobian,
    covariance_from_precision,
)

IN_DOMAIN_TOLERANCE = 1e-9  # m: an answer on a face is in the domain
# A body-frame reading's noise kept this far (relative to |m|) from singular: an attitude error alone
# keeps the field's magnitude, a shell much thinner than this the sampler cannot follow. Below any sensor.
BODY_GUARD = 3e-3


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
        self.search = RootSearch(layout, domain, floor)
        self.sampler = Sampler(layout, domain, floor)
        self.span = self.search.span
        self._faces = domain.faces(IN_DOMAIN_TOLERANCE)  # as Domain.contains judges in_domain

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
        attitude: Attitude | None = None,
        source_scale: float | np.ndarray | None = None,
    ) -> Fixes:
        """Positions, std, residual, in_domain, flags, validity and path for (N, 3) readings.

        noise: relative noise level; noise_floor: the sensor's absolute noise
        floor in V/m (sigma_i^2 = (noise |E_i|)^2 + noise_floor^2). z: (N,)
        measured local z, NaN where a row has none; z_std: its std in m, a
        number or (N,) (default DEFAULT_Z_STD). amortized: use the bundle's
        amortized head where it covers the request (False: the sampling
        path, the reference the head is held to). attitude: the rows it states
        (Attitude.stated) are body-frame readings, in the sensor's frame
        (efiln.attitude); their positions are the layout frame's, as every row's.
        source_scale: the source's measured current over its nominal, a number or
        (N,): the field scales with it, so the reading is divided by it (and the
        floor with it). Every reading is first corrected by the layout's sensor.
        """
        readings = np.asarray(readings, dtype=np.float64)
        if not (math.isfinite(noise) and noise >= 0):
            raise ValueError("noise must be a finite number >= 0")
        if not (math.isfinite(noise_floor) and noise_floor >= 0):
            raise ValueError("noise_floor must be a finite number >= 0 (V/m)")
        scales = source_scales(source_scale, len(readings)) if readings.ndim == 2 else None
        if scales is not None and noise_floor > 0 and np.ptp(scales) > 0:  # a floor per scale
            return self._by_scale(readings, scales, refine, noise, noise_floor, z, z_std, amortized, attitude)
        readings = corrected(readings, self.layout.sensor, scales)
        noise_floor = noise_floor if scales is None else noise_floor / float(scales[0])
        check_readings(readings)
        depth = None if z is None else measured_depth(z, z_std, len(readings))
        # Overflow and division warnings are expected on the way (singular
        # rows, far-field trials); every result is checked, so keep logs quiet.
        head = self.amortized if amortized and refine else None
        if attitude is not None and len(attitude.radians) != len(readings):
            raise ReadingsError(
                f"attitude must hold one row per reading ({len(readings)}), got {len(attitude.radians)}"
            )
        if attitude is not None and attitude.stated.any():
            with np.errstate(all="ignore"):
                return self._with_attitude(readings, refine, float(noise), float(noise_floor), depth, attitude, head)
        with np.errstate(all="ignore"):
            return self._layout_frame(readings, refine, float(noise), float(noise_floor), depth, head)

    def _by_scale(self, readings, scales, refine, noise, noise_floor, z, z_std, amortized, attitude) -> Fixes:
        """localize() on each group of rows sharing a source scale, whose floor it divides alike."""
        parts = []
        for scale in np.unique(scales):
            rows = np.flatnonzero(scales == scale)
            std = z_std if np.ndim(z_std) == 0 else np.asarray(z_std)[rows]
            part = self.localize(
                readings[rows], refine, noise, noise_floor, None if z is None else np.asarray(z)[rows], std,
                amortized, None if attitude is None else attitude.rows(rows), scale,
            )  # fmt: skip
            parts.append((rows, part))
        return merged(len(readings), parts)

    def _layout_frame(self, readings, refine, noise, noise_floor, depth, head) -> Fixes:
        """Layout-frame readings: the amortized head where it covers them, else the root and the sampler."""
        if head is not None and noise > 0 and head.covers(noise, noise_floor, depth is not None):
            return self._amortized(readings, noise)
        return self._localize(readings, refine, noise, noise_floor, depth)

    def _with_attitude(self, readings, refine, noise, noise_floor, depth, attitude: Attitude, head) -> Fixes:
        """The body-frame rows by _body, the others as without an attitude."""
        body = attitude.stated
        rows, others = np.flatnonzero(body), np.flatnonzero(~body)
        part = self._body(readings[rows], refine, noise, noise_floor, depth_rows(depth, rows), attitude.rows(rows))
        if others.size == 0:
            return part
        rest = self._layout_frame(readings[others], refine, noise, noise_floor, depth_rows(depth, others), head)
        return merged(len(readings), [(rows, part), (others, rest)])

    def _body(self, readings, refine, noise, noise_floor, depth, attitude: Attitude) -> Fixes:
        """Body-frame readings (every row with an attitude), in the layout frame with their full noise.

        Turned into the layout frame, a reading's noise is no longer per layout
        axis: its covariance C (efiln.attitude: the sensor's channels and the
        attitude error) is full, and the Cramer-Rao covariance, the posterior
        and the chi-square gate read its inverse. The root is the reading's as
        without attitude (three residuals, three unknowns); with a depth the
        weighted root weighs each component by 1 / sqrt(C_ii), a start for the
        posterior. Noise-free with an exact attitude, the layout-frame path as is.
        """
        m = np.ascontiguousarray(attitude.to_layout(readings).T)
        if not (noise > 0 or noise_floor > 0 or (attitude.std > 0).any()):
            return self._localize(m.T, refine, 0.0, 0.0, depth)
        guard = np.eye(3)[:, :, None] * (BODY_GUARD * BODY_GUARD * squared(m))
        parts = NoiseParts.of(attitude, readings)
        noise_cov = np.moveaxis(parts.covariance(noise, noise_floor), 0, -1) + guard
        precision = inverse3(noise_cov)
        guess = np.ascontiguousarray(self.predictor.predict(m.T).T)
        weights = None if depth is None else 1.0 / np.sqrt(diagonal(noise_cov))
        p, converged, e, jac = self._roots(m, guess, refine, noise, noise_floor, depth, weights)
        root = p
        information = None if depth is None else depth.information
        cov = covariance_from_precision(jac, precision, information)
        flag_noise = np.moveaxis(parts.covariance(FLAG_NOISE, noise_floor), 0, -1) + guard
        flag_cov = covariance_from_precision(jac, inverse3(flag_noise), information) / (FLAG_NOISE * FLAG_NOISE)
        std = np.sqrt(diagonal(cov))
        p, std, residual, paths = self._answers(
            m, p, e, std, cov, 1.0, noise, noise_floor, depth, guess, refine, True, precision
        )
        share = np.sqrt(np.einsum("nii->n", parts.turned) / squared(m))  # the attitude error's share of |m|
        fixes = self._fixes(p, std, residual, flag_cov, converged, m, noise, noise_floor, depth, paths, share)
        fixes.crb_shape = np.moveaxis(cov, -1, 0).copy()
        fixes.fit_chi2 = self._fit_chi2(m, root, p, noise, noise_floor, depth, precision)
        return fixes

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
        fixes, cov, chi2 = self._at_roots(m, p, np.ones(m.shape[1], dtype=bool), e, jac, noise, AMORTIZED)
        fixes.crb_shape = np.moveaxis(cov, -1, 0).copy()  # per unit noise, at the answer
        rejected = np.flatnonzero(~(chi2 <= CHI2_GATE) | ~fixes.answerable)
        if rejected.size:
            fixes.put(rejected, self._localize(readings[rejected], True, noise, 0.0, None))
        return fixes

    def _localize(self, readings, refine, noise, noise_floor, depth) -> Fixes:
        m = np.ascontiguousarray(readings.T)
        guess = np.ascontiguousarray(self.predictor.predict(readings).T)
        p, converged, e, jac = self._roots(m, guess, refine, noise, noise_floor, depth)
        if noise_floor == 0 and depth is None and not (refine and noise > 0):
            return self._at_roots(m, p, converged, e, jac, noise, ROOT if refine else NETWORK)[0]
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
        root = p
        p, std, residual, paths = self._answers(
            m, p, e, std, cov, scale, noise, noise_floor, depth, guess, refine, noisy
        )
        fixes = self._fixes(p, std, residual, flag_cov, converged, m, noise, noise_floor, depth, paths)
        if noisy:
            fixes.fit_chi2 = self._fit_chi2(m, root, p, noise, noise_floor, depth)
        return fixes

    def _at_roots(self, m, p, converged, e, jac, noise, path) -> tuple[Fixes, np.ndarray, np.ndarray]:
        """The fixes where the answers are the points p as found (roots; guesses, refine off; the amortized
        head's), with no floor nor depth, all taking `path`; with the covariance per unit noise (3, 3, N)
        and the chi-square at `noise`: _localize's and _fixes' steps in one compiled loop (kernels.answers)."""
        cov, std, residual, in_domain, answerable, codes, chi2 = root_answers(
            m, p, e, jac, converged, noise, self.floor, INFORMATION_GUARD, self._faces, self.span
        )
        flags = list(map(FLAG_SETS.__getitem__, codes.tolist()))
        std_rows = np.ascontiguousarray(std.T)
        ok = valid_codes(in_domain, codes, std_rows, self.valid_max_std)
        fixes = Fixes(np.ascontiguousarray(p.T), std_rows, residual, in_domain, flags, answerable, ok, [path] * len(ok))
        return fixes, cov, chi2

    def _fit_chi2(self, m, root, answer, noise, noise_floor, depth, precision=None):
        """Each row's chi-square at its best fit where a depth over-determines it (NaN elsewhere): the
        lesser of the root's (the weighted least squares) and the answer's, both bounds on the least."""
        if depth is None:
            return None
        at = [chi_square(self.layout, p, m, noise, self.floor, noise_floor, depth, precision) for p in (root, answer)]
        return np.fmin(*at)

    def _roots(self, m, guess, refine, noise, noise_floor, depth, field_weights=None):
        """Each row's root from the network's guess (with a depth, the weighted one), or the guess as is
        (refine off): positions, converged, and the field and Jacobian there."""
        if not refine:
            return (guess, np.ones(m.shape[1], dtype=bool), *field_stacked(self.layout, guess, jacobian=True))
        if depth is None:
            return self.search.plain(m, guess)
        return self.search.aided(m, guess, noise, noise_floor, depth, field_weights)

    def _answers(self, m, p, e, std, cov, scale, noise, noise_floor, depth, guess, refine, noisy, precision=None):
        """The answers from the roots: refined with noise stated, the posterior's where a median explains the
        reading, the roots' elsewhere; positions, std, residual and each one's path."""
        paths = [NETWORK if not refine else ROOT] * m.shape[1]
        if not (refine and noisy):
            return p, std, relative_miss(e, m), paths
        p, std, sampled = posterior_medians(self, m, p, std, cov, scale, noise, noise_floor, depth, guess, precision)
        for row in np.flatnonzero(sampled).tolist():
            paths[row] = SAMPLED
        return p, std, self._misses(p, m), paths  # the answer moved off the root

    def _fixes(
        self, p, std, residual, flag_cov, converged, m, noise, noise_floor, depth, paths, attitude_share=None
    ) -> Fixes:
        """Fixes from the stacked answers: in_domain, flags, answerable and validity added."""
        positions = np.ascontiguousarray(p.T)
        in_domain = self.domain.contains(positions, tolerance=IN_DOMAIN_TOLERANCE)
        floor_share = None if noise_floor == 0 else noise_floor / np.sqrt(squared(m))
        depth_miss = None if depth is None else depth.miss(p[2])
        codes = flag_codes(
            p, flag_cov, converged, residual, in_domain, noise, self.span, floor_share, depth_miss, attitude_share
        )
        flags = list(map(FLAG_SETS.__getitem__, codes.tolist()))
        answerable = np.isfinite(p).all(axis=0) & np.isfinite(std).all(axis=0) & np.isfinite(residual)
        std_rows = np.ascontiguousarray(std.T)
        ok = valid(in_domain, flags, std_rows, self.valid_max_std)
        return Fixes(positions, std_rows, residual, in_domain, flags, answerable, ok, paths)

    def misfit(self, positions: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """Relative misfit |E(p) - m| / |m| of (N, 3) positions against (N, 3) readings (sensor-corrected)."""
        p = np.ascontiguousarray(np.asarray(positions, dtype=np.float64).T)
        m = np.ascontiguousarray(corrected(np.asarray(readings, dtype=np.float64), self.layout.sensor, None).T)
        with np.errstate(all="ignore"):
            return self._misses(p, m)

    def _misses(self, p, m):
        """Relative misfit |E(p) - m| / |m| per column; inf where not finite."""
        return relative_miss(field_stacked(self.layout, p)[0], m)
