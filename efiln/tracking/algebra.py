"""The small compiled algebra that the compiled step, a stored state's estimate and the readable step share.

One implementation of each serves all three, so a stored state's estimate (`TrackState.merged`) is the
one the step answered, to the bit, and the readable step's switching matrix is the compiled one's.
"""

from __future__ import annotations

import numpy as np

from efiln.physics import compiled


@compiled
def switching_into(dt, quiet_sojourn_s, manoeuvre_sojourn_s, pi):
    """Pi (2, 2) into pi: Pi[i, j] = P(model j at the end of a step of dt | model i at its start), for a
    continuous-time Markov chain with these mean sojourns."""
    leave_quiet, leave_manoeuvre = -np.expm1(-dt / quiet_sojourn_s), -np.expm1(-dt / manoeuvre_sojourn_s)
    pi[0, 0], pi[0, 1], pi[1, 0], pi[1, 1] = 1 - leave_quiet, leave_quiet, leave_manoeuvre, 1 - leave_manoeuvre


@compiled
def symmetrize_into(a, out):
    """out = (a + a') / 2, for out not a itself (in place, an entry below the diagonal averages with its
    mirror already averaged)."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[i, j] = 0.5 * (a[i, j] + a[j, i])


@compiled
def merge_into(weights, means, covs, out):
    """The mean (into out[0]) and covariance (into out[1:7]) of the Gaussian mixture
    sum_i weights_i N(means_i, covs_i): means (M, 6), covs (M, 6, 6)."""
    for a in range(6):
        acc = 0.0
        for i in range(means.shape[0]):
            acc += weights[i] * means[i, a]
        out[0, a] = acc
    cov = np.zeros((6, 6))
    for i in range(means.shape[0]):
        for a in range(6):
            da = means[i, a] - out[0, a]
            for b in range(6):
                cov[a, b] += weights[i] * (covs[i, a, b] + da * (means[i, b] - out[0, b]))
    symmetrize_into(cov, out[1:7])


@compiled
def cholesky_solve(s, b, x):
    """x = s^-1 b for symmetric positive-definite s (k, k), b (k, n), reading s's lower half; returns
    log det s (NaN: s not positive-definite, x then unwritten)."""
    k = s.shape[0]
    low = np.zeros((k, k))
    logdet = 0.0
    for i in range(k):
        for j in range(i + 1):
            acc = s[i, j]
            for q in range(j):
                acc -= low[i, q] * low[j, q]
            if i == j:
                if not acc > 0.0:
                    return np.nan
                low[i, i] = np.sqrt(acc)
                logdet += 2.0 * np.log(low[i, i])
            else:
                low[i, j] = acc / low[j, j]
    for c in range(b.shape[1]):
        for i in range(k):  # forward: L y = b
            acc = b[i, c]
            for q in range(i):
                acc -= low[i, q] * x[q, c]
            x[i, c] = acc / low[i, i]
        for i in range(k - 1, -1, -1):  # back: L' x = y
            acc = x[i, c]
            for q in range(i + 1, k):
                acc -= low[q, i] * x[q, c]
            x[i, c] = acc / low[i, i]
    return logdet
