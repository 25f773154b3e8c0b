"""The track as files (GPX, KML, GeoJSON, CSV, MCAP), each read back by an outside reader."""

import csv
import io
import json
import pathlib
import subprocess
import sys
import xml.etree.ElementTree as ET

import fastkml
import geojson
import gpxpy
import httpx
import jsonschema
import numpy as np
import pytest
from fastkml import KML as KmlDocument
from lxml import etree
from mcap.reader import make_reader

from efiln import physics, trajectories
from efiln.clients.export import export
from efiln.geo import Site
from efiln.service import exports, mcap_export

pytestmark = pytest.mark.anyio
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()
SITE = {"site_origin": "59.91,10.75,35", "site_heading_deg": 37.5}
T0 = 1_765_600_000.0
ROOT = pathlib.Path(__file__).resolve().parents[2]
DEG, MM = 1e-7, 1e-3  # the round trip's tolerances
KML = {"kml": "http://www.opengis.net/kml/2.2", "gx": "http://www.google.com/kml/ext/2.2"}


async def flown(client, target="auv-1", n=40, headers=None):
    """A target ingested along a spiral (10 Hz, 5 % noise)."""
    times, truth = trajectories.fly(trajectories.spiral, DOMAIN, 1.5, 10.0)
    fields = physics.add_noise(physics.field(LAYOUT, truth[:n]), 0.05, np.random.default_rng(0))
    readings = [{"t": T0 + float(t), "field": f} for t, f in zip(times[:n], fields.tolist(), strict=True)]
    r = await client.post(f"/v1/targets/{target}/fixes", json={"readings": readings, "noise": 0.05}, headers=headers)
    assert r.status_code == 201


async def track(client, target="auv-1", **query):
    r = await client.get(f"/v1/targets/{target}/track", params={"limit": 10_000, **query})
    assert r.status_code == 200
    return r.json()["fixes"]


async def exported(client, fmt, target="auv-1", **query):
    r = await client.get(f"/v1/targets/{target}/track.{fmt}", params=query)
    assert r.status_code == 200, r.text
    kind = query.get("kind", "filtered")
    assert r.headers["content-disposition"] == f'attachment; filename="{target}-{kind}.{fmt}"'
    return r


@pytest.fixture
async def sited(make_client, monkeypatch):
    monkeypatch.setattr(exports, "PAGE", 7)  # several pages, and a short last one
    client = await make_client(**SITE)
    await flown(client)
    return client


async def test_gpx_is_gpx_11_with_time_and_elevation(sited):
    r = await exported(sited, "gpx")
    assert r.headers["content-type"].startswith("application/gpx+xml")
    parsed = gpxpy.parse(r.text)
    assert parsed.version == "1.1"
    points = [p for segment in parsed.tracks[0].segments for p in segment.points]
    fixes = await track(sited)
    assert len(points) == len(fixes) == 40
    for point, fix in zip(points, fixes, strict=True):
        assert point.latitude == pytest.approx(fix["geo"]["lat"], abs=DEG)
        assert point.longitude == pytest.approx(fix["geo"]["lon"], abs=DEG)
        assert point.elevation == pytest.approx(-fix["geo"]["depth"], abs=MM)
        assert point.time.timestamp() == pytest.approx(fix["t"], abs=1e-6)


async def test_kml_is_one_multitrack_at_absolute_altitude(sited):
    r = await exported(sited, "kml")
    assert r.headers["content-type"].startswith("application/vnd.google-earth.kml+xml")
    root = ET.fromstring(r.content)
    tracks = root.findall(".//kml:Placemark/gx:MultiTrack/gx:Track", KML)
    assert len(tracks) == 6  # 40 fixes in pages of 7
    assert {t.find("kml:altitudeMode", KML).text for t in tracks} == {"absolute"}
    whens = [w.text for t in tracks for w in t.findall("kml:when", KML)]
    coords = [[float(v) for v in c.text.split()] for t in tracks for c in t.findall("gx:coord", KML)]
    fixes = await track(sited)
    assert len(whens) == len(coords) == len(fixes)
    for (lon, lat, alt), fix in zip(coords, fixes, strict=True):
        assert (lat, lon) == pytest.approx((fix["geo"]["lat"], fix["geo"]["lon"]), abs=DEG)
        assert alt == pytest.approx(-fix["geo"]["depth"], abs=MM)
    assert whens[0] == exports.utc_text(fixes[0]["t"])


