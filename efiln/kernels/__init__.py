"""The solver's compiled loops and its 3x3 algebra, each beside a plain reference.

Coordinates are stacked (3, N) and 3x3 matrices (3, 3, N), batch axis last.
The loops that step each row (root finding, flags) are compiled with numba;
they are the fast path, and the solver calls nothing else. Each has a
`*_reference` twin: the same algorithm one row at a time with np.linalg,
slow and meant to be read; tests/core/test_kernels.py holds the two alike.

- algebra: inverses, diagonals and Cholesky factors of stacked 3x3
  matrices, and the compiled symmetric solve;
- roots: Levenberg-Marquardt and the Newton retry, one loop each for rows
  with and without a measured depth; references: their plain twins;
- flags: each answer's flags as bits;
- answers: the answers at the roots of plain readings in one loop, whose
  reference is the numpy steps it stands for (uncertainty, flags, fixes).
"""

from efiln.kernels.algebra import capped, cholesky, diagonal, inverse3, solve_symmetric, solve_symmetric_reference
from efiln.kernels.flags import (
    AZIMUTH_SHARE,
    BELOW_FLOOR_MULTIPLE,
    FLAG_NAMES,
    FLAG_NOISE,
    RESIDUAL_LIMIT,
    RESIDUAL_NOISE_MULTIPLE,
    UNOBSERVABLE_STD_PER_NOISE,
    flag_codes,
    flag_codes_reference,
    residual_allowance,
)
from efiln.kernels.references import levenberg_marquardt_reference, newton_best_reference
from efiln.kernels.roots import Weights, levenberg_marquardt, newton_best

__all__ = [
    "AZIMUTH_SHARE",
    "BELOW_FLOOR_MULTIPLE",
    "FLAG_NAMES",
    "FLAG_NOISE",
    "RESIDUAL_LIMIT",
    "RESIDUAL_NOISE_MULTIPLE",
    "UNOBSERVABLE_STD_PER_NOISE",
    "Weights",
    "capped",
    "cholesky",
    "diagonal",
    "flag_codes",
    "flag_codes_reference",
    "inverse3",
    "levenberg_marquardt",
    "levenberg_marquardt_reference",
    "newton_best",
    "newton_best_reference",
    "residual_allowance",
    "solve_symmetric",
    "solve_symmetric_reference",
]
