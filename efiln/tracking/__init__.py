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

Stored per fix, a `TrackState` (packed as float64 bytes by `to_bytes`) is
everything the filter carries to the next fix; the same states, in time
order, are what `smooth` needs.

The rooms: `params` (what the filter is told and answers), `state` (a state
and its bytes), `imm` (one step, readable), `compiled` (the same step and the
loop over a run, compiled), `algebra` (the compiled pieces they share),
`filter` (`TrackFilter`), `smoother` (`smooth`).
"""

from efiln.tracking.filter import Filtered, TrackFilter, measurement_covariances, warm
from efiln.tracking.imm import (
    effective_process_covariance,
    mix_and_predict,
    process_covariance,
    reading_measurement,
    switching,
    transition,
    update_reference,
)
from efiln.tracking.params import DEFAULT_GATE, Estimate, FilterParams, Reading, Readings, noise_stated
from efiln.tracking.smoother import smooth
from efiln.tracking.state import FLAGS, PACKED, START_PROBABILITIES, TrackState

__all__ = [
    "DEFAULT_GATE",
    "FLAGS",
    "PACKED",
    "START_PROBABILITIES",
    "Estimate",
    "FilterParams",
    "Filtered",
    "Reading",
    "Readings",
    "TrackFilter",
    "TrackState",
    "effective_process_covariance",
    "measurement_covariances",
    "mix_and_predict",
    "noise_stated",
    "process_covariance",
    "reading_measurement",
    "smooth",
    "switching",
    "transition",
    "update_reference",
    "warm",
]
