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

Stored per fix, a `TrackState` (JSON through `to_dict`, floats exact through
`json.dumps`/`json.loads`) is everything the filter carries to the next fix:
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
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, Field

from efiln.uncertainty import CHI2_GATE

# The project's one chi-square gate (3 degrees of freedom, p = 0.001), shared with the solver.
DEFAULT_GATE = CHI2_GATE
STATE_FORMAT = 2  # TrackState.to_dict's "format"; the former filter's states have none
# Mode probabilities at a (re)start, and of a converted former state: [quiet, manoeuvre].
START_PROBABILITIES = (0.5, 0.5)


class FilterParams(BaseModel):
    process_noise: float = Field(0.01, gt=0, description="quiet model: white-acceleration spectral density, m^2/s^3")
    manoeuvre_noise: float = Field(
        1.0, gt=0, description="manoeuvre model: white-acceleration spectral density, m^2/s^3"
    )
    quiet_sojourn_s: float = Field(30.0, gt=0, description="mean time in the quiet model before a manoeuvre, s")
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
    leave_quiet = -math.expm1(-dt / params.quiet_sojourn_s)
    leave_manoeuvre = -math.expm1(-dt / params.manoeuvre_sojourn_s)
    return np.array([[1 - leave_quiet, leave_quiet], [leave_manoeuvre, 1 - leave_manoeuvre]])


