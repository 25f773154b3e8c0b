"""Tracking one vehicle: an IMM of constant-velocity Kalman filters, and its smoother.

State: x = [px, py, pz, vx, vy, vz] with a full 6x6 covariance, fed with each
fix's full 3x3 covariance (the localizer's error is not axis-aligned: near
the midplane it lies along the azimuth, correlated in x and y).

Motion: two constant-velocity models with white-acceleration spectral
densities `process_noise` (quiet: straight runs, gentle curves) and
`manoeuvre_noise` (turns), combined by an interacting multiple model (IMM):
the vehicle switches between them as a continuous-time Markov chain whose
mean sojourns are `quiet_sojourn_s` and `manoeuvre_sojourn_s`, so a step of
any length dt has its own switching probabilities. Each estimate carries the
manoeuvre model's probability.

A fix whose innovation is too unlikely under every model (Mahalanobis d^2
over `gate`, 3 degrees of freedom) is rejected as an outlier and the track
coasts; after `reset_after` rejections in a row, or a gap longer than
`max_gap_s`, the filter restarts from the next fix.

Stored per fix, a `TrackState` (packed as float64 bytes by `to_bytes`, or
JSON through `to_dict`; both reload exactly) is everything the filter carries to the next fix:
a filter rebuilt from it continues bit for bit as the one that wrote it, so
a late reading is filtered by rerunning from the state just before it. The
same states, in time order, are what `smooth` needs: a Rauch-Tung-Striebel
pass over the IMM's moment-matched estimates (docs/tracking.md says why it
is the right smoother for this IMM, and what it gains).

`ConstantVelocityFilter` is the former API (fixes with per-axis std), kept
as a thin wrapper around `TrackFilter`; a state stored by the former filter
loads (converted).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from pydantic import BaseModel, Field

from efiln.physics import Layout, compiled, field_and_jacobian, loop_input, point_field
from efiln.uncertainty import CHI2_GATE, CHI2_GATE_DEPTH, RELATIVE_GUARD, sigma

# The project's one chi-square gate (3 degrees of freedom, p = 0.001), shared with the solver.
DEFAULT_GATE = CHI2_GATE
STATE_FORMAT = 2  # TrackState.to_dict's "format"; the former filter's states have none
PACKED = np.dtype("<f8")  # TrackState.to_bytes: the same on every machine
# Mode probabilities at a (re)start, and of a converted former state: [quiet, manoeuvre].
START_PROBABILITIES = (0.5, 0.5)


class FilterParams(BaseModel):
    process_noise: float = Field(0.01, gt=0, description="quiet model: white-acceleration spectral density, m^2/s^3")
    manoeuvre_noise: float = Field(
        1.0, gt=0, description="manoeuvre model: white-acceleration spectral density, m^2/s^3"
    )
    quiet_sojourn_s: float = Field(120.0, gt=0, description="mean time in the quiet model before a manoeuvre, s")
    manoeuvre_sojourn_s: float = Field(5.0, gt=0, description="mean duration of a manoeuvre, s")
    initial_speed_std: float = Field(2.0, gt=0, description="prior std of each velocity component at a (re)start, m/s")
    gate: float = Field(DEFAULT_GATE, gt=0, description="Mahalanobis d^2 above which a fix is rejected as an outlier")
    reset_after: int = Field(5, ge=1, description="consecutive rejected fixes that restart the filter")
    max_gap_s: float = Field(10.0, gt=0, description="a longer gap between fixes restarts the filter")
    min_std: float = Field(
        1e-3,
        gt=0,
        description="floor on a fix's std along any direction, m (a noise-free fix is not infinitely precise)",
    )
    reading_max_std: float = Field(
        20.0,
        gt=0,
        description="the filter updates on a fix's reading itself (its field, with the noise stated) where the "
        "Cramer-Rao std at the predicted position, sqrt(trace), is under this, m; elsewhere (an unobserved "
        "azimuth on the midplane) the reading's linearization means nothing, and it updates on the fix",
    )
    max_std: float = Field(
        50.0,
        gt=0,
        description="ceiling on a fix's std along any direction, m: a direction the fix does not observe (an "
        "azimuth on the midplane, ~1e3 m) is taken as this weak, so the track cannot run off along it",
    )

    @property
    def noises(self) -> tuple[float, float]:
        """The models' spectral densities, [quiet, manoeuvre]."""
        return (self.process_noise, self.manoeuvre_noise)


@dataclass(frozen=True, slots=True)
class Reading:
    """What a fix was localized from, for the filter to update on directly: the bundle's layout and
    relative guard (the solver's noise model), the measured field (3,) in V/m, its noise as the request
    stated it (relative level, absolute floor in V/m) and a measured depth z with its std, m (NaN: none)."""

    layout: Layout
    field: Sequence[float]
    level: float
    noise_floor: float = 0.0
    z: float = math.nan
    z_std: float = math.nan
    guard: float = RELATIVE_GUARD

    @property
    def usable(self) -> bool:
        return bool(noise_stated(self.level, self.noise_floor))


