"""Body-frame readings: drawn as a vehicle's sensor sees them, and the solver measured against their bound.

A reading (`body_readings`): a true point uniform in the domain, a true
attitude with roll and pitch uniform within +-TILT_DEG and any yaw, the
sensor's channels m_s = R^T E(p) (R = R_ln R_nb R_mount, efiln.attitude's
conventions, at the site heading), each with relative noise m_s,i (1 + level n);
the stated attitude is the true one plus N(0, std^2) per angle. The section
(`body_frame`) localizes them with that attitude and its std stated, and again
with the same attitude stated as exact (std 0: the attitude error ignored),
against the bound that integrates the attitude error on the same readings
(training/bayes.py `body_bayes_bound`), with each answer's per-axis 2-sigma
coverage and readings/s on a larger batch beside the network alone's (refine off).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from efiln import physics
from efiln.attitude import Attitude
from efiln.solver import Localizer
from efiln.training.bayes import ATTITUDE_DRAWS, body_bayes_bound
from efiln.training.metrics import error_metrics, timed

TILT_DEG = 15.0  # the true roll and pitch are uniform within this (degrees)
DEFAULT_STD_DEG = (0.5, 0.5, 3.0)
DEFAULT_HEADING_DEG = 30.0


class BodyReadings(NamedTuple):
    truth: np.ndarray  # (N, 3) m, layout frame
    readings: np.ndarray  # (N, 3) sensor frame, noisy
    stated: Attitude  # the stated attitude (true + error) with its std
    exact: Attitude  # the true attitude, std 0


def body_readings(
    layout: physics.Layout,
    domain: physics.Domain,
    count: int,
    level: float,
    std_deg,
    heading_deg: float,
    rng: np.random.Generator,
    noise_floor: float = 0.0,
) -> BodyReadings:
    """`count` body-frame readings at relative noise `level` with a stated attitude of error std `std_deg`."""
    truth = domain.sample(count, rng)
    tilt = rng.uniform(-TILT_DEG, TILT_DEG, (count, 2))
    true_deg = np.column_stack([tilt, rng.uniform(-180.0, 180.0, count)])
    exact = Attitude.from_degrees(true_deg, 0.0, heading_deg=heading_deg)
    clean = np.einsum("nji,nj->ni", exact.rotation(), physics.field(layout, truth))  # R^T E
    readings = physics.add_noise(clean, level, rng, noise_floor)
    std = np.broadcast_to(np.asarray(std_deg, dtype=np.float64), (3,))
    stated = Attitude.from_degrees(true_deg + rng.standard_normal((count, 3)) * std, std, heading_deg=heading_deg)
    return BodyReadings(truth, readings, stated, exact)


def parse_std(text) -> tuple[float, float, float]:
    """An attitude error std: 'roll,pitch,yaw' or one number (degrees), or a sequence of three."""
    values = [float(v) for v in text.split(",")] if isinstance(text, str) else list(np.atleast_1d(text))
    if len(values) == 1:
        values *= 3
    if len(values) != 3 or not all(np.isfinite(v) and v >= 0 for v in values):
        raise ValueError(f"attitude std {text!r}: 'roll,pitch,yaw' or one number, degrees >= 0")
    return (float(values[0]), float(values[1]), float(values[2]))


def ignoring_error(attitude: Attitude) -> Attitude:
    """The same stated attitude, its error std taken as 0."""
    return Attitude(attitude.radians, np.zeros_like(attitude.std), attitude.mount, attitude.heading_deg)


def coverage(truth: np.ndarray, fixes, k: float = 2.0) -> list[float]:
    """Per-axis share of errors within k reported sigmas."""
    return np.mean(np.abs(fixes.positions - truth) <= k * fixes.std, axis=0).tolist()


def accuracy(
    localizer: Localizer,
    r: BodyReadings,
    level: float,
    draws: int = ATTITUDE_DRAWS,
    noise_floor: float = 0.0,
    bound: dict | None = None,
) -> dict:
    """The bound on readings `r` and the solver's answers on them, with the attitude's std stated and with it
    ignored: per-axis MAE, its ratio to the bound's, 2-sigma coverage, the share answered valid. bound: the
    bound already summed on these readings (body_bayes_bound's answer), or None."""
    layout, domain = localizer.layout, localizer.domain
    if bound is None:
        bound = body_bayes_bound(
            layout, domain, r.truth, r.readings, r.stated, level, noise_floor, draws=draws, tilt_limit_deg=TILT_DEG
        )
    bound_mae = np.array(bound["mae"])
    result: dict = {
        "points": len(r.truth),
        "noise": level,
        "attitude_std_deg": np.degrees(r.stated.std[0]).tolist(),
        "site_heading_deg": r.stated.heading_deg,
        "bayes": {"mae": bound["mae"], "rmse": bound["rmse"], "draws": bound["draws"], "grid": bound["grid"]},
    }
    for label, attitude in (("attitude std stated", r.stated), ("attitude error ignored", ignoring_error(r.stated))):
        fixes = localizer.localize(r.readings, refine=True, noise=level, noise_floor=noise_floor, attitude=attitude)
        metrics = error_metrics(r.truth, fixes.positions)
        metrics["vs_bound"] = (np.array(metrics["mae"]) / bound_mae).tolist()
        metrics["within_2sigma_per_axis"] = coverage(r.truth, fixes)
        metrics["valid"] = float(np.mean(fixes.valid))
        result[label] = metrics
    return result


def body_frame(
    localizer: Localizer,
    count: int,
    level: float,
    std_deg,
    heading_deg: float,
    rng: np.random.Generator,
    batch: int = 10_000,
    draws: int = ATTITUDE_DRAWS,
) -> dict:
    """The body-frame section: `accuracy` on `count` readings, and readings/s on `batch` more, refined with
    the attitude stated beside the network alone (refine off) on the same batch."""
    layout, domain = localizer.layout, localizer.domain
    result = accuracy(localizer, body_readings(layout, domain, count, level, std_deg, heading_deg, rng), level, draws)
    many = body_readings(layout, domain, batch, level, std_deg, heading_deg, rng)
    _, network_s = timed(lambda: localizer.localize(many.readings, refine=False, attitude=many.stated))
    _, refined_s = timed(lambda: localizer.localize(many.readings, refine=True, noise=level, attitude=many.stated))
    result["readings_per_s"] = {"batch": batch, "network": batch / network_s, "refined": batch / refined_s}
    return result
