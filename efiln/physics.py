"""The forward model: point sources to electric field, and its Jacobian.

One implementation for training, evaluation and the service. Everything is
float64; one compiled formula (`point_field`) serves every caller, from a
single point inside the solver's loop to a training grid of millions.

A point source of strength s in a medium with constant c gives

    E(p) = s (p - p_s) / (4 pi c |p - p_s|^3)

with s a charge q and c a permittivity eps (electrostatics, the paper's eq.
11-13), or s a current I and c a conductivity sigma (a current electrode in
seawater). The two share the formula, so the layout only records which one it
is and the code uses `strength / constant`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from efiln.jit import njit

EPSILON_0 = 8.854e-12  # F/m, the value of the paper's Table II


def vector3(values) -> tuple[float, float, float]:
    """Three floats from any sequence of three numbers (ValueError otherwise)."""
    x, y, z = map(float, values)
    return (x, y, z)


@dataclass(frozen=True)
class Domain:
    """Axis-aligned box the bundle is trained on and answers inside."""

    min: tuple[float, float, float] = (10.0, 10.0, 10.0)
    max: tuple[float, float, float] = (110.0, 110.0, 110.0)

    def faces(self, tolerance: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The box's lower and upper faces, float64 (3,), each moved out by `tolerance` (m)."""
        return np.asarray(self.min, dtype=np.float64) - tolerance, np.asarray(self.max, dtype=np.float64) + tolerance

    def contains(self, points: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        lo, hi = self.faces(tolerance)
        return np.all((points >= lo) & (points <= hi), axis=-1)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` points drawn uniformly inside the box."""
        return rng.uniform(self.min, self.max, size=(count, 3))

    def grid(self, step: float) -> np.ndarray:
        """Every point of a regular grid at `step` (0.5 m: 201^3 = 8.1 M points)."""
        axes = [np.arange(lo, hi + step / 2, step) for lo, hi in zip(self.min, self.max, strict=False)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def to_dict(self) -> dict:
        return {"min": list(self.min), "max": list(self.max)}

    @classmethod
    def from_dict(cls, data: dict) -> Domain:
        return cls(vector3(data["min"]), vector3(data["max"]))


@dataclass(frozen=True)
class Electrode:
    position: tuple[float, float, float]
    strength: float  # charge in C (electrostatic) or current in A (conductive)


@dataclass(frozen=True)
class Sensor:
    """What a field sensor's channels read of the field E: gain_i * E_i + offset_i, in its own frame.

    The layout's sensor is identity (unit gain, no offset) until a calibration
    (efiln calibrate) measures it; the solver corrects every reading by it
    before anything else, so the rest of the physics stays E itself."""

    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # V/m

    @property
    def identity(self) -> bool:
        return self.gain == (1.0, 1.0, 1.0) and self.offset == (0.0, 0.0, 0.0)

    def measure(self, fields: np.ndarray) -> np.ndarray:
        """What the sensor reads of fields (..., 3)."""
        return np.asarray(fields) * np.asarray(self.gain) + np.asarray(self.offset)

    def correct(self, readings: np.ndarray) -> np.ndarray:
        """The field behind readings (..., 3): measure's inverse."""
        return (np.asarray(readings) - np.asarray(self.offset)) / np.asarray(self.gain)

    def to_dict(self) -> dict:
        return {"gain": list(self.gain), "offset": list(self.offset)}


@dataclass(frozen=True)
class Tolerances:
    """How well a layout is known: one std each, the priors of a calibration (efiln calibrate)."""

    position: float = 1.0  # m, each coordinate of each electrode
    current: float = 0.1  # relative, each electrode's strength
    gain: float = 0.05  # relative, each sensor channel
    offset: float = 1e-6  # V/m, each sensor channel

    def to_dict(self) -> dict:
        return {"position": self.position, "current": self.current, "gain": self.gain, "offset": self.offset}


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


# medium kind -> (name of its constant, name of each electrode's strength)
MEDIA = {
    "electrostatic": ("permittivity", "charge"),
    "conductive": ("conductivity", "current"),
}


@dataclass(frozen=True)
class Layout:
    """Electrodes and the medium they sit in; the spec's `layout` object."""

    electrodes: tuple[Electrode, ...]
    medium: Literal["electrostatic", "conductive"] = "electrostatic"
    constant: float = EPSILON_0  # permittivity (F/m) or conductivity (S/m)
    sensor: Sensor = Sensor()  # the sensor's gains and offsets, as calibrated (identity: as planned)
    tolerances: Tolerances | None = None  # how well it is known, where the layout file states it

    # Built once (the solver evaluates the field several times a request) and
    # read-only, since every caller shares them.
    @cached_property
    def positions(self) -> np.ndarray:
        return _read_only(np.array([e.position for e in self.electrodes], dtype=np.float64))

    @cached_property
    def coefficients(self) -> np.ndarray:
        """s_i / (4 pi c): the factor in front of each source's r_hat / r^2."""
        strengths = np.array([e.strength for e in self.electrodes], dtype=np.float64)
        return _read_only(strengths / (4.0 * np.pi * self.constant))

    def to_dict(self) -> dict:
        constant_key, strength_key = MEDIA[self.medium]
        data: dict = {
            "medium": {"kind": self.medium, constant_key: self.constant},
            "electrodes": [{"position": list(e.position), strength_key: e.strength} for e in self.electrodes],
        }
        if not self.sensor.identity:
            data["sensor"] = self.sensor.to_dict()
        if self.tolerances is not None:
            data["tolerances"] = self.tolerances.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict) -> Layout:
        kind = data["medium"]["kind"]
        if kind not in MEDIA:
            raise ValueError(f"unknown medium kind {kind!r}; expected one of {sorted(MEDIA)}")
        constant_key, strength_key = MEDIA[kind]
        electrodes = tuple(Electrode(vector3(e["position"]), float(e[strength_key])) for e in data["electrodes"])
        sensor = data.get("sensor") or {}
        sensor = Sensor(vector3(sensor.get("gain", (1, 1, 1))), vector3(sensor.get("offset", (0, 0, 0))))
        if not all(np.isfinite(sensor.gain)) or min(map(abs, sensor.gain)) == 0 or not all(np.isfinite(sensor.offset)):
            raise ValueError(f"sensor gains must be finite and non-zero, offsets finite; got {sensor.to_dict()}")
        tolerances = None if data.get("tolerances") is None else Tolerances(**data["tolerances"])
        return cls(electrodes, kind, float(data["medium"][constant_key]), sensor, tolerances)


def paper_layout() -> Layout:
    """+1 C at (0,0,100) and -1 C at (0,0,0) in vacuum (the paper's Table II)."""
    return Layout(
        electrodes=(Electrode((0.0, 0.0, 100.0), 1.0), Electrode((0.0, 0.0, 0.0), -1.0)),
        medium="electrostatic",
        constant=EPSILON_0,
    )


def add_noise(fields: np.ndarray, level: float, rng: np.random.Generator, floor: float = 0.0) -> np.ndarray:
    """The paper's noise model: each component gets sigma = level * |E_i|.

    With a sensor's absolute noise floor (V/m), sigma_i = sqrt((level |E_i|)^2 + floor^2).
    """
    if floor > 0:
        relative = level * np.abs(fields)
        return fields + np.sqrt(relative * relative + floor * floor) * rng.standard_normal(fields.shape)
    if level == 0:
        return fields.copy()
    return fields + level * np.abs(fields) * rng.standard_normal(fields.shape)


# The formula is compiled (numba): the solver evaluates it at a handful of
# points a step, where numpy would spend its time dispatching operations on
# tiny arrays; compiled, a point costs nanoseconds and large grids need no
# temporaries. error_model="numpy": division by zero gives inf/NaN (a point
# on an electrode), as numpy does, rather than raising. Cached on disk
# (efiln.jit): a second process loads the machine code instead of compiling.
compiled = njit()


def loop_input(a) -> np.ndarray:
    """a as the compiled loops take their arrays (float64, C order,
    writeable), so one compilation serves every call: numba compiles anew
    for each layout and for read-only arrays."""
    if type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a  # as np.require would return it, without its cost (a share of a small request's time)
    return np.require(a, np.float64, ["C", "W"])


@compiled
def point_field(x, y, z, positions, coefficients):
    """E at one point and dE_i/dp_j there, summed over the sources.

    For one source dE/dp = k (I / r^3 - 3 d d^T / r^5): symmetric, because
    E is a gradient field. Returns ex, ey, ez and the Jacobian's six
    entries xx, yy, zz, xy, xz, yz.
    """
    ex = ey = ez = xx = yy = zz = xy = xz = yz = 0.0
    for s in range(positions.shape[0]):
        dx, dy, dz = x - positions[s, 0], y - positions[s, 1], z - positions[s, 2]
        r2 = dx * dx + dy * dy + dz * dz
        k_r3 = coefficients[s] / (r2 * np.sqrt(r2))
        ex += k_r3 * dx
        ey += k_r3 * dy
        ez += k_r3 * dz
        c = 3.0 * k_r3 / r2
        xx += k_r3 - c * dx * dx
        yy += k_r3 - c * dy * dy
        zz += k_r3 - c * dz * dz
        xy -= c * dx * dy
        xz -= c * dx * dz
        yz -= c * dy * dz
    return ex, ey, ez, xx, yy, zz, xy, xz, yz


@compiled
def store_field(e, jac, n, ex, ey, ez, xx, yy, zz, xy, xz, yz):
    """point_field's answer into column n of e (3, M) and, if it has columns, jac (3, 3, M)."""
    e[0, n], e[1, n], e[2, n] = ex, ey, ez
    if jac.shape[2] > 0:
        jac[0, 0, n], jac[1, 1, n], jac[2, 2, n] = xx, yy, zz
        jac[0, 1, n] = jac[1, 0, n] = xy
        jac[0, 2, n] = jac[2, 0, n] = xz
        jac[1, 2, n] = jac[2, 1, n] = yz


@compiled
def _field_columns(p, positions, coefficients, e, jac):
    for n in range(p.shape[1]):
        store_field(e, jac, n, *point_field(p[0, n], p[1, n], p[2, n], positions, coefficients))


def field_stacked(layout: Layout, p: np.ndarray, jacobian: bool = False):
    """The forward model on stacked coordinates p (3, ...), float64.

    Returns E (3, ...) and, with `jacobian`, dE_i/dp_j (3, 3, ...).
    Coordinates first is the layout the batched solver works in.
    """
    if np.ndim(p) == 0 or np.shape(p)[0] != 3:
        raise ValueError(f"positions must be stacked coordinates first, (3, ...); got shape {np.shape(p)}")
    shape = np.shape(p)[1:]
    columns = loop_input(np.reshape(p, (3, -1)))
    e = np.empty_like(columns)
    jac = np.empty((3, 3, columns.shape[1] if jacobian else 0))
    _field_columns(columns, layout.positions, layout.coefficients, e, jac)
    return e.reshape((3,) + shape), (jac.reshape((3, 3) + shape) if jacobian else None)


def field(layout: Layout, points: np.ndarray) -> np.ndarray:
    """E at each point: (N, 3) positions in m -> (N, 3) fields in V/m."""
    points = np.asarray(points, dtype=np.float64)
    return np.ascontiguousarray(np.moveaxis(field_stacked(layout, np.moveaxis(points, -1, 0))[0], 0, -1))


def field_and_jacobian(layout: Layout, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E and dE_i/dp_j at each point: (N, 3) and (N, 3, 3)."""
    points = np.asarray(points, dtype=np.float64)
    e, jac = field_stacked(layout, np.moveaxis(points, -1, 0), jacobian=True)
    return np.ascontiguousarray(np.moveaxis(e, 0, -1)), np.ascontiguousarray(np.moveaxis(jac, (0, 1), (-2, -1)))