def _symmetric(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def _merge(weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the Gaussian mixture sum_i w_i N(means_i, covs_i)."""
    mean = weights @ means
    spread = means - mean
    cov = np.einsum("i,ijk->jk", weights, covs) + np.einsum("i,ij,ik->jk", weights, spread, spread)
    return mean, _symmetric(cov)


def effective_process_covariance(params: FilterParams, probabilities: np.ndarray, dt: float) -> np.ndarray:
    """sum_j c_j Q_j, c = the models' predicted probabilities after dt: with it, the mixture's
    predicted mean and covariance are exactly F x and F P F' + Q (x, P: the merged filtered ones)."""
    predicted = probabilities @ switching(params, dt)
    return sum(
        (c * process_covariance(q, dt) for c, q in zip(predicted.tolist(), params.noises, strict=True)),
        np.zeros((6, 6)),
    )


def measurement_covariance(cov, min_std: float, max_std: float = math.inf) -> np.ndarray:
    """A fix's 3x3 covariance, symmetrized, with every direction's std within [min_std, max_std]."""
    r = _symmetric(np.asarray(cov, dtype=np.float64).reshape(3, 3))
    if not np.isfinite(r).all():
        raise ValueError("a fix to filter must have a finite covariance")
    w, v = np.linalg.eigh(r)
    floor, ceiling = min_std * min_std, max_std * max_std
    if w.min() >= floor and w.max() <= ceiling:
        return r
    return _symmetric((v * np.clip(w, floor, ceiling)) @ v.T)


def estimate_of(state: TrackState) -> Estimate:
    """The estimate a state stands for: the merged position, velocity and their uncertainty."""
    assert state.t is not None, "an estimate exists only once a fix has started the track"
    mean, cov = state.merged()
    return _estimate(state.t, mean, cov, state.flags, float(state.probabilities[1]))


def _estimate(t: float, mean: np.ndarray, cov: np.ndarray, flags: tuple[str, ...], mode: float) -> Estimate:
    var = np.diagonal(cov)
    return Estimate(
        float(t),
        mean[:3].tolist(),
        mean[3:].tolist(),
        np.sqrt(var[:3]).tolist(),
        np.sqrt(var[3:]).tolist(),
        flags,
        cov[:3, :3].tolist(),
        mode,
    )


# --- The filter -----------------------------------------------------------------------


class TrackFilter:
    """The IMM filter over `state` (updated in place: its t is the last fix's)."""

    def __init__(self, params: FilterParams | None = None, state: TrackState | None = None):
        self.params = params or FilterParams()
        self.state = state or TrackState()

    def update(self, t: float, position, cov) -> Estimate:
        """Feed one fix: position (3,), its covariance (3, 3); time-ordered (t not older than the last)."""
        s, prm = self.state, self.params
        t = float(t)
        z = np.asarray(position, dtype=np.float64).reshape(3)
        if not (np.isfinite(z).all() and math.isfinite(t)):
            raise ValueError("a fix to filter must have a finite position and time")
        r = measurement_covariance(cov, prm.min_std, prm.max_std)
        if s.t is not None and t < s.t:
            raise ValueError(f"fix at t={t} is older than the filter's state at t={s.t}")
        if s.t is None or t - s.t > prm.max_gap_s:
            return self._restart(t, z, r)
        dt = t - s.t
        # Mixing: each model j starts the step from the mixture of where the models i were.
        joint = s.probabilities[:, None] * switching(prm, dt)  # [i, j]: model i before, j after
        predicted = joint.sum(axis=0)
        mix = joint / predicted  # [i, j]: P(model i before | model j after)
        m0 = mix.T @ s.means
        spread = s.means[None, :, :] - m0[:, None, :]  # [j, i, :]
        p0 = np.einsum("ij,ikl->jkl", mix, s.covs) + np.einsum("ij,jik,jil->jkl", mix, spread, spread)
        # Predict each model, and its innovation.
        f = transition(dt)
        m = m0 @ f.T
        p = _symmetric(f @ p0 @ f.T + np.multiply.outer(np.array(prm.noises), process_covariance(1.0, dt)))
        innovation = z - m[:, :3]
        innovation_cov = _symmetric(p[:, :3, :3] + r)
        inverse = np.linalg.inv(innovation_cov)
        d2 = np.einsum("ja,jab,jb->j", innovation, inverse, innovation)
        s.t = t
        if d2.min() > prm.gate:
            s.rejected += 1
            if s.rejected >= prm.reset_after:
                return self._restart(t, z, r)
            # Coast on the prediction: no fix, so the models' probabilities are the predicted ones.
            s.means, s.covs, s.probabilities, s.flags = m, p, predicted, ("gated",)
            return estimate_of(s)
        s.rejected = 0
        gain = p[:, :, :3] @ inverse  # P H' S^-1
        keep = np.broadcast_to(np.eye(6), p.shape).copy()
        keep[:, :, :3] -= gain  # I - K H
        s.means = m + np.einsum("jab,jb->ja", gain, innovation)
        s.covs = _symmetric(keep @ p @ np.swapaxes(keep, 1, 2) + gain @ r @ np.swapaxes(gain, 1, 2))  # Joseph
        log_w = np.log(predicted) - 0.5 * (d2 + np.linalg.slogdet(innovation_cov)[1])
        w = np.exp(log_w - log_w.max())
        s.probabilities, s.flags = w / w.sum(), ()
        return estimate_of(s)

    def _restart(self, t: float, z: np.ndarray, r: np.ndarray) -> Estimate:
        s = self.state
        cov = np.zeros((6, 6))
        cov[:3, :3] = r
        cov[3:, 3:] = np.eye(3) * self.params.initial_speed_std**2
        mean = np.concatenate([z, np.zeros(3)])
        modes = len(START_PROBABILITIES)
        s.t, s.rejected, s.flags = t, 0, ("reset",)
        s.means, s.covs = np.repeat(mean[None], modes, axis=0), np.repeat(cov[None], modes, axis=0)
        s.probabilities = np.array(START_PROBABILITIES)
        return estimate_of(s)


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


def smooth(states: Iterable[TrackState | dict], params: FilterParams | None = None) -> list[Estimate]:
    """Rauch-Tung-Striebel smoothed estimates at the fixes of `states` (the filter's, one per
    filtered fix, in time order, as `TrackState` or `to_dict()`), over that window alone.

    The pass runs on the moment-matched IMM estimates, with each step's process noise the
    mode-weighted sum_j c_j Q_j (`effective_process_covariance`); a restart ("reset") begins
    a new segment, which is smoothed on its own.
    """
    prm = params or FilterParams()
    window = [s if isinstance(s, TrackState) else TrackState.from_dict(s) for s in states]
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
