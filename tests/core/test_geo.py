"""The site's georeference against geodesy computed here by hand (WGS84 to ECEF,
the ENU rotation, closed forms at the equator, the flat-earth radii), and the
round trip local -> geo -> local over every preset's domain."""

import math

import numpy as np
import pytest

from efiln import layouts
from efiln.geo import Site, SiteError

A = 6378137.0  # WGS84 semi-major axis, m
F = 1 / 298.257223563
E2 = F * (2 - F)

SITES = [
    Site(0.0, 0.0, 0.0, 0.0),
    Site(59.91, 10.75, 35.0, 37.5),
    Site(-33.86, 151.21, 1200.0, 90.0),
    Site(78.22, 15.65, 5.0, 200.0),
    Site(-45.0, 179.9999, 60.0, 359.0),  # the local frame straddles the antimeridian
    Site(21.3, -157.9, 4000.0, 123.4),
]


def ecef(lat_deg, lon_deg, alt):
    """Geodetic -> ECEF on WGS84, the textbook formula."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + alt) * np.cos(lat) * np.cos(lon),
            (n + alt) * np.cos(lat) * np.sin(lon),
            (n * (1 - E2) + alt) * np.sin(lat),
        ],
        axis=-1,
    )


def local_to_ecef(site: Site, local: np.ndarray) -> np.ndarray:
    """A local point in ECEF: the site's heading turns x, y into east, north; the ENU axes in ECEF."""
    h = math.radians(site.heading_deg)
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    east, north = x * math.sin(h) - y * math.cos(h), x * math.cos(h) + y * math.sin(h)
    lat, lon = math.radians(site.lat), math.radians(site.lon)
    e_axis = np.array([-math.sin(lon), math.cos(lon), 0.0])
    n_axis = np.array([-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)])
    u_axis = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)])
    origin = ecef(site.lat, site.lon, -site.depth)
    return origin + east[:, None] * e_axis + north[:, None] * n_axis + z[:, None] * u_axis


def domain_points(name: str, per_axis: int = 9) -> np.ndarray:
    _, domain, _ = layouts.load(name)
    axes = [np.linspace(a, b, per_axis) for a, b in zip(domain.min, domain.max, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


@pytest.mark.parametrize("site", SITES, ids=str)
def test_geodetic_positions_lie_where_the_hand_computed_ecef_says(site):
    local = np.concatenate([domain_points(name) for name in sorted(layouts.PRESETS)])
    geo = site.to_geodetic(local)
    got = ecef(geo[:, 0], geo[:, 1], -geo[:, 2])
    assert np.abs(got - local_to_ecef(site, local)).max() < 1e-6  # m


@pytest.mark.parametrize("site", SITES, ids=str)
@pytest.mark.parametrize("preset", sorted(layouts.PRESETS))
def test_round_trip_within_a_millimetre_over_the_domain(site, preset):
    local = domain_points(preset, 11)
    back = site.to_local(site.to_geodetic(local))
    assert np.abs(back - local).max() < 1e-3
    assert np.abs(back - local).max() < 1e-6  # in fact far better


def test_the_origin_is_the_site():
    site = Site(59.91, 10.75, 35.0, 37.5)
    lat, lon, depth = site.to_geodetic(np.zeros(3))
    assert abs(lat - 59.91) < 1e-12 and abs(lon - 10.75) < 1e-12 and abs(depth - 35.0) < 1e-8


def test_closed_forms_on_the_equator():
    # x east (heading 90), 1 km along the tangent plane at (0, 0): ECEF (a, 1000, 0)
    lat, lon, depth = Site(0.0, 0.0, 0.0, 90.0).to_geodetic(np.array([1000.0, 0.0, 0.0]))
    assert abs(lat) < 1e-12
    assert lon == pytest.approx(math.degrees(math.atan2(1000.0, A)), abs=1e-12)
    assert -depth == pytest.approx(math.hypot(A, 1000.0) - A, abs=1e-6)  # the tangent plane rises off the ellipsoid
    # one degree of longitude on the equator is a * pi / 180 = 111319.49 m of arc
    assert A * math.pi / 180 == pytest.approx(111319.4908, abs=1e-4)


@pytest.mark.parametrize("heading", [0.0, 30.0, 90.0, 180.0, 270.0, 333.0])
def test_small_offsets_follow_the_flat_earth_radii(heading):
    site = Site(45.0, 7.0, 10.0, heading)
    lat0 = math.radians(site.lat)
    w = math.sqrt(1 - E2 * math.sin(lat0) ** 2)
    alt = -site.depth
    meridian, normal = A * (1 - E2) / w**3 + alt, A / w + alt  # radii of curvature at the origin's height
    h = math.radians(heading)
    for x, y, z in [(5.0, 0.0, 0.0), (0.0, 5.0, 0.0), (3.0, -4.0, 2.0)]:
        east, north = x * math.sin(h) - y * math.cos(h), x * math.cos(h) + y * math.sin(h)
        lat, lon, depth = site.to_geodetic(np.array([x, y, z]))
        assert lat - site.lat == pytest.approx(math.degrees(north / meridian), abs=1e-10)
        assert lon - site.lon == pytest.approx(math.degrees(east / (normal * math.cos(lat0))), abs=1e-10)
        assert depth == pytest.approx(site.depth - z, abs=1e-5)


def test_the_axes_are_right_handed_with_x_along_the_heading():
    north = Site(10.0, 20.0, 0.0, 0.0)  # x north, y west
    lat, lon, _ = north.to_geodetic(np.array([[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])).T
    assert lat[0] > 10 and lon[0] == pytest.approx(20, abs=1e-12)
    assert lon[1] < 20 and lat[1] == pytest.approx(10, abs=1e-6)
    east = Site(10.0, 20.0, 0.0, 90.0)  # x east, y north: ENU
    lat, lon, _ = east.to_geodetic(np.array([[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])).T
    assert lon[0] > 20 and lat[1] > 10


def test_z_of_depth_is_up_from_the_origin():
    site = Site(10.0, 20.0, 50.0, 0.0)
    np.testing.assert_array_equal(site.z_of_depth(np.array([50.0, 0.0, 100.0])), [0.0, 50.0, -50.0])


def test_bad_sites_are_refused():
    with pytest.raises(SiteError):
        Site(95.0, 0.0, 0.0)
    with pytest.raises(SiteError):
        Site.parse("1,2")
    with pytest.raises(SiteError):
        Site(1.0, float("nan"), 0.0)
    with pytest.raises(SiteError):
        Site.from_dict({"lat": 1, "lon": 2})
    assert Site.parse(" 59.9, 10.7 ,20", 45) == Site(59.9, 10.7, 20.0, 45.0)
    assert Site.from_dict(Site(1.0, 2.0, 3.0, 4.0).to_dict()) == Site(1.0, 2.0, 3.0, 4.0)
