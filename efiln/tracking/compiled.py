"""One IMM step and the filter's loop over a run of fixes, compiled: what `TrackFilter` runs.

numpy would spend a step's time dispatching operations on 6x6 arrays, and ingest runs a step for every
reading a fleet posts. Small loops, no BLAS: the matrices are 6x6 and at most 4x4, and the loops follow
the model's zeros (F = [[I, dt I], [0, I]]; a measurement H = [Hp, 0] observes the position only: the
fix, the reading's Jacobian, a depth) rather than multiply them (docs/benchmarks.md). Each part is the
twin of one in `imm.py`, which the tests hold it to: `mix_and_predict_into` (mix_and_predict),
`fix_measurement_into` and `reading_measurement_into` (reading_measurement), `innovation_into` to
`weights_into` (update_reference).
"""

from __future__ import annotations

import numpy as np

from efiln.jit import inlined
from efiln.physics import compiled, point_field
from efiln.tracking.algebra import cholesky_solve, merge_into, switching_into, symmetrize_into
from efiln.tracking.state import FLAG_GATED, FLAG_NONE, FLAG_RESET
from efiln.uncertainty import CHI2_GATE, CHI2_GATE_DEPTH

MEASURE_FIX, MEASURE_READING = 0, 1
# The parts of a step, inlined where they are called (efiln.jit.inlined): the step compiles and runs as
# one function, as fast as one written whole.
part = inlined


@part
def predict_into(x, pc, dt, q, q_pp, q_pv, q_vv, mean, cov):
    """One model's F x into mean and F P F' + q Q into cov, from its mixed mean x (6,) and covariance pc
    (6, 6); Q's blocks per unit noise are q_pp, q_pv, q_vv.

    F P F' by blocks, P = [[A, B], [B', C]]: [[A + dt (B + B') + dt^2 C, B + dt C], [B' + dt C, C]], each
    entry from its upper triangle's terms, so the result is symmetric exactly."""
    for a in range(3):
        mean[a] = x[a] + dt * x[a + 3]
        mean[a + 3] = x[a + 3]
    for a in range(3):
        for b in range(a, 3):
            v = pc[a, b] + dt * (pc[a, b + 3] + pc[b, a + 3]) + dt * dt * pc[a + 3, b + 3]
            w = pc[a + 3, b + 3]
            if a == b:
                v += q * q_pp
                w += q * q_vv
            cov[a, b] = cov[b, a] = v
            cov[a + 3, b + 3] = cov[b + 3, a + 3] = w
        for b in range(3):
            v = pc[a, b + 3] + dt * pc[a + 3, b + 3]
            if a == b:
                v += q * q_pv
            cov[a, b + 3] = cov[b + 3, a] = v


@part
def mix_and_predict_into(means, covs, probabilities, pi, noises, dt, pred_means, pred_covs, pred_probabilities):
    """Each model's predicted mean and covariance, and the models' predicted probabilities, after mixing
    through pi (M, M) and a constant-velocity step of dt, into the pred_* arrays."""
    n_models = means.shape[0]
    for j in range(n_models):
        c = 0.0
        for i in range(n_models):
            c += probabilities[i] * pi[i, j]
        pred_probabilities[j] = c
    q_pp, q_pv, q_vv = dt**3 / 3, dt**2 / 2, dt  # the white-acceleration Q's blocks, per unit noise
    mix = np.empty(n_models)
    mixed = np.empty((7, 6))
    for j in range(n_models):
        for i in range(n_models):
            mix[i] = probabilities[i] * pi[i, j] / pred_probabilities[j]
        merge_into(mix, means, covs, mixed)
        predict_into(mixed[0], mixed[1:7], dt, noises[j], q_pp, q_pv, q_vv, pred_means[j], pred_covs[j])


@part
def fix_measurement_into(m, z, r_fix, hp, nu, r):
    """The fix as the measurement at a predicted mean m: Hp = I, nu = z - m, R = r_fix."""
    for a in range(3):
        hp[a, a] = 1.0
        nu[a] = z[a] - m[a]
        for b in range(3):
            r[a, b] = r_fix[a, b]