async def test_kml_is_valid_against_the_kml_22_schema_and_reads_back_in_fastkml(sited):
    r = await exported(sited, "kml")
    schema = pathlib.Path(fastkml.__file__).parent / "schema" / "kml22gx.xsd"  # OGC KML 2.2 with Google's gx
    validator = etree.XMLSchema(etree.parse(str(schema)))
    assert validator.validate(etree.fromstring(r.content)), validator.error_log.last_error
    placemark = KmlDocument.from_string(r.content, strict=True).features[0].features[0]
    items = [item for t in placemark.kml_geometry.tracks for item in t.track_items]
    fixes = await track(sited)
    assert len(items) == len(fixes) == 40
    for item, fix in zip(items, fixes, strict=True):
        lon, lat, alt = item.coord.coords[0]
        assert (lat, lon) == pytest.approx((fix["geo"]["lat"], fix["geo"]["lon"]), abs=DEG)
        assert alt == pytest.approx(-fix["geo"]["depth"], abs=MM)
        assert item.when.dt.timestamp() == pytest.approx(fix["t"], abs=1e-6)


async def test_geojson_is_a_valid_feature_collection_of_points(sited):
    r = await exported(sited, "geojson", kind="raw")
    assert r.headers["content-type"].startswith("application/geo+json")
    assert geojson.loads(r.text).is_valid
    collection = json.loads(r.text)  # the numbers as written: geojson's reader rounds to 6 decimals (0.1 m)
    assert collection["type"] == "FeatureCollection"
    fixes = await track(sited, kind="raw")
    assert len(collection["features"]) == len(fixes)
    for feature, fix in zip(collection["features"], fixes, strict=True):
        lon, lat, alt = feature["geometry"]["coordinates"]
        assert (lat, lon) == pytest.approx((fix["geo"]["lat"], fix["geo"]["lon"]), abs=DEG)
        assert alt == pytest.approx(-fix["geo"]["depth"], abs=MM)
        props = feature["properties"]
        assert [props["x"], props["y"], props["z"]] == pytest.approx(fix["position"], abs=MM)
        assert (props["t"], props["valid"], props["flags"], props["std"]) == (
            fix["t"],
            fix["valid"],
            fix["flags"],
            fix["std"],
        )


async def test_csv_names_its_units_and_carries_every_fix(sited):
    r = await exported(sited, "csv")
    assert r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert list(rows[0])[:9] == ["seq", "t_s", "time_utc", "x_m", "y_m", "z_m", "std_x_m", "std_y_m", "std_z_m"]
    fixes = await track(sited)
    assert len(rows) == len(fixes)
    for row, fix in zip(rows, fixes, strict=True):
        assert float(row["t_s"]) == fix["t"] and int(row["seq"]) == fix["seq"]
        assert [float(row[k]) for k in ("x_m", "y_m", "z_m")] == pytest.approx(fix["position"], abs=MM)
        assert [float(row[k]) for k in ("vx_m_s", "vy_m_s", "vz_m_s")] == pytest.approx(fix["velocity"], abs=MM)
        assert (float(row["lat_deg"]), float(row["lon_deg"])) == pytest.approx(
            (fix["geo"]["lat"], fix["geo"]["lon"]), abs=DEG
        )
        assert float(row["depth_m"]) == pytest.approx(fix["geo"]["depth"], abs=MM)
        assert row["valid"] == str(fix["valid"]) and row["flags"] == ";".join(fix["flags"])


def read_mcap(content: bytes):
    reader = make_reader(io.BytesIO(content))
    by_topic: dict[str, list] = {}
    for schema, channel, message in reader.iter_messages():
        by_topic.setdefault(channel.topic, []).append((schema, channel, message))
    return reader.get_summary(), by_topic


