"""3x3 algebra over stacked matrices (3, 3, N), batch axis last, and one compiled symmetric solve."""

from __future__ import annotations

import numpy as np

from efiln.physics import compiled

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
    """The diagonals (3, N) of 3x3 matrices stacked (3, 3, N)."""
    return np.einsum("iin->in", a)


def cholesky(cov: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Lower Cholesky factors of (3, 3, N) SPD matrices, as a dict (i, j) -> (N,).

    Pivots that rounding drives below zero are clipped to zero rather than
    made NaN.
    """
    a, b, c, d, e, f = cov[0, 0], cov[1, 1], cov[2, 2], cov[0, 1], cov[0, 2], cov[1, 2]
    l00 = np.sqrt(a)
    l10, l20 = d / l00, e / l00
    l11 = np.sqrt(np.maximum(b - l10 * l10, 0))
    l21 = (f - l20 * l10) / l11
    l22 = np.sqrt(np.maximum(c - l20 * l20 - l21 * l21, 0))
    return {(0, 0): l00, (1, 0): l10, (2, 0): l20, (1, 1): l11, (2, 1): l21, (2, 2): l22}


@compiled
def solve_symmetric_entries(xx, yy, zz, xy, xz, yz, vx, vy, vz):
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


def solve_symmetric(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The compiled solve of one symmetric 3x3 system a (3, 3) x = v (3,), from Python."""
    return np.array(solve_symmetric_entries(a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2], v[0], v[1], v[2]))


def solve_symmetric_reference(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """solve_symmetric by LAPACK; NaN where a is exactly singular."""
    try:
        return np.linalg.solve(a, v)
    except np.linalg.LinAlgError:
        return np.full(3, np.nan)


def capped(cov: np.ndarray, limit: float, least: float = 0.0) -> np.ndarray:
    """Covariances (3, 3, N) with their eigenvalues clipped to [least, limit] (variances): the same axes."""
    rows = np.moveaxis(cov, -1, 0)
    rows = 0.5 * (rows + np.swapaxes(rows, 1, 2))
    good = np.isfinite(rows).all(axis=(1, 2))
    out = np.broadcast_to(np.eye(3) * limit, rows.shape).copy()
    if good.any():
        w, v = np.linalg.eigh(rows[good])
        out[good] = (v * np.clip(w, least, limit)[:, None, :]) @ np.swapaxes(v, 1, 2)
    return np.moveaxis(out, 0, -1)
