"""Vehicle paths through the domain: the paper's Fig. 4 shapes, surveys and a straight run.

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


def _polyline(corners: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at share t of the way along the polyline through corners (K, 3), by arc length."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(corners, axis=0), axis=1))])
    at = np.clip(t, 0.0, 1.0) * arc[-1]
    return np.stack([np.interp(at, arc, corners[:, a]) for a in range(3)], axis=-1)


def survey(
    domain: Domain, t: np.ndarray, leg: float = 60.0, spacing: float = 12.0, lanes: int = 6, z: float = 40.0
) -> np.ndarray:
    """A lawnmower with 90-degree turns: `lanes` legs of `leg` m in x, joined by `spacing` m steps
    in y, centred on the domain's vertical centre line, at height z."""
    centre, _ = _frame(domain)
    x0, x1 = centre[0] - leg / 2, centre[0] + leg / 2
    y = centre[1] + spacing * (np.arange(lanes) - (lanes - 1) / 2)
    corners = [[x1, yi, z] if i % 2 else [x0, yi, z] for i, yi in enumerate(y)]
    ends = [[x0, yi, z] if i % 2 else [x1, yi, z] for i, yi in enumerate(y)]
    return _polyline(np.array([p for pair in zip(corners, ends, strict=True) for p in pair]), t)


def straight(domain: Domain, t: np.ndarray, z0: float | None = None, z1: float | None = None) -> np.ndarray:
    """A straight run in x across the domain (5 % margins), at its centre in y, climbing from
    height z0 to z1 (default: level at mid-height). The paper's midplane between its electrodes
    is z = 50: z0=25, z1=75 crosses it; z0=z1=50 runs in it, where the azimuth is unobservable."""
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    centre, size = _frame(domain)
    start = centre[2] if z0 is None else z0
    end = start if z1 is None else z1
    return _polyline(
        np.array([[lo[0] + 0.05 * size[0], centre[1], start], [hi[0] - 0.05 * size[0], centre[1], end]]), t
    )


TRAJECTORIES = {"spiral": spiral, "circle": circle, "lawnmower": lawnmower, "survey": survey, "straight": straight}


def fly(path, domain: Domain, speed: float, rate: float, samples: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """Times (s from 0) and positions of a vehicle flying `path` at `speed` m/s,
    read at `rate` Hz: the path is sampled densely and walked by arc length."""
    dense = path(domain, np.linspace(0.0, 1.0, samples))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    times = np.arange(0.0, arc[-1] / speed, 1.0 / rate)
    at = times * speed
    positions = np.stack([np.interp(at, arc, dense[:, a]) for a in range(3)], axis=-1)
    return times, positions
