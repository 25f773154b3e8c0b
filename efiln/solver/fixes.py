"""What the solver answers: `Fixes`, the path each answer took, and the validity rule."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.kernels import FLAG_NAMES

# Every combination of flags, as one shared tuple, indexed by its bits.
FLAG_SETS = tuple(
    tuple(name for bit, name in enumerate(FLAG_NAMES) if code >> bit & 1) for code in range(1 << len(FLAG_NAMES))
)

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


# The same rule read from flag codes (bit b: FLAG_NAMES[b]), each code judged once here.
_CLEAN_CODES = np.array([INVALIDATING_FLAGS.isdisjoint(flags) for flags in FLAG_SETS])


def valid_codes(in_domain: np.ndarray, codes: np.ndarray, std: np.ndarray, max_std: float) -> np.ndarray:
    """valid() for rows whose flags are given as codes (N,) int, std (N, 3) in m."""
    # logical_and.reduce, not .all(): the same in C, without ndarray.all's Python wrapper
    return in_domain & _CLEAN_CODES[codes] & np.logical_and.reduce(std <= max_std, axis=1)


# The path an answer took (Fixes.posterior):
# - "network": refine off, the network's answer as is;
# - "root": the root of E(p) = m is the answer (noise-free, or with noise stated
#   where no posterior median explains the reading: its Cramer-Rao std);
# - "sampled": the posterior median by importance sampling (uncertainty.posterior_median);
# - "amortized": the bundle's amortized head's posterior median, with the
#   Cramer-Rao std at it, kept because it explains the reading (the chi-square gate).
POSTERIOR_PATHS = ("network", "root", "sampled", "amortized")
NETWORK, ROOT, SAMPLED, AMORTIZED = POSTERIOR_PATHS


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
    # (N,) or None: the chi-square of each reading that over-determines its answer (a depth beside the
    # field: one degree of freedom), at its best fit, with noise stated; NaN for the other rows. The
    # evidence that the layout's field is off (a drift), which a reading with three components alone hides.
    fit_chi2: np.ndarray | None = None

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
            None if self.fit_chi2 is None else self.fit_chi2[start:end],
        )

    def put(self, index: np.ndarray, other: Fixes) -> None:
        """Overwrite the rows `index` (ascending row numbers) with `other`'s, in order."""
        for name in ("positions", "std", "residual", "in_domain", "answerable", "valid"):
            getattr(self, name)[index] = getattr(other, name)
        if self.crb_shape is not None:
            self.crb_shape[index] = np.nan if other.crb_shape is None else other.crb_shape
        if self.fit_chi2 is not None or other.fit_chi2 is not None:
            if self.fit_chi2 is None:
                self.fit_chi2 = np.full(len(self.positions), np.nan)
            self.fit_chi2[index] = np.nan if other.fit_chi2 is None else other.fit_chi2
        for row, flags, path in zip(index.tolist(), other.flags, other.posterior, strict=True):
            self.flags[row], self.posterior[row] = flags, path

    def first_unanswerable(self) -> int | None:
        """The first row with no finite answer (readings at the edge of float64's range), or None."""
        return first_false(self.answerable)


def first_false(mask: np.ndarray) -> int | None:
    """The flat index of a boolean array's first False, or None: one argmin, where `not mask.all()` and then
    argmin would cost two calls, and ndarray.all's is several times argmin's (a share of a small request)."""
    if mask.size == 0:
        return None
    first = int(mask.argmin())  # 0 where every value is True
    return None if mask.flat[first] else first


def merged(count: int, parts: list[tuple[np.ndarray, Fixes]]) -> Fixes:
    """One Fixes of `count` rows from parts, each (its ascending row numbers, its Fixes)."""
    out = Fixes(
        np.empty((count, 3)), np.empty((count, 3)), np.empty(count), np.zeros(count, dtype=bool), [()] * count,
        np.zeros(count, dtype=bool), np.zeros(count, dtype=bool), [ROOT] * count, np.full((count, 3, 3), np.nan),
        np.full(count, np.nan),
    )  # fmt: skip
    for index, part in parts:
        out.put(index, part)
    return out
