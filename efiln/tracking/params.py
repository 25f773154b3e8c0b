"""What the filter is told and what it answers: its parameters, the readings a fix came from, an estimate."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, Field

from efiln.physics import Layout
from efiln.uncertainty import CHI2_GATE, RELATIVE_GUARD

# The project's one chi-square gate (3 degrees of freedom, p = 0.001), shared with the solver.
DEFAULT_GATE = CHI2_GATE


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