def noise_stated(level, noise_floor):
    """Whether a reading can be updated on (numbers or arrays of them): a noise is stated. A noise-free
    reading has no likelihood to update on (its fix is exact)."""
    return (level > 0) | (noise_floor > 0)


@dataclass
class Readings:
    """The readings of a run of fixes as arrays, all through one layout, for `TrackFilter.run` to take
    without a `Reading` a fix: fields (n, 3) in V/m, the noise stated, level and noise_floor (n,), and
    a measured depth z and z_std (n,) (NaN: none); guard: the bundle's relative guard. A row with no
    noise stated is not updated on (`noise_stated`, as `Reading.usable`)."""

    layout: Layout
    fields: np.ndarray
    level: np.ndarray
    noise_floor: np.ndarray
    z: np.ndarray
    z_std: np.ndarray
    guard: float = RELATIVE_GUARD

    def __len__(self) -> int:
        return len(self.fields)


@dataclass
class Estimate:
    """One filtered (or smoothed) fix: the state at time t."""

    t: float
    position: list[float]
    velocity: list[float]
    std: list[float]
    velocity_std: list[float]
    flags: tuple[str, ...]
    cov: list[list[float]] = field(default_factory=list)  # 3x3 position covariance, m^2
    mode_probability: float = 0.0  # of the manoeuvre model (the filtered one, for a smoothed fix)


@dataclass
class TrackState:
    """Everything the filter carries from one fix to the next, after the fix at t.

    means (M, 6) and covs (M, 6, 6): each model's filtered mean and covariance
    (position then velocity); probabilities (M,): the models' probabilities;
    rejected: outliers in a row so far; flags: of the update that led here
    ("reset" starts a new segment for the smoother).
    """

    t: float | None = None
    means: np.ndarray = field(default_factory=lambda: np.zeros((2, 6)))
    covs: np.ndarray = field(default_factory=lambda: np.zeros((2, 6, 6)))
    probabilities: np.ndarray = field(default_factory=lambda: np.array(START_PROBABILITIES))
    rejected: int = 0
    flags: tuple[str, ...] = ()

    def merged(self) -> tuple[np.ndarray, np.ndarray]:
        """The moment-matched mean (6,) and covariance (6, 6) of the models' mixture."""
        return _merge(self.probabilities, self.means, self.covs)

    @property
    def position(self) -> list[float]:
        return self.merged()[0][:3].tolist()

    @property
    def velocity(self) -> list[float]:
        return self.merged()[0][3:].tolist()

    def to_dict(self) -> dict:
        """JSON-able; json.dumps writes floats by repr, so json.loads gives them back exactly."""
        return {
            "format": STATE_FORMAT,
            "t": self.t,
            "modes": [{"mean": m.tolist(), "cov": c.tolist()} for m, c in zip(self.means, self.covs, strict=True)],
            "probabilities": self.probabilities.tolist(),
            "rejected": self.rejected,
            "flags": list(self.flags),
        }

    def to_bytes(self) -> bytes:
        """Packed little-endian float64 (`PACKED`): [t (NaN: none), rejected, flag, probabilities (M),
        means (M*6), covs (M*36)]; a tenth of to_dict's JSON, and exact."""
        t = math.nan if self.t is None else self.t
        return _pack(t, self.rejected, FLAG_CODES[self.flags], self.probabilities[None], self.means[None],
                     self.covs[None]).tobytes()  # fmt: skip

    @classmethod
    def from_bytes(cls, data: bytes) -> TrackState:
        v = np.frombuffer(data, dtype=PACKED).astype(np.float64)  # a copy, native and writable
        m = (len(v) - 3) // 43  # per model: a probability, a mean (6), a covariance (36)
        if len(v) != 3 + 43 * m or m < 1:
            raise ValueError(f"a packed filter state of {len(data)} bytes is not one")
        return cls(
            None if math.isnan(v[0]) else float(v[0]),
            v[3 + m : 3 + 7 * m].reshape(m, 6),
            v[3 + 7 * m :].reshape(m, 6, 6),
            v[3 : 3 + m],
            int(v[1]),
            FLAGS[int(v[2])],
        )

    @classmethod
    def load(cls, data: TrackState | bytes | dict) -> TrackState:
        """A state as stored: packed (`to_bytes`), or JSON (`to_dict`, and the former filter's)."""
        if isinstance(data, TrackState):
            return data
        return cls.from_bytes(data) if isinstance(data, bytes | bytearray | memoryview) else cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict) -> TrackState:
        """A state from `to_dict`, or from the former per-axis filter (converted: both models start from it)."""
        if "format" not in data:
            return cls._from_former(data)
        if data["format"] != STATE_FORMAT:
            raise ValueError(f"unknown filter state format {data['format']!r}; expected {STATE_FORMAT}")
        modes = data["modes"]
        return cls(
            None if data["t"] is None else float(data["t"]),
            np.array([m["mean"] for m in modes], dtype=np.float64),
            np.array([m["cov"] for m in modes], dtype=np.float64),
            np.array(data["probabilities"], dtype=np.float64),
            int(data["rejected"]),
            tuple(data["flags"]),
        )

    @classmethod
    def _from_former(cls, data: dict) -> TrackState:
        """The former state: position, velocity, per axis [P_xx, P_xv, P_vv] (axes uncorrelated), rejected."""
        mean = np.array([*data["position"], *data["velocity"]], dtype=np.float64)
        cov = np.zeros((6, 6))
        for a, (pxx, pxv, pvv) in enumerate(data["covariance"]):
            cov[a, a], cov[a, a + 3], cov[a + 3, a], cov[a + 3, a + 3] = pxx, pxv, pxv, pvv
        modes = len(START_PROBABILITIES)
        return cls(
            None if data["t"] is None else float(data["t"]),
            np.repeat(mean[None], modes, axis=0),
            np.repeat(cov[None], modes, axis=0),
            np.array(START_PROBABILITIES),
            int(data["rejected"]),
            (),
        )