@part
def reading_measurement_into(
    m, reading, level, floor, guard_share, depth, depth_std, positions, coefficients, limit, hp, nu, r, e, info
):  # fmt: skip
    """The reading linearized at a predicted mean m into hp, nu and r (diagonal), its 3x3 information on
    the position into info (a depth's row too where hp has a fourth); returns whether it observes every
    direction there (`observes`)."""
    ex, ey, ez, xx, yy, zz, xy, xz, yz = point_field(m[0], m[1], m[2], positions, coefficients)
    guard = guard_share * np.sqrt(ex * ex + ey * ey + ez * ez)
    e[0], e[1], e[2] = ex, ey, ez
    hp[0, 0], hp[0, 1], hp[0, 2], hp[1, 1], hp[1, 2], hp[2, 2] = xx, xy, xz, yy, yz, zz
    hp[1, 0], hp[2, 0], hp[2, 1] = xy, xz, yz
    for a in range(3):
        rel = level * (abs(e[a]) if abs(e[a]) > guard else guard)
        r[a, a] = rel * rel + floor * floor
        nu[a] = reading[a] - e[a]
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for c in range(3):
                acc += hp[c, a] * hp[c, b] / r[c, c]
            info[a, b] = acc
    if hp.shape[0] == 4:
        hp[3, 2] = 1.0
        nu[3] = depth - m[2]
        r[3, 3] = depth_std * depth_std
        info[2, 2] += 1.0 / r[3, 3]
    return observes(info, limit)


@part
def observes(info, limit):
    """Whether the Cramer-Rao std of an information matrix (3, 3), sqrt(trace(info^-1)) by cofactors, is
    finite and under limit: where it is not, the reading's linearization means nothing."""
    det = (
        info[0, 0] * (info[1, 1] * info[2, 2] - info[1, 2] * info[2, 1])
        - info[0, 1] * (info[1, 0] * info[2, 2] - info[1, 2] * info[2, 0])
        + info[0, 2] * (info[1, 0] * info[2, 1] - info[1, 1] * info[2, 0])
    )
    trace = (
        info[1, 1] * info[2, 2] - info[1, 2] * info[2, 1]
        + info[0, 0] * info[2, 2] - info[0, 2] * info[2, 0]
        + info[0, 0] * info[1, 1] - info[0, 1] * info[1, 0]
    ) / det  # fmt: skip
    return det > 0.0 and trace < limit * limit


@part
def innovation_into(p, hp, nu, r, pht, s, rhs):
    """P H' = P[:, :3] Hp' into pht, S = H P H' + R into s, and the right-hand side [H P, nu] into rhs
    (H P = (P H')', P symmetric)."""
    k = hp.shape[0]
    for a in range(6):
        for c in range(k):
            acc = 0.0
            for b in range(3):
                acc += p[a, b] * hp[c, b]
            pht[a, c] = acc
    for c in range(k):
        for d in range(k):
            acc = 0.0
            for b in range(3):
                acc += hp[c, b] * pht[b, d]
            s[c, d] = acc + r[c, d]
        for a in range(6):
            rhs[c, a] = pht[a, c]
        rhs[c, 6] = nu[c]


@part
def gain_and_mean_into(m, nu, sol, gain, mean):
    """From sol = S^-1 [H P, nu]: the gain K = P H' S^-1 = (S^-1 H P)' into gain and the updated mean
    m + K nu into mean; returns d^2 = nu' S^-1 nu."""
    d2 = 0.0
    for c in range(nu.shape[0]):
        d2 += nu[c] * sol[c, 6]
        for a in range(6):
            gain[a, c] = sol[c, a]
    for a in range(6):
        acc = 0.0
        for c in range(nu.shape[0]):
            acc += gain[a, c] * nu[c]
        mean[a] = m[a] + acc
    return d2


@part
def joseph_into(p, hp, r, gain, pht, xp, xh, kr, cov):
    """The updated covariance, Joseph form, into cov: (I - KH) P (I - KH)' + K R K' = X - (X H') K' + K R K',
    X = (I - KH) P = P - K (H P); xp, xh and kr hold X, X H' and K R."""
    k = hp.shape[0]
    for a in range(6):
        for b in range(6):
            acc = p[a, b]
            for c in range(k):
                acc -= gain[a, c] * pht[b, c]
            xp[a, b] = acc
    for a in range(6):
        for c in range(k):
            acc, acc_r = 0.0, 0.0
            for b in range(3):
                acc += xp[a, b] * hp[c, b]
            for d in range(k):
                acc_r += gain[a, d] * r[d, c]
            xh[a, c], kr[a, c] = acc, acc_r
    for a in range(6):
        for b in range(a, 6):
            upper, lower = xp[a, b], xp[b, a]
            for c in range(k):
                upper += kr[a, c] * gain[b, c] - xh[a, c] * gain[b, c]
                lower += kr[b, c] * gain[a, c] - xh[b, c] * gain[a, c]
            cov[a, b] = cov[b, a] = 0.5 * (upper + lower)


