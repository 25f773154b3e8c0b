"""The posterior median of each noisy reading where one explains it: the proposals the sampler tries in
turn, for the Localizer (efiln.solver.localizer), whose domain, root search and sampler it reads."""

from __future__ import annotations

import numpy as np

from efiln.kernels import FLAG_NOISE, capped, diagonal
from efiln.uncertainty import MIN_EFFECTIVE_SAMPLES, MIN_EFFECTIVE_SAMPLES_FALLBACK, Depth, sigma

# The posterior is sampled only for rows whose centre lies within this many spreads of the domain and
# whose spread is below this share of its sides.
NEAR_SPREADS = 3
MAX_SPREAD_SHARE = 0.5
# Wider rows (an azimuth barely fixed, an attitude error) are tried last with the proposal's axes capped
# at this share of the shortest side: a median inside that explains the reading beats a far root.
CAPPED_SPREAD_SHARE = 0.2
FLOORED_SPREAD_SHARE = 0.02  # and the last try's, from the domain's best fit, no thinner than this share


def posterior_medians(localizer, m, root, std, cov, scale, noise, noise_floor, depth, guess, precision=None):
    """Posterior median and spread where the reading plausibly comes from the domain.

    The proposal is centred on the root. A noisy reading can lack a root
    near its true point and fit a far twin exactly instead: rows that
    fail there are tried again centred on the network's guess (moved into
    the domain; with a depth, at the measured z). A median is kept only
    if it explains the reading (chi-square within the gate, counting the
    depth where there is one) from enough effective samples, so a
    reading from outside the domain is never pulled in: it keeps its
    root and its Cramer-Rao std. The covariance is scale^2 x cov.
    precision (3, 3, N): body-frame readings' inverse noise covariance
    (scale 1), read instead of the noise model.
    Returns positions, std and the mask of rows whose median was kept.
    """
    lo, hi = np.asarray(localizer.domain.min)[:, None], np.asarray(localizer.domain.max)[:, None]
    p, std = root.copy(), std.copy()
    pending = np.ones(root.shape[1], dtype=bool)
    if depth is not None:
        guess = np.vstack([guess[:2], np.where(np.isfinite(depth.z), depth.z, guess[2])])
        depth = Depth(np.where(np.isfinite(depth.z), depth.z, 0.0), np.where(np.isfinite(depth.z), depth.std, np.inf))
    guess = np.clip(guess, lo, hi)
    attempts = (
        (root, cov, MIN_EFFECTIVE_SAMPLES, False),
        (guess, None, MIN_EFFECTIVE_SAMPLES_FALLBACK, False),
        (guess, None, MIN_EFFECTIVE_SAMPLES_FALLBACK, True),
        (None, None, MIN_EFFECTIVE_SAMPLES_FALLBACK, False),
    )
    for centre, centre_cov, min_ess, cap in attempts:
        least = 0.0
        if not pending.any():
            break
        if centre is None:  # last: from the domain's own best fit
            centre = guess.copy()
            rows = np.flatnonzero(pending)
            weights = sigma(m[:, rows], noise if noise > 0 else FLAG_NOISE, localizer.floor, noise_floor) ** -2
            if precision is not None:
                weights = diagonal(precision[:, :, rows])
            centre[:, rows] = localizer.search.inside(m[:, rows], weights)
            cap, least = True, FLOORED_SPREAD_SHARE
        if centre_cov is None:
            centre_cov = localizer.sampler.covariance_at(centre, scale, noise, noise_floor, depth, precision)
        wide = scale * np.sqrt(diagonal(centre_cov))  # the Cramer-Rao spread there, before any cap
        if cap:
            side = np.min(hi - lo) / max(scale, 1e-300)
            centre_cov = capped(centre_cov, (CAPPED_SPREAD_SHARE * side) ** 2, (least * side) ** 2)
        spread = scale * np.sqrt(diagonal(centre_cov))
        near = np.all((centre >= lo - NEAR_SPREADS * spread) & (centre <= hi + NEAR_SPREADS * spread), axis=0)
        rows = np.flatnonzero(pending & near & np.all(spread < MAX_SPREAD_SHARE * (hi - lo), axis=0))
        if rows.size == 0:
            continue
        cov_rows = scale * scale * centre_cov[:, :, rows]
        rows_depth = None if depth is None else depth.rows(rows)
        rows_precision = None if precision is None else precision[:, :, rows]
        median, post_std, good = localizer.sampler.sampled(
            m[:, rows], centre[:, rows], cov_rows, noise, noise_floor, rows_depth, rows_precision, min_ess
        )
        if cap:  # a capped proposal sees no wider than itself: the spread is at least the bound's,
            # up to a uniform spread over the domain
            post_std = np.maximum(post_std, np.minimum(wide[:, rows], (hi - lo) / np.sqrt(12.0)))
        post_std = localizer.sampler.unseen(
            median, post_std, spread[:, rows], scale, noise, noise_floor, rows_depth, rows_precision
        )
        p[:, rows[good]] = median[:, good]
        std[:, rows[good]] = post_std[:, good]
        pending[rows[good]] = False
    return p, std, ~pending