# --- The algebra ----------------------------------------------------------------------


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
    _switching_into(dt, params.quiet_sojourn_s, params.manoeuvre_sojourn_s, pi)
    return pi


@compiled
def _switching_into(dt, quiet_sojourn_s, manoeuvre_sojourn_s, pi):
    """`switching` into pi (2, 2); the compiled filter loop calls it too."""
    leave_quiet, leave_manoeuvre = -np.expm1(-dt / quiet_sojourn_s), -np.expm1(-dt / manoeuvre_sojourn_s)
    pi[0, 0], pi[0, 1], pi[1, 0], pi[1, 1] = 1 - leave_quiet, leave_quiet, leave_manoeuvre, 1 - leave_manoeuvre


def _symmetric(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def _merge(weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the Gaussian mixture sum_i w_i N(means_i, covs_i) (the compiled step's own
    arithmetic, so a stored state's estimate is the one the step answered, to the bit)."""
    out = np.empty((7, 6))
    _merge_into(loop_input(weights), loop_input(means), loop_input(covs), out)
    return out[0], out[1:]


def effective_process_covariance(params: FilterParams, probabilities: np.ndarray, dt: float) -> np.ndarray:
    """sum_j c_j Q_j, c = the models' predicted probabilities after dt: with it, the mixture's
    predicted mean and covariance are exactly F x and F P F' + Q (x, P: the merged filtered ones)."""
    predicted = probabilities @ switching(params, dt)
    return sum(
        (c * process_covariance(q, dt) for c, q in zip(predicted.tolist(), params.noises, strict=True)),
        np.zeros((6, 6)),
    )


def estimate_of(state: TrackState) -> Estimate:
    """The estimate a state stands for: the merged position, velocity and their uncertainty."""
    assert state.t is not None, "an estimate exists only once a fix has started the track"
    mean, cov = state.merged()
    return _estimate(state.t, mean, cov, state.flags, float(state.probabilities[1]))


def _estimate(t: float, mean: np.ndarray, cov: np.ndarray, flags: tuple[str, ...], mode: float) -> Estimate:
    x, c = mean.tolist(), cov.tolist()
    sd = [math.sqrt(c[a][a]) for a in range(6)]
    return Estimate(float(t), x[:3], x[3:], sd[:3], sd[3:], flags, [row[:3] for row in c[:3]], mode)


# --- One IMM step: the readable version --------------------------------------------------
#
# A step is: mixing (each model j starts from the mixture of where the models i were),
# per-model constant-velocity prediction, a linear(ized) measurement update (Joseph
# form), and the models' probabilities from their innovations' likelihoods. The
# measurement is either the fix (H = [I 0], R = its covariance) or the reading itself
# (H = [dE/dp 0] at each model's predicted position, R = the noise model there: an
# extended Kalman update). Fed the reading, the filter sees the physics' own likelihood:
# the fix's error is not white along the track (the posterior median's bias at 5 % noise
# moves slowly with the position), and no filter of fixes averages it away
# (docs/tracking.md measures both).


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
    p = _symmetric(f @ p0 @ f.T + np.multiply.outer(np.asarray(noises), process_covariance(1.0, dt)))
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
    s = _symmetric(h @ p @ np.swapaxes(h, 1, 2) + r)
    inverse = np.linalg.inv(s)
    d2 = np.einsum("ja,jab,jb->j", nu, inverse, nu)
    gain = p @ np.swapaxes(h, 1, 2) @ inverse  # P H' S^-1
    keep = np.broadcast_to(np.eye(6), p.shape) - gain @ h  # I - K H
    means = m + np.einsum("jab,jb->ja", gain, nu)
    covs = _symmetric(keep @ p @ np.swapaxes(keep, 1, 2) + gain @ r @ np.swapaxes(gain, 1, 2))  # Joseph
    logdet = np.linalg.slogdet(s)[1]
    log_w = np.log(predicted) - 0.5 * (d2 + logdet)
    w = np.exp(log_w - log_w.max())
    return means, covs, w / w.sum(), d2, logdet


# --- One IMM step: the compiled version (the filter runs this; tests hold it to the above) ---
#
# numpy would spend a step's time dispatching operations on 6x6 arrays, and ingest runs a
# step for every reading a fleet posts. Small loops, no BLAS: the matrices are 6x6 and at
# most 4x4, and the loops follow the model's zeros (F's blocks, H's position columns)
# rather than multiply them (docs/benchmarks.md).

MEASURE_FIX, MEASURE_READING = 0, 1
# Sources for a run with no reading: read-only, as a layout's arrays are, so both share one compilation.
_ZERO1, _NO_SOURCES = np.zeros(1), np.zeros((1, 3))
_NO_SOURCES.flags.writeable = _ZERO1.flags.writeable = False


@compiled
def _cholesky_solve(s, b, x):
    """x = s^-1 b for symmetric positive-definite s (k, k), b (k, n); returns log det s (NaN: s not SPD)."""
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


@compiled
def _symmetrize_into(a, out):
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[i, j] = 0.5 * (a[i, j] + a[j, i])


@compiled
def _merge_into(weights, means, covs, out):
    """The mixture's mean into out[0] and covariance into out[1:7] (_merge's arithmetic)."""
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
    _symmetrize_into(cov, out[1:7])


@compiled
def _imm_step(
    means, covs, probabilities, pi, noises, dt, mode, z, r_fix, reading, level, floor, guard_share, depth,
    depth_std, positions, coefficients, reading_limit, out_means, out_covs, out_probabilities, pred_means,
    pred_covs, pred_probabilities, d2,
):  # fmt: skip
    """One IMM step (mix_and_predict, then the update of `mode`) into the out_* and pred_* arrays.
    Returns the measurement's dimension, 0 where a
    reading update does not apply (the Cramer-Rao std at some model's predicted position over
    reading_limit: the caller updates on the fix), -1 for a fix covariance that is not positive-definite.

    Written for the model's structure, not as general matrix products: F = [[I, dt I], [0, I]], and a
    measurement H = [Hp, 0] observes the position only (the fix; the reading's Jacobian; a depth)."""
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
        _merge_into(mix, means, covs, mixed)
        x, pc, q = mixed[0], mixed[1:7], noises[j]
        for a in range(3):
            pred_means[j, a] = x[a] + dt * x[a + 3]
            pred_means[j, a + 3] = x[a + 3]
        # F P F' by blocks, P = [[A, B], [B', C]]: [[A + dt (B + B') + dt^2 C, B + dt C], [B' + dt C, C]],
        # each entry from its upper triangle's terms, so the result is symmetric exactly
        out = pred_covs[j]
        for a in range(3):
            for b in range(a, 3):
                v = pc[a, b] + dt * (pc[a, b + 3] + pc[b, a + 3]) + dt * dt * pc[a + 3, b + 3]
                w = pc[a + 3, b + 3]
                if a == b:
                    v += q * q_pp
                    w += q * q_vv
                out[a, b] = out[b, a] = v
                out[a + 3, b + 3] = out[b + 3, a + 3] = w
            for b in range(3):
                v = pc[a, b + 3] + dt * pc[a + 3, b + 3]
                if a == b:
                    v += q * q_pv
                out[a, b + 3] = out[b + 3, a] = v
    k = 3 if mode == MEASURE_FIX or not np.isfinite(depth) else 4
    log_w = np.empty(n_models)
    hp, nu, r = np.zeros((k, 3)), np.zeros(k), np.zeros((k, k))
    pht, s, sol, rhs = np.empty((6, k)), np.empty((k, k)), np.empty((k, 7)), np.empty((k, 7))
    gain, xp, xh, kr = np.empty((6, k)), np.empty((6, 6)), np.empty((6, k)), np.empty((6, k))
    e, info = np.empty(3), np.empty((3, 3))
    for j in range(n_models):
        m, p = pred_means[j], pred_covs[j]
        if mode == MEASURE_FIX:
            for a in range(3):
                hp[a, a] = 1.0
                nu[a] = z[a] - m[a]
                for b in range(3):
                    r[a, b] = r_fix[a, b]
        else:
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
            if k == 4:
                hp[3, 2] = 1.0
                nu[3] = depth - m[2]
                r[3, 3] = depth_std * depth_std
                info[2, 2] += 1.0 / r[3, 3]
            # trace(info^-1), by cofactors; not finite or over the limit: the reading does not observe a direction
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
            if not (det > 0.0 and trace < reading_limit * reading_limit):
                return 0
        for a in range(6):  # P H' = P[:, :3] Hp'
            for c in range(k):
                acc = 0.0
                for b in range(3):
                    acc += p[a, b] * hp[c, b]
                pht[a, c] = acc
        for c in range(k):  # S = H P H' + R, and the right-hand side [H P, nu] (H P = (P H')', P symmetric)
            for d in range(k):
                acc = 0.0
                for b in range(3):
                    acc += hp[c, b] * pht[b, d]
                s[c, d] = acc + r[c, d]
            for a in range(6):
                rhs[c, a] = pht[a, c]
            rhs[c, 6] = nu[c]
        _symmetrize_into(s, s)  # in place: S is symmetric up to rounding, and the solve reads its lower half
        logdet = _cholesky_solve(s, rhs, sol)  # S^-1 [H P, nu]
        if not np.isfinite(logdet):
            return 0 if mode == MEASURE_READING else -1
        d2[j] = 0.0
        for c in range(k):
            d2[j] += nu[c] * sol[c, 6]
            for a in range(6):
                gain[a, c] = sol[c, a]  # K = P H' S^-1 = (S^-1 H P)'
        for a in range(6):
            acc = 0.0
            for c in range(k):
                acc += gain[a, c] * nu[c]
            out_means[j, a] = m[a] + acc
        # Joseph: (I - KH) P (I - KH)' + K R K' = X - (X H') K' + K R K', X = (I - KH) P = P - K (H P)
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
        cov = out_covs[j]
        for a in range(6):
            for b in range(a, 6):
                upper, lower = xp[a, b], xp[b, a]
                for c in range(k):
                    upper += kr[a, c] * gain[b, c] - xh[a, c] * gain[b, c]
                    lower += kr[b, c] * gain[a, c] - xh[b, c] * gain[a, c]
                cov[a, b] = cov[b, a] = 0.5 * (upper + lower)
        log_w[j] = np.log(pred_probabilities[j]) - 0.5 * (d2[j] + logdet)
    top = log_w[0]
    for j in range(1, n_models):
        top = log_w[j] if log_w[j] > top else top
    total = 0.0
    for j in range(n_models):
        out_probabilities[j] = np.exp(log_w[j] - top)
        total += out_probabilities[j]
    for j in range(n_models):
        out_probabilities[j] /= total
    return k


FLAG_NONE, FLAG_GATED, FLAG_RESET = 0, 1, 2
FLAGS = {FLAG_NONE: (), FLAG_GATED: ("gated",), FLAG_RESET: ("reset",)}
FLAG_CODES = {named: code for code, named in FLAGS.items()}


def _pack(t, rejected, flags, probabilities, means, covs) -> np.ndarray:
    """States as rows of `TrackState.to_bytes`' layout (n, 3 + 43 M), from n of each part: t, rejected and
    flag code (n,), probabilities (n, M), means (n, M, 6), covs (n, M, 6, 6)."""
    n, m = len(probabilities), probabilities.shape[1]
    packed = np.empty((n, 3 + 43 * m), dtype=PACKED)
    packed[:, 0], packed[:, 1], packed[:, 2], packed[:, 3 : 3 + m] = t, rejected, flags, probabilities
    packed[:, 3 + m : 3 + 7 * m] = means.reshape(n, -1)
    packed[:, 3 + 7 * m :] = covs.reshape(n, -1)
    return packed


@compiled
def _restart_into(z, r, speed_var, start, means, covs, probabilities):
    """A (re)start at a fix: every model at the fix (covariance r) at rest, velocity variance speed_var."""
    for j in range(means.shape[0]):
        for a in range(6):
            means[j, a] = z[a] if a < 3 else 0.0
            for b in range(6):
                covs[j, a, b] = r[a, b] if a < 3 and b < 3 else (speed_var if a == b else 0.0)
        probabilities[j] = start[j]


@compiled
def _imm_run(
    means, covs, probabilities, t_last, rejected, times, z, r, use_reading, readings, noise, guard, depth,
    positions, coefficients, settings, start, out_means, out_covs, out_probabilities, out_flags, out_rejected,
    out_merged,
):  # fmt: skip
    """The filter over fixes in time order, from the state (means, covs, probabilities, t_last: NaN for
    none, rejected). Per fix i: position z[i], clamped covariance r[i], and where use_reading[i] its
    reading (3,), noise [level, floor], guard, depth [z, z_std] (NaN: none). settings: q_quiet,
    q_manoeuvre, quiet and manoeuvre sojourns, initial speed std, gate, reset_after, max_gap_s,
    reading_max_std. Writes each fix's state, flag, rejected count and merged estimate (7, 6).
    Returns -1, or the index of a fix whose covariance is not positive-definite (nothing after it written)."""
    n_models = means.shape[0]
    noises = settings[0:2].copy()
    gate, reset_after, max_gap, limit = settings[5], settings[6], settings[7], settings[8]
    speed_var = settings[4] * settings[4]
    pi = np.empty((n_models, n_models))
    m, p, w = means.copy(), covs.copy(), probabilities.copy()
    d2 = np.empty(n_models)
    for i in range(times.shape[0]):
        t = times[i]
        flag = FLAG_NONE
        if not np.isfinite(t_last) or t - t_last > max_gap:
            _restart_into(z[i], r[i], speed_var, start, m, p, w)
            rejected, flag = 0, FLAG_RESET
        else:
            dt = t - t_last
            _switching_into(dt, settings[2], settings[3], pi)
            new_m, new_p, new_w = np.empty_like(m), np.empty_like(p), np.empty_like(w)
            pred_m, pred_p, pred_w = np.empty_like(m), np.empty_like(p), np.empty_like(w)
            # One call site (one compilation): the reading where it applies, the fix where it does not.
            mode = MEASURE_READING if use_reading[i] else MEASURE_FIX
            while True:
                k = _imm_step(
                    m, p, w, pi, noises, dt, mode, z[i], r[i], readings[i], noise[i, 0], noise[i, 1], guard[i],
                    depth[i, 0], depth[i, 1], positions, coefficients, limit, new_m, new_p, new_w, pred_m, pred_p,
                    pred_w, d2,
                )  # fmt: skip
                if k != 0:
                    break
                mode = MEASURE_FIX
            if k < 0:
                return i
            # The gate is p = 0.001 at the measurement's degrees of freedom (a depth adds one).
            nearest = d2[0]
            for j in range(1, n_models):
                nearest = d2[j] if d2[j] < nearest else nearest
            if nearest > (gate if k == 3 else gate * CHI2_GATE_DEPTH / CHI2_GATE):
                rejected += 1
                if rejected >= reset_after:
                    _restart_into(z[i], r[i], speed_var, start, m, p, w)
                    rejected, flag = 0, FLAG_RESET
                else:  # coast on the prediction: no fix, so the models' probabilities are the predicted ones
                    m, p, w, flag = pred_m, pred_p, pred_w, FLAG_GATED
            else:
                m, p, w, rejected = new_m, new_p, new_w, 0
        t_last = t
        # element by element: an array assignment compiles a shape check with a formatted message (seconds)
        for j in range(n_models):
            out_probabilities[i, j] = w[j]
            for a in range(6):
                out_means[i, j, a] = m[j, a]
                for b in range(6):
                    out_covs[i, j, a, b] = p[j, a, b]
        out_flags[i], out_rejected[i] = flag, rejected
        _merge_into(w, m, p, out_merged[i])
    return -1


def measurement_covariances(covs, min_std: float, max_std: float = math.inf) -> np.ndarray:
    """Fixes' 3x3 covariances (N, 3, 3), symmetrized, every direction's std within [min_std, max_std]."""
    r = _symmetric(np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3))
    if not np.isfinite(r).all():
        raise ValueError("a fix to filter must have a finite covariance")
    floor, ceiling = min_std * min_std, max_std * max_std
    # Only rows that may have an eigenvalue outside [floor, ceiling] are decomposed: a batched eigh of
    # 3x3s costs several times the whole test. A row passes when r - floor I and ceiling I - r are
    # clearly positive definite (a margin of CLAMP_MARGIN over the bound, far above the rounding of
    # the minors); one near a bound goes to eigh and is clamped, or not, exactly as eigh says.
    maybe = np.empty(len(r), dtype=np.bool_)
    _near_bounds(r, floor * (1 + CLAMP_MARGIN), ceiling * (1 - CLAMP_MARGIN), maybe)
    if maybe.any():
        rows = np.flatnonzero(maybe)
        w, v = np.linalg.eigh(r[rows])
        clamp = (w.min(axis=1) < floor) | (w.max(axis=1) > ceiling)
        if clamp.any():
            vc = v[clamp]
            r[rows[clamp]] = _symmetric((vc * np.clip(w[clamp], floor, ceiling)[:, None, :]) @ np.swapaxes(vc, 1, 2))
    return np.ascontiguousarray(r)


CLAMP_MARGIN = 1e-6


@compiled
def _near_bounds(r, low, high, out):
    """out[n]: whether row n of r (N, 3, 3) may have an eigenvalue under `low` or over `high`: it does not
    when r - low I and high I - r are both positive definite, by their leading minors (Sylvester); an
    infinite `high` (no ceiling) bounds nothing. One pass, compiled: in numpy the two tests took ten
    array operations (a batch's determinants among them), several times this."""
    for n in range(r.shape[0]):
        out[n] = not (_minors_positive(r[n], low, 1.0) and (np.isinf(high) or _minors_positive(r[n], high, -1.0)))


@compiled
def _minors_positive(m, shift, sign):
    """Whether sign (m - shift I) has positive leading minors (1x1, 2x2 and its determinant)."""
    a00, a01, a02 = sign * (m[0, 0] - shift), sign * m[0, 1], sign * m[0, 2]
    a10, a11, a12 = sign * m[1, 0], sign * (m[1, 1] - shift), sign * m[1, 2]
    a20, a21, a22 = sign * m[2, 0], sign * m[2, 1], sign * (m[2, 2] - shift)
    det = a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)
    return a00 > 0 and a00 * a11 - a01 * a10 > 0 and det > 0


# --- The filter -----------------------------------------------------------------------


class TrackFilter:
    """The IMM filter over `state` (updated in place: its t is the last fix's)."""

    def __init__(self, params: FilterParams | None = None, state: TrackState | None = None):
        self.params = params or FilterParams()
        self.state = state or TrackState()

    def update(self, t: float, position, cov, reading: Reading | None = None) -> Estimate:
        """Feed one fix: position (3,), its covariance (3, 3), and, if known, the reading it came from;
        time-ordered (t not older than the last). See `run`."""
        return self.run([t], [position], [cov], [reading]).estimates()[0]

    def run(
        self, times: Sequence[float] | np.ndarray, positions, covs, readings: Sequence[Reading | None] | Readings
    ) -> Filtered:
        """Feed fixes in time order (times (N,), positions (N, 3), covs (N, 3, 3), the readings they came
        from or None, or all of them as `Readings`): each one's estimate and the state after it, as arrays
        (`Filtered`).

        With a reading (its noise stated), a step updates on the reading itself, where it observes every
        direction at the predicted position (`reading_max_std`); elsewhere, at a (re)start, and without
        a reading, on the fix. The fixes go through the compiled loop in runs of one layout."""
        s, prm = self.state, self.params
        if not len(times):
            return Filtered.empty(len(s.probabilities))
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        z = np.ascontiguousarray(np.asarray(positions, dtype=np.float64).reshape(-1, 3))
        if len(z) != len(t) or len(covs) != len(t) or len(readings) != len(t):
            raise ValueError("times, positions, covariances and readings must be as many")
        if not (np.isfinite(t).all() and np.isfinite(z).all()):
            raise ValueError("a fix to filter must have a finite position and time")
        if s.t is not None and t[0] < s.t:
            raise ValueError(f"fix at t={t[0]} is older than the filter's state at t={s.t}")
        if len(t) > 1 and (t[1:] < t[:-1]).any():
            bad = int(np.argmax(t[1:] < t[:-1])) + 1
            raise ValueError(f"fix at t={t[bad]} is older than the filter's state at t={t[bad - 1]}")
        r = measurement_covariances(covs, prm.min_std, prm.max_std)
        if isinstance(readings, Readings):
            return self._run(t, z, r, readings.layout, _reading_rows(readings))
        parts: list[Filtered] = []
        start = 0
        while start < len(t):  # runs of fixes whose readings share one layout (or have none)
            layout, stop = _layout_of(readings[start]), start + 1
            while stop < len(t):
                other = _layout_of(readings[stop])
                if other is not None and other is not layout:
                    if layout is not None:
                        break
                    layout = other
                stop += 1
            rows = _reading_rows(readings[start:stop])
            parts.append(self._run(t[start:stop], z[start:stop], r[start:stop], layout, rows))
            start = stop
        return parts[0] if len(parts) == 1 else Filtered.concatenate(parts)

    def _run(self, t, z, r, layout, rows: tuple[np.ndarray, ...]) -> Filtered:
        s, prm = self.state, self.params
        n, n_models = len(t), len(s.probabilities)
        use, fields, noise, guard, depth = rows
        sources = (layout.positions, layout.coefficients) if layout is not None else (_NO_SOURCES, _ZERO1)
        settings = np.array(
            [*prm.noises, prm.quiet_sojourn_s, prm.manoeuvre_sojourn_s, prm.initial_speed_std, prm.gate,
             prm.reset_after, prm.max_gap_s, prm.reading_max_std]
        )  # fmt: skip
        out_means, out_covs, out_p = np.empty((n, n_models, 6)), np.empty((n, n_models, 6, 6)), np.empty((n, n_models))
        out_flags, out_rejected, out_merged = np.empty(n, np.int64), np.empty(n, np.int64), np.empty((n, 7, 6))
        # (the ignore: numba's stub for a compiled function takes a few arguments only)
        bad = _imm_run(  # type: ignore[call-arg]
            s.means, s.covs, s.probabilities, math.nan if s.t is None else s.t, s.rejected, t, z, r, use, fields,
            noise, guard, depth, *sources, settings, np.array(START_PROBABILITIES), out_means, out_covs, out_p,
            out_flags, out_rejected, out_merged,
        )  # fmt: skip
        if bad >= 0:
            raise ValueError("a fix to filter must have a positive-definite covariance")
        packed = _pack(t, out_rejected, out_flags, out_p, out_means, out_covs)  # each fix's state
        s.t, s.rejected, s.flags = float(t[-1]), int(out_rejected[-1]), FLAGS[int(out_flags[-1])]
        s.means, s.covs, s.probabilities = out_means[-1].copy(), out_covs[-1].copy(), out_p[-1].copy()
        return Filtered(t.copy(), out_merged[:, 0], out_merged[:, 1:], out_p[:, 1].copy(), out_flags, packed)


@dataclass
class Filtered:
    """What a run gives, as arrays over its n fixes: each one's merged estimate (mean (n, 6), covariance
    (n, 6, 6)), the manoeuvre model's probability, its flag (a FLAGS code) and the state after it, packed
    (n, 3 + 43 M) as `TrackState.to_bytes` lays one out; `estimates` is the same as a list."""

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    mode_probability: np.ndarray
    flags: np.ndarray
    packed: np.ndarray

    @classmethod
    def empty(cls, n_models: int) -> Filtered:
        return cls(np.empty(0), np.empty((0, 6)), np.empty((0, 6, 6)), np.empty(0), np.empty(0, np.int64),
                   np.empty((0, 3 + 43 * n_models), dtype=PACKED))  # fmt: skip

    @classmethod
    def concatenate(cls, parts: Sequence[Filtered]) -> Filtered:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    def std(self) -> np.ndarray:
        """(n, 6): position then velocity."""
        return np.sqrt(np.diagonal(self.cov, axis1=1, axis2=2))

    def named_flags(self) -> list[tuple[str, ...]]:
        return [FLAGS[code] for code in self.flags.tolist()]

    def states(self) -> list[bytes]:
        """Each fix's state, as TrackState.from_bytes (and the store) take it."""
        return [row.tobytes() for row in self.packed]

    def estimates(self) -> list[Estimate]:
        sd = self.std()
        return [
            Estimate(t, mean[:3], mean[3:], s[:3], s[3:], named, cov, mode)
            for t, mean, s, named, cov, mode in zip(
                self.t.tolist(), self.mean.tolist(), sd.tolist(), self.named_flags(),
                self.cov[:, :3, :3].tolist(), self.mode_probability.tolist(), strict=True,
            )
        ]  # fmt: skip


def _layout_of(reading: Reading | None) -> Layout | None:
    return None if reading is None or not reading.usable else reading.layout


NO_READING = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.nan, math.nan)