@part
def weights_into(log_w, out):
    """The models' probabilities from their log weights (M,), normalized, into out."""
    top = log_w[0]
    for j in range(1, log_w.shape[0]):
        top = log_w[j] if log_w[j] > top else top
    total = 0.0
    for j in range(log_w.shape[0]):
        out[j] = np.exp(log_w[j] - top)
        total += out[j]
    for j in range(log_w.shape[0]):
        out[j] /= total


@compiled
def imm_step(
    means, covs, probabilities, pi, noises, dt, mode, z, r_fix, reading, level, floor, guard_share, depth,
    depth_std, positions, coefficients, reading_limit, out_means, out_covs, out_probabilities, pred_means,
    pred_covs, pred_probabilities, d2,
):  # fmt: skip
    """One IMM step (mix_and_predict, then the update of `mode`) into the out_* and pred_* arrays, each
    model's d^2 into d2. Returns the measurement's dimension, 0 where a reading update does not apply
    (the Cramer-Rao std at some model's predicted position over reading_limit: the caller updates on the
    fix), -1 for a fix covariance that is not positive-definite."""
    n_models = means.shape[0]
    mix_and_predict_into(means, covs, probabilities, pi, noises, dt, pred_means, pred_covs, pred_probabilities)
    k = 3 if mode == MEASURE_FIX or not np.isfinite(depth) else 4
    log_w = np.empty(n_models)
    hp, nu, r = np.zeros((k, 3)), np.zeros(k), np.zeros((k, k))
    pht, s, sol, rhs = np.empty((6, k)), np.empty((k, k)), np.empty((k, 7)), np.empty((k, 7))
    gain, xp, xh, kr = np.empty((6, k)), np.empty((6, 6)), np.empty((6, k)), np.empty((6, k))
    e, info = np.empty(3), np.empty((3, 3))
    for j in range(n_models):
        m, p = pred_means[j], pred_covs[j]
        if mode == MEASURE_FIX:
            fix_measurement_into(m, z, r_fix, hp, nu, r)
        elif not reading_measurement_into(
            m, reading, level, floor, guard_share, depth, depth_std, positions, coefficients, reading_limit, hp,
            nu, r, e, info,
        ):  # fmt: skip
            return 0
        innovation_into(p, hp, nu, r, pht, s, rhs)
        symmetrize_into(s, s)  # in place: S is symmetric up to rounding, and the solve reads its lower half
        logdet = cholesky_solve(s, rhs, sol)  # S^-1 [H P, nu]
        if not np.isfinite(logdet):
            return 0 if mode == MEASURE_READING else -1
        d2[j] = gain_and_mean_into(m, nu, sol, gain, out_means[j])
        joseph_into(p, hp, r, gain, pht, xp, xh, kr, out_covs[j])
        log_w[j] = np.log(pred_probabilities[j]) - 0.5 * (d2[j] + logdet)
    weights_into(log_w, out_probabilities)
    return k


@compiled
def restart_into(z, r, speed_var, start, means, covs, probabilities):
    """A (re)start at a fix: every model at the fix (covariance r) at rest, velocity variance speed_var."""
    for j in range(means.shape[0]):
        for a in range(6):
            means[j, a] = z[a] if a < 3 else 0.0
            for b in range(6):
                covs[j, a, b] = r[a, b] if a < 3 and b < 3 else (speed_var if a == b else 0.0)
        probabilities[j] = start[j]


@part
def outcome(d2, k, gate, rejected, reset_after):
    """What an update of dimension k does: (outliers in a row, flag). Where every model's d^2 is over the
    gate, p = 0.001 at the measurement's degrees of freedom (a depth adds one), the fix is an outlier:
    the track coasts (FLAG_GATED), or restarts at the reset_after-th in a row (FLAG_RESET)."""
    nearest = d2[0]
    for j in range(1, d2.shape[0]):
        nearest = d2[j] if d2[j] < nearest else nearest
    if nearest > (gate if k == 3 else gate * CHI2_GATE_DEPTH / CHI2_GATE):
        rejected += 1
        if rejected >= reset_after:
            return 0, FLAG_RESET
        return rejected, FLAG_GATED
    return 0, FLAG_NONE


