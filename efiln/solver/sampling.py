"""The posterior's sampling for the Localizer: one proposal's answers, and the spread a sample cannot see."""

from __future__ import annotations

import numpy as np

from efiln.kernels import diagonal
from efiln.kernels.posterior import posterior_rows
from efiln.physics import Domain, Layout, field_stacked
from efiln.uncertainty import (
    CHI2_GATE,
    CHI2_GATE_DEPTH,
    POSTERIOR_SAMPLES,
    PROPOSAL_SCALE,
    chi_square,
    covariance_from_precision,
    fisher_covariance,
    posterior_samples,
    posterior_summary,
    standard_samples,
)


class Sampler:
    """A layout's posterior over its domain, sampled row by row around given centres."""

    def __init__(self, layout: Layout, domain: Domain, floor: float):
        self.layout = layout
        self.domain = domain
        self.floor = floor

    def unseen(self, answer, post_std, proposal, scale, noise, noise_floor, depth, precision):
        """The spread (3, n): where the Cramer-Rao spread at the answer exceeds the proposal's, widened, the
        sample saw part of a wider posterior (a twin, a bent ridge): the bound's there, up to a uniform one."""
        lo, hi = np.asarray(self.domain.min)[:, None], np.asarray(self.domain.max)[:, None]
        at = scale * np.sqrt(diagonal(self.covariance_at(answer, scale, noise, noise_floor, depth, precision)))
        unseen = at > PROPOSAL_SCALE * proposal
        return np.where(unseen, np.maximum(post_std, np.minimum(at, (hi - lo) / np.sqrt(12.0))), post_std)

    def sampled(self, m, centre, cov, noise, noise_floor, depth, precision, min_ess):
        """One proposal's answers (3, n), their spread (3, n), and which rows it answers (n,).

        A row is answered by its posterior median where that explains the
        reading (chi-square within the gate, counting the depth where there is
        one) from at least min_ess effective samples; where the median does not
        (a posterior bent along an arc: an azimuth the reading barely fixes,
        an attitude error) by its best-weighted sample if that does, so the
        answer still lies where the reading could come from.
        """
        if precision is None:
            cand, w = posterior_samples(
                self.layout, self.domain, m, centre, cov, noise, self.floor, noise_floor=noise_floor, depth=depth
            )
            median, post_std, ess = posterior_summary(cand, w)
            best = cand[:, np.arange(m.shape[1]), np.argmax(w, axis=1)]
        else:  # the compiled twin of the two calls above, with a precision (efiln.kernels.posterior)
            z = standard_samples(POSTERIOR_SAMPLES)
            rows_depth = None if depth is None else (depth.z, depth.std)
            median, post_std, ess, best = posterior_rows(
                self.layout, self.domain, m, centre, cov, precision, z, PROPOSAL_SCALE, rows_depth
            )
        # A row without a depth has an infinite std here: its gate is the field's alone.
        gate = CHI2_GATE if depth is None else np.where(np.isfinite(depth.std), CHI2_GATE_DEPTH, CHI2_GATE)
        sampled = np.all(np.isfinite(median), axis=0) & (ess >= min_ess)
        good = sampled & (chi_square(self.layout, median, m, noise, self.floor, noise_floor, depth, precision) <= gate)
        bent = np.flatnonzero(sampled & ~good)
        if bent.size:
            best = best[:, bent]
            part = None if depth is None else depth.rows(bent)
            part_precision = None if precision is None else precision[:, :, bent]
            fits = chi_square(self.layout, best, m[:, bent], noise, self.floor, noise_floor, part, part_precision)
            fits = fits <= (gate if np.ndim(gate) == 0 else gate[bent])
            median[:, bent[fits]] = best[:, fits]
            good[bent[fits]] = True
        return median, post_std, good

    def covariance_at(self, p, scale, noise, noise_floor, depth, precision=None):
        """The Cramer-Rao covariance at p, of the kind _localize made: per unit noise (scale = noise) or as is."""
        if precision is not None:
            jac = field_stacked(self.layout, p, jacobian=True)[1]
            return covariance_from_precision(jac, precision, None if depth is None else depth.information)
        if depth is None and noise_floor == 0:
            return fisher_covariance(self.layout, p, 0.0, self.floor)
        information = None if depth is None else depth.information
        return fisher_covariance(self.layout, p, noise, self.floor, noise_floor, information)
