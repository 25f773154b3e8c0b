"""One IMM step, written to be read: the reference that the compiled step (`compiled.py`) is held to.

A step is: mixing (each model j starts from the mixture of where the models i were), per-model
constant-velocity prediction, a linear(ized) measurement update (Joseph form), and the models'
probabilities from their innovations' likelihoods. The measurement is either the fix (H = [I 0],
R = its covariance) or the reading itself (H = [dE/dp 0] at each model's predicted position, R = the
noise model there: an extended Kalman update). Fed the reading, the filter sees the physics' own
likelihood: the fix's error is not white along the track (the posterior median's bias moves slowly
with the position), and no filter of fixes averages it away (docs/benchmarks.md, "The tracking filter", measures both).
"""

from __future__ import annotations

import math

import numpy as np

from efiln.physics import field_and_jacobian
from efiln.tracking.algebra import switching_into
from efiln.tracking.params import FilterParams, Reading
from efiln.uncertainty import sigma


def transition(dt: float) -> np.ndarray:
    """F (6, 6): constant velocity over dt."""
    f = np.eye(6)
    f[0, 3] = f[1, 4] = f[2, 5] = dt
    return f


def process_covariance(q: float, dt: float) -> np.ndarray:
    """Q (6, 6): white acceleration of spectral density q over dt, each axis alike and independent."""
    out = np.zeros((6, 6))
    pp, pv, vv = q * dt**3 / 3, q * dt**2 / 2, q * dt
    for a in range(3):
        out[a, a], out[a, a + 3], out[a + 3, a], out[a + 3, a + 3] = pp, pv, pv, vv
    return out


def switching(params: FilterParams, dt: float) -> np.ndarray:
    """Pi (2, 2): Pi[i, j] = P(model j at the end of a step of dt | model i at its start)."""
    pi = np.empty((2, 2))
    switching_into(dt, params.quiet_sojourn_s, params.manoeuvre_sojourn_s, pi)
    return pi


def symmetric(m: np.ndarray) -> np.ndarray:
    """(m + m') / 2 over the last two axes."""
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def effective_process_covariance(params: FilterParams, probabilities: np.ndarray, dt: float) -> np.ndarray:
    """sum_j c_j Q_j, c = the models' predicted probabilities after dt: with it, the mixture's
    predicted mean and covariance are exactly F x and F P F' + Q (x, P: the merged filtered ones)."""
    predicted = probabilities @ switching(params, dt)
    return sum(
        (c * process_covariance(q, dt) for c, q in zip(predicted.tolist(), params.noises, strict=True)),
        np.zeros((6, 6)),
    )


def mix_and_predict(means, covs, probabilities, pi, noises, dt):
    """Each model's predicted mean (M, 6) and covariance (M, 6, 6), and the models' predicted
    probabilities (M,), after mixing through pi (M, M) and a constant-velocity step of dt."""
    joint = probabilities[:, None] * pi  # [i, j]: model i before, j after
    predicted = joint.sum(axis=0)
    mix = joint / predicted  # [i, j]: P(model i before | model j after)
    m0 = mix.T @ means
    spread = means[None, :, :] - m0[:, None, :]  # [j, i, :]
    p0 = np.einsum("ij,ikl->jkl", mix, covs) + np.einsum("ij,jik,jil->jkl", mix, spread, spread)
    f = transition(dt)
    m = m0 @ f.T
    p = symmetric(f @ p0 @ f.T + np.multiply.outer(np.asarray(noises), process_covariance(1.0, dt)))
    return m, p, predicted


def reading_measurement(position, reading: Reading):
    """The reading's linearization at a position (3,): H (k, 6), innovation (k,), R (k, k); k = 3, or 4
    with a depth."""
    e, jac = field_and_jacobian(reading.layout, np.asarray(position, dtype=np.float64)[None])
    sd = sigma(e[0][:, None], reading.level, reading.guard, reading.noise_floor)[:, 0]
    h = np.hstack([jac[0], np.zeros((3, 3))])
    nu = np.asarray(reading.field, dtype=np.float64) - e[0]
    r = np.diag(sd * sd)
    if math.isfinite(reading.z):
        h = np.vstack([h, [0, 0, 1, 0, 0, 0]])
        nu = np.append(nu, reading.z - position[2])
        r = np.diag([*np.diag(r), reading.z_std**2])
    return h, nu, r


def update_reference(m, p, predicted, h, nu, r):
    """The measurement update of every model (h, nu, r per model: (M, k, 6), (M, k), (M, k, k)):
    means, covs, probabilities, and each model's d^2 and log det of its innovation covariance."""
    s = symmetric(h @ p @ np.swapaxes(h, 1, 2) + r)
    inverse = np.linalg.inv(s)
    d2 = np.einsum("ja,jab,jb->j", nu, inverse, nu)
    gain = p @ np.swapaxes(h, 1, 2) @ inverse  # P H' S^-1
    keep = np.broadcast_to(np.eye(6), p.shape) - gain @ h  # I - K H
    means = m + np.einsum("jab,jb->ja", gain, nu)
    covs = symmetric(keep @ p @ np.swapaxes(keep, 1, 2) + gain @ r @ np.swapaxes(gain, 1, 2))  # Joseph
    logdet = np.linalg.slogdet(s)[1]
    log_w = np.log(predicted) - 0.5 * (d2 + logdet)
    w = np.exp(log_w - log_w.max())
    return means, covs, w / w.sum(), d2, logdet
