"""A site's georeference: the local frame of a layout placed on the Earth (WGS84).

The local frame is the one the electrode layout is given in. A site says
where its origin is, as latitude, longitude (degrees) and depth (metres below
the surface), and the bearing of its x axis, clockwise from true north; y is
90 degrees counter-clockwise from x and z points up, so the frame is
right-handed (heading 90: x east, y north, z up, plain ENU).

Geodetic positions are [lat, lon, depth] with depth = -altitude above the
WGS84 ellipsoid (the surface, here, is the ellipsoid). The conversions are
pymap3d's ENU <-> geodetic, after a rotation about z by the heading; they are
exact to well under a millimetre over any layout's domain (tests/core/test_geo.py).
Needs pymap3d (the `serve` extra).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d


class SiteError(ValueError):
    """A site that cannot be: latitude beyond the poles, a non-finite number."""


@dataclass(frozen=True, slots=True)
class Site:
    lat: float  # degrees, WGS84
    lon: float  # degrees, WGS84
    depth: float  # m below the surface of the local origin
    heading_deg: float = 0.0  # bearing of the local x axis, degrees clockwise from true north

    def __post_init__(self) -> None:
        values = (self.lat, self.lon, self.depth, self.heading_deg)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise SiteError(f"a site needs finite numbers, got {values}")
        if not -90 < self.lat < 90:
            raise SiteError(f"site latitude {self.lat} is not between -90 and 90 (poles excluded)")

    @classmethod
    def parse(cls, origin: str, heading_deg: float = 0.0) -> Site:
        """A site from "lat,lon,depth" (the setting EFILN_SITE_ORIGIN's shape)."""
        parts = [p.strip() for p in origin.split(",")]
        try:
            lat, lon, depth = map(float, parts)
        except ValueError:
            raise SiteError(
                f"a site origin is 'lat,lon,depth' (degrees, degrees, m below the surface): {origin!r}"
            ) from None
        return cls(lat, lon, depth, float(heading_deg))

    @classmethod
    def from_dict(cls, value: dict[str, Any]) -> Site:
        """{"lat", "lon", "depth", "heading_deg"} (heading optional, 0 by default)."""
        keys = {"lat", "lon", "depth"}
        if not isinstance(value, dict) or not keys <= set(value) <= keys | {"heading_deg"}:
            raise SiteError(f'a site is {{"lat", "lon", "depth"[, "heading_deg"]}}, got {value!r}')
        if not all(type(v) in (int, float) for v in value.values()):
            raise SiteError(f"a site's values are numbers, got {value!r}")
        return cls(float(value["lat"]), float(value["lon"]), float(value["depth"]), float(value.get("heading_deg", 0)))

    def to_dict(self) -> dict[str, float]:
        return {"lat": self.lat, "lon": self.lon, "depth": self.depth, "heading_deg": self.heading_deg}

    def _axes(self) -> tuple[float, float]:
        h = math.radians(self.heading_deg)
        return math.sin(h), math.cos(h)

    def to_geodetic(self, local: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) local [x, y, z] in m -> [lat, lon, depth] (degrees, degrees, m below the surface)."""
        p = np.asarray(local, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        s, c = self._axes()
        east, north = x * s - y * c, x * c + y * s
        lat, lon, alt = pymap3d.enu2geodetic(east, north, z, self.lat, self.lon, -self.depth, deg=True)
        return np.stack(np.broadcast_arrays(lat, lon, -np.asarray(alt)), axis=-1).astype(np.float64)

    def to_local(self, geodetic: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) [lat, lon, depth] -> local [x, y, z] in m."""
        g = np.asarray(geodetic, dtype=np.float64)
        east, north, up = pymap3d.geodetic2enu(
            g[..., 0], g[..., 1], -g[..., 2], self.lat, self.lon, -self.depth, deg=True
        )
        s, c = self._axes()
        east, north = np.asarray(east), np.asarray(north)
        return np.stack(np.broadcast_arrays(east * s + north * c, -east * c + north * s, up), axis=-1).astype(
            np.float64
        )

    def z_of_depth(self, depth: np.ndarray) -> np.ndarray:
        """Local z of a depth below the surface, at the origin's vertical (the curvature over a
        layout's few hundred metres moves z by millimetres: horizontal offset^2 / 2R)."""
        return self.depth - np.asarray(depth, dtype=np.float64)
