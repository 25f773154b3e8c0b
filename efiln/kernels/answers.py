"""The answers at the roots of plain readings, compiled in one loop.

A reading with no floor, no depth and no attitude, noise-free or unrefined,
is answered at its root (or the network's guess) as is: the Cramer-Rao
covariance there per unit relative noise, its std at the stated level, the
relative residual, in-domain and the flags. The numpy steps that give them
(efiln.uncertainty.covariance_from_jacobian, efiln.solver.readings.relative_miss,
efiln.physics.Domain.contains, flag_codes) are the reference; they cost a
dozen array operations each, which at the service's batch sizes are most of
a small request's time. This loop does the same arithmetic, row by row, in
one call (tests/core/test_answers.py holds the two alike).
"""

from __future__ import annotations

import numpy as np

from efiln.jit import inlined
from efiln.kernels.flags import RESIDUAL_LIMIT, RESIDUAL_NOISE_MULTIPLE, flag_code
from efiln.physics import compiled, loop_input


@inlined
def row_miss(e, m, n):
    """Column n's relative misfit |e - m| / |m| (readings.relative_miss for one row, NaN or inf kept)."""
    dx, dy, dz = e[0, n] - m[0, n], e[1, n] - m[1, n], e[2, n] - m[2, n]
    return np.sqrt((dx * dx + dy * dy + dz * dz) / (m[0, n] * m[0, n] + m[1, n] * m[1, n] + m[2, n] * m[2, n]))


@inlined
def row_inside(p, n, lo, hi):
    """Whether column n of p lies within the faces lo, hi (Domain.contains for one row; NaN is not)."""
    return lo[0] <= p[0, n] <= hi[0] and lo[1] <= p[1, n] <= hi[1] and lo[2] <= p[2, n] <= hi[2]


@compiled
def _root_answers(m, p, e, jac, converged, guard, information_guard, noise, lo, hi, span, cov, std, out, codes):
    """Row by row: cov (3, 3, N) per unit noise, std (3, N) at `noise`; out (4, N): residual, in-domain,
    answerable (as 0/1), chi-square at `noise`; codes (N,) the flag bits. lo, hi: the domain's faces, the
    tolerance applied."""
    allowance = RESIDUAL_LIMIT + RESIDUAL_NOISE_MULTIPLE * noise
    w, a, cof = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for n in range(m.shape[1]):
        magnitude = np.sqrt(e[0, n] * e[0, n] + e[1, n] * e[1, n] + e[2, n] * e[2, n])
        s0 = max(abs(e[0, n]), guard * magnitude)
        s1 = max(abs(e[1, n]), guard * magnitude)
        s2 = max(abs(e[2, n]), guard * magnitude)
        for i in range(3):  # J / sigma, row k by its component's sigma
            w[0, i], w[1, i], w[2, i] = jac[0, i, n] / s0, jac[1, i, n] / s1, jac[2, i, n] / s2
        for i in range(3):  # the information (J / sigma)^T (J / sigma), as covariance_from_jacobian sums it
            for j in range(3):
                a[i, j] = w[0, i] * w[0, j] + w[1, i] * w[1, j] + w[2, i] * w[2, j]
        ridge = (a[0, 0] + a[1, 1] + a[2, 2]) * information_guard + 1e-300
        for i in range(3):  # as the identity times the ridge (an inf ridge makes the rest NaN there too)
            for j in range(3):
                a[i, j] += (1.0 if i == j else 0.0) * ridge
        # The inverse by cofactors, as kernels.inverse3: cof[i, j] / det transposed.
        for i in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            for j in range(3):
                j1, j2 = (j + 1) % 3, (j + 2) % 3
                cof[i, j] = a[i1, j1] * a[i2, j2] - a[i1, j2] * a[i2, j1]
        det = a[0, 0] * cof[0, 0] + a[0, 1] * cof[0, 1] + a[0, 2] * cof[0, 2]
        for i in range(3):
            for j in range(3):
                cov[j, i, n] = cof[i, j] / det
        finite = np.isfinite(p[0, n]) and np.isfinite(p[1, n]) and np.isfinite(p[2, n])
        for i in range(3):
            std[i, n] = noise * np.sqrt(cov[i, i, n])
            finite = finite and np.isfinite(std[i, n])
        inside = row_inside(p, n, lo, hi)
        miss = row_miss(e, m, n)
        miss = miss if np.isfinite(miss) else np.inf
        out[0, n], out[1, n], out[2, n] = miss, inside, finite and np.isfinite(miss)
        # The chi-square at the stated level (uncertainty.sigma's: noise times the guarded |e_i|).
        dx, dy, dz = e[0, n] - m[0, n], e[1, n] - m[1, n], e[2, n] - m[2, n]
        out[3, n] = (dx / (noise * s0)) ** 2 + (dy / (noise * s1)) ** 2 + (dz / (noise * s2)) ** 2
        codes[n] = flag_code(
            p[0, n], p[1, n], cov[0, 0, n], cov[1, 1, n], cov[0, 1, n], cov[1, 0, n], cov[2, 2, n],
            converged[n], miss, inside, allowance, 0.0, False, span,
        )  # fmt: skip


def root_answers(
    m: np.ndarray,
    p: np.ndarray,
    e: np.ndarray,
    jac: np.ndarray,
    converged: np.ndarray,
    noise: float,
    guard: float,
    information_guard: float,
    faces: tuple[np.ndarray, np.ndarray],
    span: float,
) -> tuple[np.ndarray, ...]:
    """At positions p (3, N), with the field e (3, N) and Jacobian jac (3, 3, N) there, for readings m (3, N):
    the covariance per unit relative noise (3, 3, N), the std (3, N) at `noise`, the residual, in-domain,
    answerable (N,), the flag codes (N,) and the chi-square (N,) at `noise` (not finite noise-free).
    faces: the domain's (lo, hi), float64 (3,), any tolerance applied; guard: the noise model's relative
    guard; span: the domain's largest side."""
    count = m.shape[1]
    cov, std, out, codes = (
        np.empty((3, 3, count)),
        np.empty((3, count)),
        np.empty((4, count)),
        np.empty(count, np.int64),
    )
    _root_answers(
        *map(loop_input, (m, p, e, jac)), np.ascontiguousarray(converged, dtype=bool), float(guard),
        float(information_guard), float(noise), *faces, float(span), cov, std, out, codes,
    )  # fmt: skip
    return cov, std, out[0], out[1] > 0, out[2] > 0, codes, out[3]