def _reading_rows(readings: Sequence[Reading | None] | Readings) -> tuple[np.ndarray, ...]:
    """What the compiled loop takes of a run's readings: whether to update on each (n,), and its field
    (n, 3), noise [level, floor] (n, 2), guard (n,) and depth [z, z_std] (n, 2); zeros, and NaN depths,
    where a fix has no usable reading."""
    if isinstance(readings, Readings):
        use = noise_stated(readings.level, readings.noise_floor)
        guard = np.full(len(readings), readings.guard)
        columns = (readings.fields, readings.level, readings.noise_floor, guard, readings.z, readings.z_std)
        rows = np.column_stack(columns).astype(np.float64, copy=False)  # a new array already
        rows[~use] = NO_READING
    else:
        usable = [r if r is not None and r.usable else None for r in readings]
        rows = np.array(
            [NO_READING if r is None else (*r.field, r.level, r.noise_floor, r.guard, r.z, r.z_std) for r in usable],
            dtype=np.float64,
        ).reshape(len(readings), 8)
        use = np.array([r is not None for r in usable], dtype=np.bool_)
    depth = rows[:, 6:8].copy()
    depth[~np.isfinite(depth[:, 0])] = np.nan  # a depth is its z; no z, no std either
    return use, rows[:, 0:3].copy(), rows[:, 3:5].copy(), rows[:, 5].copy(), depth


