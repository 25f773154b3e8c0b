"""From readings to positions with an honest error bar.

The network gives a first guess; the forward model is known exactly, so the
solver finishes the job:

1. Levenberg-Marquardt on E(p) = m, batched over rows, float64, started from
   the network. Three readings, three unknowns: noise-free, the root is the
   true point to float64 precision. Rows it cannot finish (a poor start, a
   far twin root) are retried with plain Newton steps from where it stopped
   and from a grid of starts across the domain. A measured depth adds a
   fourth residual to the same loops.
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

The rooms: localizer (the Localizer, which orchestrates), search (the root
and its retries), readings (what is accepted), fixes (what is answered, and
the validity rule). The compiled loops are efiln.kernels', the noise model,
Cramer-Rao covariance and posterior efiln.uncertainty's. Internally
coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch axis last.
"""

from efiln.kernels import FLAG_NAMES
from efiln.solver.fixes import (
    AMORTIZED,
    DEFAULT_VALID_MAX_STD,
    FLAG_SETS,
    INVALIDATING_FLAGS,
    NETWORK,
    POSTERIOR_PATHS,
    ROOT,
    SAMPLED,
    Fixes,
    first_false,
    valid,
)
from efiln.solver.localizer import Localizer
from efiln.solver.readings import DEFAULT_Z_STD, ReadingsError, check_readings, measured_depth, relative_miss
from efiln.uncertainty import CHI2_GATE, CHI2_GATE_DEPTH, fisher_covariance

__all__ = [
    "AMORTIZED",
    "CHI2_GATE",
    "CHI2_GATE_DEPTH",
    "DEFAULT_VALID_MAX_STD",
    "DEFAULT_Z_STD",
    "FLAG_NAMES",
    "FLAG_SETS",
    "INVALIDATING_FLAGS",
    "NETWORK",
    "POSTERIOR_PATHS",
    "ROOT",
    "SAMPLED",
    "Fixes",
    "Localizer",
    "ReadingsError",
    "check_readings",
    "first_false",
    "fisher_covariance",
    "measured_depth",
    "relative_miss",
    "valid",
]
