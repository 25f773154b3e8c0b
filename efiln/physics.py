"""The forward model: point sources to electric field, and its Jacobian.

One implementation for training, evaluation and the service. Everything is
float64 and vectorized over points; the only Python loop is over electrodes
(a handful), never over points.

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

EPSILON_0 = 8.854e-12  # F/m, the value of the paper's Table II


@dataclass(frozen=True)
class Domain:
    """Axis-aligned box the bundle is trained on and answers inside."""

    min: tuple[float, float, float] = (10.0, 10.0, 10.0)
    max: tuple[float, float, float] = (110.0, 110.0, 110.0)

    def contains(self, points: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        lo = np.asarray(self.min) - tolerance
        hi = np.asarray(self.max) + tolerance
        return np.all((points >= lo) & (points <= hi), axis=-1)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` points drawn uniformly inside the box."""
        return rng.uniform(self.min, self.max, size=(count, 3))

    def grid(self, step: float) -> np.ndarray:
        """Every point of a regular grid at `step` (0.5 m: 201^3 = 8.1 M points)."""
        axes = [np.arange(lo, hi + step / 2, step) for lo, hi in zip(self.min, self.max)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def to_dict(self) -> dict:
        return {"min": list(self.min), "max": list(self.max)}

    @classmethod
    def from_dict(cls, data: dict) -> "Domain":
        return cls(tuple(map(float, data["min"])), tuple(map(float, data["max"])))


@dataclass(frozen=True)
class Electrode:
    position: tuple[float, float, float]
    strength: float  # charge in C (electrostatic) or current in A (conductive)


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
        return {
            "medium": {"kind": self.medium, constant_key: self.constant},
            "electrodes": [
                {"position": list(e.position), strength_key: e.strength} for e in self.electrodes
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Layout":
        kind = data["medium"]["kind"]
        if kind not in MEDIA:
            raise ValueError(f"unknown medium kind {kind!r}; expected one of {sorted(MEDIA)}")
        constant_key, strength_key = MEDIA[kind]
        electrodes = tuple(
            Electrode(tuple(map(float, e["position"])), float(e[strength_key]))
            for e in data["electrodes"]
        )
        return cls(electrodes, kind, float(data["medium"][constant_key]))


def paper_layout() -> Layout:
    """+1 C at (0,0,100) and -1 C at (0,0,0) in vacuum (the paper's Table II)."""
    return Layout(
        electrodes=(Electrode((0.0, 0.0, 100.0), 1.0), Electrode((0.0, 0.0, 0.0), -1.0)),
        medium="electrostatic",
        constant=EPSILON_0,
    )


def add_noise(fields: np.ndarray, level: float, rng: np.random.Generator) -> np.ndarray:
    """The paper's noise model: each component gets sigma = level * |E_i|."""
    if level == 0:
        return fields.copy()
    return fields + level * np.abs(fields) * rng.standard_normal(fields.shape)


def field_stacked(layout: Layout, p: np.ndarray, jacobian: bool = False):
    """The forward model on stacked coordinates p (3, ...), float64.

    Returns E (3, ...) and, with `jacobian`, dE_i/dp_j (3, 3, ...), symmetric
    because E is a gradient field: for one source dE/dp = k (I / r^3 -
    3 d d^T / r^5). Electrodes are a leading axis, not a Python loop, so the
    cost in numpy calls does not grow with them; keeping coordinates first
    makes every operation contiguous, which is what the batched solver needs.
    """
    extra = (1,) * (p.ndim - 1)
    d = p[None] - layout.positions.reshape((-1, 3) + extra)  # (E, 3, ...)
    r2 = np.einsum("ei...,ei...->e...", d, d)
    k_r3 = layout.coefficients.reshape((-1,) + extra) / (r2 * np.sqrt(r2))
    e = np.einsum("e...,ei...->i...", k_r3, d)
    if not jacobian:
        return e, None
    jac = -np.einsum("e...,ei...,ej...->ij...", 3.0 * k_r3 / r2, d, d)
    diagonal = k_r3.sum(axis=0)
    for i in range(3):
        jac[i, i] += diagonal
    return e, jac


def field(layout: Layout, points: np.ndarray) -> np.ndarray:
    """E at each point: (N, 3) positions in m -> (N, 3) fields in V/m."""
    points = np.asarray(points, dtype=np.float64)
    return np.moveaxis(field_stacked(layout, np.moveaxis(points, -1, 0))[0], 0, -1)


def field_and_jacobian(layout: Layout, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E and dE_i/dp_j at each point: (N, 3) and (N, 3, 3)."""
    points = np.asarray(points, dtype=np.float64)
    e, jac = field_stacked(layout, np.moveaxis(points, -1, 0), jacobian=True)
    return np.moveaxis(e, 0, -1), np.moveaxis(jac, (0, 1), (-2, -1))