async def test_mcap_has_location_fixes_in_enu_and_the_local_fix(sited):
    r = await exported(sited, "mcap")
    assert r.headers["content-type"] == "application/octet-stream"
    summary, by_topic = read_mcap(r.content)
    assert set(by_topic) == {"/efiln/auv-1/fix", "/efiln/auv-1/local"}
    assert {s.name for s in summary.schemas.values()} == {"foxglove.LocationFix", "efiln.Fix"}
    fixes = await track(sited)
    located, local = by_topic["/efiln/auv-1/fix"], by_topic["/efiln/auv-1/local"]
    assert len(located) == len(local) == len(fixes)
    rotation = mcap_export.enu_rotation(Site(59.91, 10.75, 35.0, 37.5))
    for (schema, channel, message), (_, local_channel, local_message), fix in zip(located, local, fixes, strict=True):
        assert schema.name == "foxglove.LocationFix" and schema.encoding == "jsonschema"
        assert channel.message_encoding == local_channel.message_encoding == "json"
        location = json.loads(message.data)
        jsonschema.validate(location, json.loads(schema.data))  # the schema the file carries, Foxglove's
        assert (location["latitude"], location["longitude"]) == pytest.approx(
            (fix["geo"]["lat"], fix["geo"]["lon"]), abs=DEG
        )
        assert location["altitude"] == pytest.approx(-fix["geo"]["depth"], abs=MM)
        assert location["position_covariance_type"] == 3  # KNOWN: the fix has its cov
        enu = np.array(location["position_covariance"]).reshape(3, 3)
        np.testing.assert_allclose(rotation.T @ enu @ rotation, fix["cov"], rtol=1e-9, atol=1e-12)
        assert message.log_time == round(fix["t"] * 1e9)
        stamp = location["timestamp"]
        assert stamp["sec"] + stamp["nsec"] / 1e9 == pytest.approx(fix["t"], abs=1e-6)
        assert json.loads(local_message.data) == fix  # the fix as /track answers it


def test_the_enu_rotation_is_the_sites_own():
    site = Site(59.91, 10.75, 35.0, 37.5)
    local = np.array([3.0, -4.0, 2.0])
    rotation = mcap_export.enu_rotation(site)
    east, north, up = rotation @ local
    back = site.to_local(site.to_geodetic(local))
    np.testing.assert_allclose(back, local, atol=1e-6)
    import pymap3d

    lat, lon, depth = site.to_geodetic(local)
    np.testing.assert_allclose(
        pymap3d.geodetic2enu(lat, lon, -depth, site.lat, site.lon, -site.depth), [east, north, up], atol=1e-6
    )
    # without a cov: the diagonal of diag(std^2) rotated, DIAGONAL_KNOWN
    covariance, kind = mcap_export.enu_covariance({"std": [1.0, 2.0, 3.0], "cov": None}, site)
    full = rotation @ np.diag([1.0, 4.0, 9.0]) @ rotation.T
    assert kind == 2 and covariance == pytest.approx(np.diag(np.diag(full)).ravel().tolist())


@pytest.mark.parametrize("fmt", ["gpx", "kml", "geojson"])
async def test_without_a_site_the_geographic_formats_are_409_naming_the_setting(client, fmt):
    await flown(client)
    r = await client.get(f"/v1/targets/auv-1/track.{fmt}")
    assert r.status_code == 409 and "EFILN_SITE_ORIGIN" in r.json()["detail"]


async def test_without_a_site_csv_and_mcap_carry_the_local_position(client):
    await flown(client)
    fixes = await track(client)
    rows = list(csv.DictReader(io.StringIO((await exported(client, "csv")).text)))
    assert "lat_deg" not in rows[0] and len(rows) == len(fixes)
    assert [float(rows[-1][k]) for k in ("x_m", "y_m", "z_m")] == pytest.approx(fixes[-1]["position"], abs=MM)
    summary, by_topic = read_mcap((await exported(client, "mcap")).content)
    assert set(by_topic) == {"/efiln/auv-1/local"} and len(by_topic["/efiln/auv-1/local"]) == len(fixes)


@pytest.mark.parametrize("fmt", ["gpx", "csv", "mcap"])
async def test_an_unknown_target_is_404_and_a_bad_format_422(sited, fmt):
    r = await sited.get(f"/v1/targets/nobody/track.{fmt}")
    assert r.status_code == 404 and "nobody" in r.json()["detail"]
    r = await sited.get("/v1/targets/auv-1/track.shp")
    assert r.status_code == 422 and "detail" in r.json()