@part
def record_into(i, means, covs, probabilities, flag, rejected, out_means, out_covs, out_probabilities, out_flags,
                out_rejected, out_merged):  # fmt: skip
    """Fix i's state, flag, outliers in a row and merged estimate (7, 6) into row i of the out_* arrays;
    element by element: an array assignment compiles a shape check with a formatted message (seconds)."""
    for j in range(means.shape[0]):
        out_probabilities[i, j] = probabilities[j]
        for a in range(6):
            out_means[i, j, a] = means[j, a]
            for b in range(6):
                out_covs[i, j, a, b] = covs[j, a, b]
    out_flags[i], out_rejected[i] = flag, rejected
    merge_into(probabilities, means, covs, out_merged[i])


@compiled
def imm_run(
    means, covs, probabilities, t_last, rejected, times, z, r, use_reading, readings, noise, guard, depth,
    positions, coefficients, settings, start, out_means, out_covs, out_probabilities, out_flags, out_rejected,
    out_merged, out_nis,
):  # fmt: skip
    """The filter over fixes in time order, from the state (means, covs, probabilities, t_last: NaN for
    none, rejected). Per fix i: position z[i], clamped covariance r[i], and where use_reading[i] its
    reading (3,), noise [level, floor], guard, depth [z, z_std] (NaN: none). settings: q_quiet,
    q_manoeuvre, quiet and manoeuvre sojourns, initial speed std, gate, reset_after, max_gap_s,
    reading_max_std. Writes each fix's state, flag, rejected count and merged estimate (7, 6), and into
    out_nis (2,) its update's normalized innovation squared (the models' d^2 weighted by their predicted
    probabilities; NaN at a restart, which updates on nothing) and dimension. Returns -1, or the index of
    a fix whose covariance is not positive-definite (nothing after it written)."""
    n_models = means.shape[0]
    noises = settings[0:2].copy()
    speed_var = settings[4] * settings[4]
    pi, d2 = np.empty((n_models, n_models)), np.empty(n_models)
    m, p, w = means.copy(), covs.copy(), probabilities.copy()
    new_m, new_p, new_w = np.empty_like(m), np.empty_like(p), np.empty_like(w)
    pred_m, pred_p, pred_w = np.empty_like(m), np.empty_like(p), np.empty_like(w)
    for i in range(times.shape[0]):
        t = times[i]
        out_nis[i, 0], out_nis[i, 1] = np.nan, 0.0
        if not np.isfinite(t_last) or t - t_last > settings[7]:
            rejected, flag = 0, FLAG_RESET
        else:
            dt = t - t_last
            switching_into(dt, settings[2], settings[3], pi)
            # One call site (one compilation): the reading where it applies, the fix where it does not.
            mode = MEASURE_READING if use_reading[i] else MEASURE_FIX
            while True:
                k = imm_step(
                    m, p, w, pi, noises, dt, mode, z[i], r[i], readings[i], noise[i, 0], noise[i, 1], guard[i],
                    depth[i, 0], depth[i, 1], positions, coefficients, settings[8], new_m, new_p, new_w, pred_m,
                    pred_p, pred_w, d2,
                )  # fmt: skip
                if k != 0:
                    break
                mode = MEASURE_FIX
            if k < 0:
                return i
            nis = 0.0
            for j in range(n_models):
                nis += pred_w[j] * d2[j]
            out_nis[i, 0], out_nis[i, 1] = nis, k
            rejected, flag = outcome(d2, k, settings[5], rejected, settings[6])
        # The step wrote into spare arrays; the state becomes one of them by a swap, not a copy.
        if flag == FLAG_RESET:
            restart_into(z[i], r[i], speed_var, start, m, p, w)
        elif flag == FLAG_GATED:  # coast on the prediction: no fix, so the probabilities are the predicted ones
            m, p, w, pred_m, pred_p, pred_w = pred_m, pred_p, pred_w, m, p, w
        else:
            m, p, w, new_m, new_p, new_w = new_m, new_p, new_w, m, p, w
        t_last = t
        record_into(i, m, p, w, flag, rejected, out_means, out_covs, out_probabilities, out_flags, out_rejected,
                    out_merged)  # fmt: skip
    return -1