def warm(layout: Layout) -> None:
    """Compile the step before a service takes requests: numba compiles it on first use (seconds)."""
    f = TrackFilter()
    centre = np.array([0.0, 0.0, 1.0]) + layout.positions.mean(axis=0)
    reading = Reading(layout, field_and_jacobian(layout, centre[None])[0][0].tolist(), 0.05)
    for t in (0.0, 0.1, 0.2):
        f.update(t, centre, np.eye(3), reading)
    f.update(0.3, centre, np.eye(3))
    smooth([f.state])


class ConstantVelocityFilter:
    """The former API: fixes with per-axis std (a diagonal covariance). New code: `TrackFilter`."""

    def __init__(self, params: FilterParams | None = None, state: TrackState | None = None):
        self.filter = TrackFilter(params, state)

    @property
    def params(self) -> FilterParams:
        return self.filter.params

    @property
    def state(self) -> TrackState:
        return self.filter.state

    def update(self, t: float, position, std) -> Estimate:
        sd = np.asarray(std, dtype=np.float64).reshape(3)
        if not np.isfinite(sd).all():
            raise ValueError("a fix to filter must have a finite position and std")
        return self.filter.update(t, position, np.diag(sd * sd))


# --- The smoother ---------------------------------------------------------------------


def smooth(states: Iterable[TrackState | bytes | dict], params: FilterParams | None = None) -> list[Estimate]:
    """Rauch-Tung-Striebel smoothed estimates at the fixes of `states` (the filter's, one per
    filtered fix, in time order, as `TrackState`, `to_bytes()` or `to_dict()`), over that window alone.

    The pass runs on the moment-matched IMM estimates, with each step's process noise the
    mode-weighted sum_j c_j Q_j (`effective_process_covariance`); a restart ("reset") begins
    a new segment, which is smoothed on its own.
    """
    prm = params or FilterParams()
    window = [TrackState.load(s) for s in states]
    out: list[Estimate] = []
    start = 0
    for k in range(1, len(window) + 1):
        if k == len(window) or "reset" in window[k].flags:
            out.extend(_smooth_segment(window[start:k], prm))
            start = k
    return out


def _smooth_segment(states: Sequence[TrackState], params: FilterParams) -> list[Estimate]:
    if not states:
        return []
    merged = [s.merged() for s in states]
    mean, cov = merged[-1]
    smoothed = [(mean, cov)]
    for k in range(len(states) - 2, -1, -1):
        tk, tn = states[k].t, states[k + 1].t
        assert tk is not None and tn is not None and tn >= tk, "states to smooth must be in time order"
        x, p = merged[k]
        f = transition(tn - tk)
        p_pred = _symmetric(f @ p @ f.T + effective_process_covariance(params, states[k].probabilities, tn - tk))
        gain = np.linalg.solve(p_pred, f @ p).T  # P F' P_pred^-1
        mean = x + gain @ (mean - f @ x)
        cov = _symmetric(p + gain @ (cov - p_pred) @ gain.T)
        smoothed.append((mean, cov))
    smoothed.reverse()
    return [
        _estimate(s.t, m, c, s.flags, float(s.probabilities[1]))
        for s, (m, c) in zip(states, smoothed, strict=True)
        if s.t is not None
    ]
