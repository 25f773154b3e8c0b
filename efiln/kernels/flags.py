"""Each answer's flags as bits: the compiled rule and its plain reference.

A flag code is an int64 per row, bit b standing for FLAG_NAMES[b].
"""

from __future__ import annotations

import numpy as np

from efiln.jit import inlined
from efiln.physics import compiled, loop_input

# A direction is unobservable where 5 % noise would leave more than a quarter
# of the domain's span uncertain along it: std per unit noise > 5 x span.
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


@inlined  # the rule for one row, in each loop that flags (here and efiln.kernels.answers)
def flag_code(x, y, c00, c11, c01, c10, c22, converged, residual, in_domain, allowance, depth_miss, below, span):
    """One row's flags as bits, in FLAG_NAMES' order: position (x, y), covariance entries per unit noise."""
    total = c00 + c11 + c22  # >= the largest eigenvalue
    # The variance along the azimuth: the horizontal tangent (-y, x, 0).
    norm = max(np.sqrt(x**2 + y**2), 1e-300)
    tx, ty = -y / norm, x / norm
    azimuth_var = tx * tx * c00 + tx * ty * (c01 + c10) + ty * ty * c11
    unobservable = not (np.sqrt(total) <= UNOBSERVABLE_STD_PER_NOISE * span)  # NaN included
    along_azimuth = azimuth_var >= AZIMUTH_SHARE * total
    return (
        (not converged)
        | (unobservable and along_azimuth) << 1
        | (unobservable and not along_azimuth) << 2
        | (not in_domain) << 3
        | (not (residual <= allowance and depth_miss <= RESIDUAL_NOISE_MULTIPLE)) << 4
        | below << 5
    )


@compiled
def _flag_codes(p, unit_cov, converged, residual, in_domain, allowance, depth_miss, below_floor, span, codes):
    """Each row's flags as bits (flag_code)."""
    for n in range(p.shape[1]):
        codes[n] = flag_code(
            p[0, n], p[1, n], unit_cov[0, 0, n], unit_cov[1, 1, n], unit_cov[0, 1, n], unit_cov[1, 0, n],
            unit_cov[2, 2, n], converged[n], residual[n], in_domain[n], allowance[n], depth_miss[n],
            below_floor[n], span,
        )  # fmt: skip


def residual_allowance(
    noise: float, floor_share: np.ndarray | None, count: int, attitude_share: np.ndarray | None = None
) -> np.ndarray:
    """The relative residual (N,) beyond which a reading is inconsistent.

    RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE x the reading's relative noise:
    `noise`, plus with a floor sqrt(3) floor / |m| (floor_share = floor / |m|),
    the floor's share of the vector's noise, plus a body-frame reading's
    attitude error as a share of |m| (attitude_share: sqrt(trace(J S J^T)) / |m|).
    """
    relative = np.full(count, float(noise))
    if floor_share is not None:
        relative = relative + np.sqrt(3.0) * floor_share
    if attitude_share is not None:
        relative = relative + attitude_share
    return RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE * relative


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
    attitude_share: np.ndarray | None = None,
) -> np.ndarray:
    """Each row's flags as an int64 code, bit b for FLAG_NAMES[b].

    p (3, N) positions, unit_cov (3, 3, N) their covariance per unit relative
    noise (at FLAG_NOISE where a floor or a depth enters it), converged,
    residual, in_domain (N,); span: the domain's largest side. floor_share
    (N,): noise_floor / |m| (None: no floor); depth_miss (N,):
    |z - z_measured| / z_std (None, or 0 where a row has no depth);
    attitude_share (N,): a body-frame reading's attitude error over |m| (None: none).
    """
    count = p.shape[1]
    allowance = residual_allowance(noise, floor_share, count, attitude_share)
    below = np.zeros(count, dtype=bool) if floor_share is None else floor_share * BELOW_FLOOR_MULTIPLE > 1.0
    miss = np.zeros(count) if depth_miss is None else loop_input(depth_miss)
    codes = np.empty(count, dtype=np.int64)
    _flag_codes(p, loop_input(unit_cov), converged, residual, in_domain, allowance, miss, below, span, codes)
    return codes


@np.errstate(invalid="ignore")  # NaN and inf covariances are flagged, not warned about
def flag_codes_reference(
    p,
    unit_cov,
    converged,
    residual,
    in_domain,
    noise: float,
    span: float,
    floor_share=None,
    depth_miss=None,
    attitude_share=None,
) -> np.ndarray:
    """flag_codes, one row at a time, naming each flag before packing the bits."""
    codes = np.zeros(p.shape[1], dtype=np.int64)
    for row in range(p.shape[1]):
        relative_noise = noise + (0.0 if floor_share is None else np.sqrt(3.0) * floor_share[row])
        relative_noise += 0.0 if attitude_share is None else attitude_share[row]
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
