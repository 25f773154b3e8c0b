"""What the solver accepts: readings and measured depths checked, and the misfit it measures."""

from __future__ import annotations

import numpy as np

from efiln.physics import Sensor, compiled, loop_input
from efiln.uncertainty import Depth

DEFAULT_Z_STD = 0.05  # m: a depth sensor's std when a reading gives none


class ReadingsError(ValueError):
    """Readings that carry no answer: the caller's input, not a fault of the solver."""


def check_readings(readings: np.ndarray) -> None:
    """Raise ReadingsError, naming the first bad row, for readings that carry no answer."""
    if readings.ndim != 2 or readings.shape[1] != 3:
        raise ReadingsError(f"readings must be N x 3, got shape {readings.shape}")
    bad = np.full(3, -1, dtype=np.int64)  # the first row of each fault, -1 for none: one compiled pass
    _first_bad(loop_input(readings), bad)
    not_finite, zero, huge = bad.tolist()
    if not_finite >= 0:
        raise ReadingsError(f"row {not_finite} is not finite")
    if zero >= 0:
        raise ReadingsError(f"row {zero} is a zero field (or too small to square in float64): it carries no position")
    if huge >= 0:
        raise ReadingsError(f"row {huge} is too large to square in float64 (|E| >= 1e154 V/m)")


@compiled
def _first_bad(readings, bad):
    """bad[0..2] (-1 on entry): the first row not finite, squaring to 0, squaring past float64."""
    for n in range(readings.shape[0] - 1, -1, -1):  # backwards, so each keeps its first row
        x, y, z = readings[n, 0], readings[n, 1], readings[n, 2]
        squared = x * x + y * y + z * z
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            bad[0] = n
        elif not squared > 0:
            bad[1] = n
        elif not np.isfinite(squared):
            bad[2] = n


def source_scales(source_scale, count: int) -> np.ndarray | None:
    """Each row's source scale (measured over nominal current), checked; None where none is stated."""
    if source_scale is None:
        return None
    scales = np.asarray(source_scale, dtype=np.float64)
    if scales.ndim > 1 or (scales.ndim == 1 and scales.shape != (count,)):
        raise ReadingsError(f"source_scale must be a number or one per reading ({count},), got shape {scales.shape}")
    scales = np.broadcast_to(scales, (count,))
    bad = ~(np.isfinite(scales) & (scales > 0))
    if bad.any():
        raise ReadingsError(f"source_scale of row {int(np.argmax(bad))} must be a finite number > 0")
    return scales


def corrected(readings: np.ndarray, sensor: Sensor, scales: np.ndarray | None) -> np.ndarray:
    """The field the layout's nominal sources would give behind each reading: the sensor's gains and
    offsets undone (efiln.physics.Sensor), then divided by its source scale (every current scales alike)."""
    if not sensor.identity:
        readings = sensor.correct(readings)
    return readings if scales is None else readings / scales[:, None]


def measured_depth(z, z_std, count: int) -> Depth:
    """The depth of each row (NaN: none) and its std, checked: ReadingsError for what cannot be one."""
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (count,):
        raise ReadingsError(f"z must hold one value per reading ({count},), got shape {z.shape}")
    if np.isinf(z).any():
        raise ReadingsError(f"z of row {int(np.argmax(np.isinf(z)))} is not finite (NaN means no depth)")
    std = np.broadcast_to(np.asarray(DEFAULT_Z_STD if z_std is None else z_std, dtype=np.float64), z.shape)
    bad = ~(np.isfinite(std) & (std > 0))
    if bad.any():
        raise ReadingsError(f"z_std of row {int(np.argmax(bad))} must be a finite number > 0 (m)")
    return Depth(z, np.ascontiguousarray(std))


def squared(v: np.ndarray) -> np.ndarray:
    """Squared length of each column of v (3, N)."""
    return np.einsum("in,in->n", v, v)


def relative_miss(e: np.ndarray, m: np.ndarray) -> np.ndarray:
    """|e - m| / |m| per column of (3, N) fields; inf where not finite."""
    miss = np.sqrt(squared(e - m) / squared(m))
    return np.where(np.isfinite(miss), miss, np.inf)


def depth_rows(depth: Depth | None, rows: np.ndarray) -> Depth | None:
    """The depths of some rows; None where none of them has one."""
    if depth is None:
        return None
    part = depth.rows(rows)
    return part if np.isfinite(part.z).any() else None