async def test_from_to_and_kind_select_as_on_the_track(sited):
    start, end = T0 + 0.95, T0 + 2.55
    for kind in ("raw", "filtered", "smoothed"):
        fixes = await track(sited, kind=kind, **{"from": start, "to": end})
        assert 0 < len(fixes) < 40
        r = await exported(sited, "csv", kind=kind, **{"from": start, "to": end})
        rows = list(csv.DictReader(io.StringIO(r.text)))
        assert [float(row["t_s"]) for row in rows] == [f["t"] for f in fixes]
        assert [float(row["x_m"]) for row in rows] == pytest.approx([f["position"][0] for f in fixes], abs=MM)


async def test_exports_take_the_read_key_as_the_track(make_client):
    client = await make_client(api_keys="k1", protect_reads=True, **SITE)
    await flown(client, headers={"X-API-Key": "k1"})
    r = await client.get("/v1/targets/auv-1/track.gpx")
    assert r.status_code == 401
    r = await client.get("/v1/targets/auv-1/track.gpx", headers={"Authorization": "Bearer k1"})
    assert r.status_code == 200


def written(fmt: str, *options: str) -> dict:
    """One writer over a 100,000-fix track in a process of its own (tests/service/export_memory.py)."""
    command = [sys.executable, "-m", "tests.service.export_memory", fmt, *options]
    run = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout)


# How far each writer's peak may rise, about twice what it takes (a page of fixes as dicts and as text,
# MCAP's chunk besides), and under the rise of one that kept its output (docs/benchmarks.md, The test suite).
BOUND = {"gpx": 9_000_000, "kml": 9_000_000, "geojson": 26_000_000, "csv": 11_000_000, "mcap": 14_000_000}


@pytest.mark.skipif(not pathlib.Path("/proc/self/clear_refs").exists(), reason="peak memory is read from Linux's /proc")
@pytest.mark.parametrize("fmt", ["gpx", "kml", "geojson", "csv", "mcap"])
def test_a_100000_fix_track_is_written_in_bounded_memory(fmt):
    """The writers take the pages lazily and hand each page's bytes on: the process's peak memory rises by
    about a page's, not by the track's."""
    result = written(fmt)
    assert result["pulled"] == 100 and result["ahead"] <= 1  # a page read, a chunk out: never a page more ahead
    assert result["size"] > 5_000_000  # MCAP's zstd makes its file the smallest
    rise, size = result["rise"] / 1e6, result["size"] / 1e6
    assert result["rise"] < BOUND[fmt], f"{fmt}: peak rose {rise:.1f} MB for {size:.0f} MB written"


@pytest.mark.skipif(not pathlib.Path("/proc/self/clear_refs").exists(), reason="peak memory is read from Linux's /proc")
def test_the_memory_bound_catches_a_writer_that_keeps_its_pages():
    """The measure itself: the same writer, with every page it is handed kept, rises past the bound."""
    assert written("kml", "--hold")["rise"] > 3 * max(BOUND.values())


async def test_efiln_export_streams_the_answer_to_a_file(sited, tmp_path):
    answer = await exported(sited, "gpx", kind="raw", **{"from": T0})
    seen = []

    def serve(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path == "/v1/targets/auv-1/track.gpx":
            return httpx.Response(200, content=answer.content)
        return httpx.Response(409, json={"detail": "gpx needs positions on the Earth: set EFILN_SITE_ORIGIN"})

    path = export("auv-1", "gpx", kind="raw", start=T0, out=str(tmp_path / "dive.gpx"), api_key="k",
                  transport=httpx.MockTransport(serve))  # fmt: skip
    assert path.read_bytes() == answer.content and len(gpxpy.parse(path.read_text()).tracks[0].segments[0].points)
    assert seen[0].url.params["kind"] == "raw" and float(seen[0].url.params["from"]) == T0
    assert seen[0].headers["x-api-key"] == "k"
    with pytest.raises(ValueError, match="409 .*EFILN_SITE_ORIGIN"):
        export("other", "kml", out=str(tmp_path / "no.kml"), transport=httpx.MockTransport(serve))
    assert not list(tmp_path.glob("no.kml*"))
