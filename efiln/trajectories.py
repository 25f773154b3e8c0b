"""Vehicle paths through the domain: the paper's Fig. 4 shapes, and a survey.

Each takes a domain and a parameter array t in [0, 1] and returns (N, 3)
positions, so the evaluation can sample them densely and the simulator can
fly them at a given speed.
"""

from __future__ import annotations

import numpy as np

from efiln.physics import Domain


def _frame(domain: Domain) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    return (lo + hi) / 2, hi - lo


def spiral(domain: Domain, t: np.ndarray, turns: float = 3.0) -> np.ndarray:
    """A helix around the domain's vertical centre line, bottom to top."""
    centre, size = _frame(domain)
    angle = 2 * np.pi * turns * t
    radius = 0.35 * min(size[0], size[1])
    z = domain.min[2] + size[2] * (0.05 + 0.9 * t)
    return np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), z], axis=-1)


def circle(domain: Domain, t: np.ndarray) -> np.ndarray:
    """A horizontal circle at three quarters of the domain's height."""
    centre, size = _frame(domain)
    angle = 2 * np.pi * t
    radius = 0.35 * min(size[0], size[1])
    z = np.full_like(t, domain.min[2] + 0.75 * size[2])
    return np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), z], axis=-1)


def lawnmower(domain: Domain, t: np.ndarray, lanes: int = 6) -> np.ndarray:
    """A survey: back-and-forth lanes in x, stepping in y, at mid depth."""
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    margin = 0.1 * (hi - lo)
    lo, hi = lo + margin, hi - margin
    lane = np.minimum((t * lanes).astype(int), lanes - 1)
    along = t * lanes - lane
    along = np.where(lane % 2 == 0, along, 1 - along)
    x = lo[0] + (hi[0] - lo[0]) * along
    y = lo[1] + (hi[1] - lo[1]) * (lane + 0.5) / lanes
    z = np.full_like(t, (lo[2] + hi[2]) / 2 + 0.2 * (hi[2] - lo[2]))
    return np.stack([x, y, z], axis=-1)


TRAJECTORIES = {"spiral": spiral, "circle": circle, "lawnmower": lawnmower}


def fly(path, domain: Domain, speed: float, rate: float, samples: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """Times (s from 0) and positions of a vehicle flying `path` at `speed` m/s,
    read at `rate` Hz: the path is sampled densely and walked by arc length."""
    dense = path(domain, np.linspace(0.0, 1.0, samples))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    times = np.arange(0.0, arc[-1] / speed, 1.0 / rate)
    at = times * speed
    positions = np.stack([np.interp(at, arc, dense[:, a]) for a in range(3)], axis=-1)
    return times, positions
