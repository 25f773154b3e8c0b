"""A constant-velocity Kalman filter for one vehicle, fed with fixes and their std.

State per axis: position and velocity. The fixes carry per-axis standard
deviations (diagonal measurement covariance), and the constant-velocity model
does not couple the axes, so the 6-state filter splits exactly into three
2-state filters: a step is a few dozen float operations in plain Python,
cheaper than one small numpy call, which is what ingest at thousands of fixes
per second needs.

Process noise is white acceleration with spectral density `process_noise`
(m^2/s^3): the filter expects the velocity to wander by about
sqrt(process_noise * dt) per step. A fix whose innovation is too unlikely
(Mahalanobis d^2 over `gate` for 3 degrees of freedom) is rejected as an
outlier; after `reset_after` rejections in a row, or a gap longer than
`max_gap_s`, the filter restarts from the next fix (the vehicle really is
elsewhere, or too much time has passed to trust the old velocity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import BaseModel, Field

from efiln.uncertainty import CHI2_GATE

# The project's one chi-square gate (3 degrees of freedom, p = 0.001), shared with the solver.
DEFAULT_GATE = CHI2_GATE


class FilterParams(BaseModel):
    process_noise: float = Field(0.02, gt=0, description="white-acceleration spectral density, m^2/s^3")
    initial_speed_std: float = Field(2.0, gt=0, description="prior std of each velocity component at a (re)start, m/s")
    gate: float = Field(DEFAULT_GATE, gt=0, description="Mahalanobis d^2 above which a fix is rejected as an outlier")
    reset_after: int = Field(5, ge=1, description="consecutive rejected fixes that restart the filter")
    max_gap_s: float = Field(10.0, gt=0, description="a longer gap between fixes restarts the filter")
    min_std: float = Field(
        1e-3, gt=0, description="floor on a fix's std, m (a noise-free fix is not infinitely precise)"
    )


@dataclass
class Estimate:
    """One filtered fix: the state after the update at time t."""

    t: float
    position: list[float]
    velocity: list[float]
    std: list[float]
    velocity_std: list[float]
    flags: tuple[str, ...]


@dataclass
class TrackState:
    """Everything the filter carries from one fix to the next (stored as JSON)."""

    t: float | None = None
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # per axis: [P_xx, P_xv, P_vv]
    covariance: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0, 0.0] for _ in range(3)])
    rejected: int = 0

    def to_dict(self) -> dict:
        return {
            "t": self.t,
            "position": self.position,
            "velocity": self.velocity,
            "covariance": self.covariance,
            "rejected": self.rejected,
        }

    @classmethod
    def from_dict(cls, data: dict) -> TrackState:
        return cls(
            data["t"],
            list(data["position"]),
            list(data["velocity"]),
            [list(c) for c in data["covariance"]],
            int(data["rejected"]),
        )


class ConstantVelocityFilter:
    def __init__(self, params: FilterParams | None = None, state: TrackState | None = None):
        self.params = params or FilterParams()
        self.state = state or TrackState()

    def _restart(self, t: float, position, std) -> Estimate:
        s = self.state
        v0 = self.params.initial_speed_std**2
        s.t, s.position, s.velocity, s.rejected = t, list(position), [0.0, 0.0, 0.0], 0
        s.covariance = [[sd * sd, 0.0, v0] for sd in std]
        return self._estimate(("reset",))

    def _estimate(self, flags: tuple[str, ...]) -> Estimate:
        s = self.state
        assert s.t is not None, "an estimate exists only once a fix has started the track"
        return Estimate(
            s.t,
            list(s.position),
            list(s.velocity),
            [math.sqrt(c[0]) for c in s.covariance],
            [math.sqrt(c[2]) for c in s.covariance],
            flags,
        )

    def update(self, t: float, position, std) -> Estimate:
        """Feed one fix (time-ordered: t must not be older than the last)."""
        s, prm = self.state, self.params
        position = [float(x) for x in position]
        std = [max(float(sd), prm.min_std) for sd in std]
        if not all(map(math.isfinite, position + std)):
            raise ValueError("a fix to filter must have a finite position and std")
        if s.t is not None and t < s.t:
            raise ValueError(f"fix at t={t} is older than the filter's state at t={s.t}")
        if s.t is None or t - s.t > prm.max_gap_s:
            return self._restart(t, position, std)
        dt = t - s.t
        q = prm.process_noise
        q11, q12, q22 = q * dt**3 / 3, q * dt**2 / 2, q * dt
        predicted = []
        d2 = 0.0
        for a in range(3):
            pxx, pxv, pvv = s.covariance[a]
            x = s.position[a] + s.velocity[a] * dt
            pxx = pxx + 2 * dt * pxv + dt * dt * pvv + q11
            pxv = pxv + dt * pvv + q12
            pvv = pvv + q22
            innovation_var = pxx + std[a] * std[a]
            innovation = position[a] - x
            d2 += innovation * innovation / innovation_var
            predicted.append((x, pxx, pxv, pvv, innovation, innovation_var))
        s.t = t
        if d2 > prm.gate:
            s.rejected += 1
            if s.rejected >= prm.reset_after:
                return self._restart(t, position, std)
            for a, (x, pxx, pxv, pvv, _, _) in enumerate(predicted):  # coast on the prediction
                s.position[a], s.covariance[a] = x, [pxx, pxv, pvv]
            return self._estimate(("gated",))
        s.rejected = 0
        for a, (x, pxx, pxv, pvv, innovation, innovation_var) in enumerate(predicted):
            kx, kv = pxx / innovation_var, pxv / innovation_var
            s.position[a] = x + kx * innovation
            s.velocity[a] += kv * innovation
            s.covariance[a] = [pxx - kx * pxx, pxv - kx * pxv, pvv - kv * pxv]
        return self._estimate(())
