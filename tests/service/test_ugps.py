"""The Water Linked Underwater GPS API facade (/ugps/{target}/api, docs/ugps.md), through a client of this
test's own written from Water Linked's public API document (demo.waterlinked.com/swagger): the paths, the
media types, the fields each answer must carry, -1 for "no data". Against a real server for the flow (a
vehicle's fixes and its PUTs), in process for the settings' variants."""

import math
import time

import httpx
import numpy as np
import pymap3d
import pytest

from efiln import physics
from efiln.geo import Site
from efiln.service import ugps
from tests.service.conftest import running_service

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("ugps")

SITE = Site(59.91, 10.75, 35.0, 30.0)  # origin 35 m below the surface, x at a bearing of 30 degrees
KEY = "vehicle-key"
MAX_AGE_S = 2.0
LAYOUT = physics.paper_layout()

# What the public API document requires of each answer, and its media type.
ACOUSTIC = {"position_valid", "std", "x", "y", "z", "receiver_distance", "receiver_nsd", "receiver_rssi"}
SATELLITE = {"cog", "fix_quality", "hdop", "lat", "lon", "numsats", "orientation", "sog"}
ABOUT = {"chipid", "hardware_revision", "product_id", "product_name", "variant", "version", "version_short"}
MEDIA = {
    "/api/v1/about": "application/vnd.waterlinked.about+json",
    "/api/v1/config/generic": "application/vnd.waterlinked.configuration+json",
    "/api/v1/position/acoustic/filtered": "application/vnd.waterlinked.accoustic.position+json",
    "/api/v1/position/acoustic/raw": "application/vnd.waterlinked.accoustic.position+json",
    "/api/v1/position/global": "application/vnd.wl.satellite.position+json",
    "/api/v1/position/master": "application/vnd.wl.satellite.position+json",
    "/api/v1/external/depth": "application/vnd.waterlinked.operation_response+json",
    "/api/v1/external/orientation": "application/vnd.waterlinked.operation_response+json",
}


class UgpsClient:
    """An Underwater GPS API client: GETs and PUTs under a base URL, each answer checked against the spec."""

    def __init__(self, http: httpx.Client, base: str):
        self.http, self.base = http, base

    def get(self, path: str, required: set[str] = frozenset()) -> dict:
        r = self.http.get(self.base + path, timeout=5)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == MEDIA[path]
        assert required <= set(r.json()), required - set(r.json())
        return r.json()

    def put(self, path: str, body: dict) -> dict:
        r = self.http.put(self.base + path, json=body, timeout=5)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == MEDIA[path] and r.json()["success"] is True
        return r.json()

    def acoustic(self, kind: str = "filtered") -> dict:
        return self.get(f"/api/v1/position/acoustic/{kind}", ACOUSTIC)

    def position(self) -> dict:
        return self.get("/api/v1/position/global", SATELLITE)


@pytest.fixture(scope="module")
def server(models_dir, tmp_path_factory):
    env = {
        "EFILN_UGPS_TARGETS": "rov-1,rov-2",
        "EFILN_UGPS_MAX_AGE_S": str(MAX_AGE_S),
        "EFILN_SITE_ORIGIN": f"{SITE.lat},{SITE.lon},{SITE.depth}",
        "EFILN_SITE_HEADING_DEG": str(SITE.heading_deg),
        "EFILN_API_KEYS": KEY,
    }
    with running_service(models_dir, tmp_path_factory.mktemp("ugps"), **env) as (url, _):
        with httpx.Client() as http:
            yield url, http


def dive(http: httpx.Client, url: str, target: str, n: int = 12) -> list[dict]:
    """A vehicle's readings along a line at 4 Hz, the last one now; the filtered fixes ingest answers."""
    now = time.time()
    points = np.array([[40.0 + 0.3 * i, 30.0 - 0.2 * i, 70.0] for i in range(n)])
    readings = [
        {"t": now - 0.25 * (n - 1 - i), "field": f} for i, f in enumerate(physics.field(LAYOUT, points).tolist())
    ]
    r = http.post(
        f"{url}/v1/targets/{target}/fixes", json={"readings": readings, "noise": 0.05}, headers={"X-API-Key": KEY}
    )
    assert r.status_code == 201, r.text
    return r.json()["filtered"]


def aiding(http: httpx.Client, url: str, target: str) -> list[dict]:
    r = http.get(f"{url}/v1/targets/{target}/aiding")
    assert r.status_code == 200, r.text
    return r.json()["samples"]


def test_before_any_fix_every_position_says_no_data(server):
    url, http = server
    client = UgpsClient(http, f"{url}/ugps/rov-2")
    for kind in ("filtered", "raw"):
        assert client.acoustic(kind) | {"receiver_valid": []} == {
            "position_valid": False, "std": -1.0, "x": 0.0, "y": 0.0, "z": 0.0, "receiver_distance": [],
            "receiver_nsd": [], "receiver_rssi": [], "receiver_valid": [],
        }  # fmt: skip
    position = client.position()
    assert (position["lat"], position["lon"]) == (SITE.lat, SITE.lon)  # the topside's own position
    assert position["fix_quality"] == 0
    assert [position[k] for k in ("orientation", "cog", "sog", "hdop", "numsats")] == [-1] * 5


def test_the_extensions_startup_reads_answer(server):
    url, http = server
    client = UgpsClient(http, f"{url}/ugps/rov-1")
    about = client.get("/api/v1/about", ABOUT)
    slash = http.get(f"{url}/ugps/rov-1/api/v1/about/")  # the extension's spelling, no redirect
    assert slash.status_code == 200 and slash.json() == about
    config = client.get("/api/v1/config/generic", {"gps", "compass"})
    assert config == {
        "gps": "static", "compass": "static", "static_lat": SITE.lat, "static_lon": SITE.lon,
        "static_orientation": SITE.heading_deg,
    }  # fmt: skip
    master = client.get("/api/v1/position/master", SATELLITE)
    assert (master["lat"], master["lon"], master["orientation"]) == (SITE.lat, SITE.lon, SITE.heading_deg)
    versions = http.get(f"{url}/ugps/rov-1/api/")
    assert versions.json() == {"versions": ["v1"]}
    assert versions.headers["content-type"] == "application/vnd.wupdater.apiversion"


def test_a_target_not_listed_is_a_404(server):
    url, http = server
    for method, path in [("GET", "position/global"), ("GET", "about/"), ("PUT", "external/depth")]:
        r = http.request(method, f"{url}/ugps/auv-9/api/v1/{path}", json={"depth": 1.0, "temp": 10.0})
        assert r.status_code == 404 and "EFILN_UGPS_TARGETS" in r.json()["detail"], path
    assert aiding(http, url, "auv-9") == []


def test_the_puts_need_no_key_and_reach_the_aiding_while_other_writes_keep_theirs(server):
    url, http = server
    client = UgpsClient(http, f"{url}/ugps/rov-1")
    before = time.time()
    client.put("/api/v1/external/depth", {"depth": 12.5, "temp": 9.0})
    client.put("/api/v1/external/orientation", {"orientation": 250})
    samples = aiding(http, url, "rov-1")
    depth = next(s for s in samples if s["z"] is not None)
    attitude = next(s for s in samples if s["attitude"] is not None)
    assert depth["z"] == pytest.approx(SITE.depth - 12.5, abs=1e-12) and depth["attitude"] is None
    roll, pitch, yaw = attitude["attitude"]
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-9) and yaw % 360 == pytest.approx(250.0, abs=1e-9)
    assert attitude["attitude_std"][:2] == [10.0, 10.0] and attitude["z"] is None
    assert before <= depth["t"] <= attitude["t"] <= time.time()  # stamped on arrival, the track's clock
    assert client.position()["orientation"] == pytest.approx(250.0, abs=1e-9)  # shown back
    shown = http.get(f"{url}/ugps/rov-1/api/v1/external/orientation")
    assert shown.json()["orientation"] == pytest.approx(250.0, abs=1e-9)
    # every other write still needs its key
    sample = {"samples": [{"t": time.time(), "z": -1.0}]}
    assert http.post(f"{url}/v1/targets/rov-1/aiding", json=sample).status_code == 401
    readings = {
        "readings": [{"t": time.time(), "field": physics.field(LAYOUT, np.array([[40.0, 30.0, 70.0]]))[0].tolist()}]
    }
    assert http.post(f"{url}/v1/targets/rov-1/fixes", json=readings).status_code == 401
    assert http.post(f"{url}/v1/targets/rov-1/aiding", json=sample, headers={"X-API-Key": KEY}).status_code == 201


@pytest.mark.parametrize(
    "path, body",
    [
        ("depth", {"depth": -0.5, "temp": 10.0}),
        ("depth", {"depth": 501.0, "temp": 10.0}),
        ("depth", {"depth": "3", "temp": 10.0}),
        ("depth", {"depth": True, "temp": 10.0}),
        ("depth", {"depth": 3.0}),
        ("depth", {"depth": 3.0, "temp": 10.0, "extra": 1}),
        ("depth", b'{"depth": NaN, "temp": 10.0}'),  # what the extension sends when the autopilot has no depth
        ("depth", b"[1, 2"),
        ("orientation", {"orientation": 360.0}),
        ("orientation", {"orientation": -0.5}),
        ("orientation", {"orientation": None}),
        ("orientation", b'{"orientation": NaN}'),
    ],
)
def test_bad_input_is_a_422_and_changes_nothing(server, path, body):
    url, http = server
    before = aiding(http, url, "rov-2")
    target = f"{url}/ugps/rov-2/api/v1/external/{path}"
    r = http.put(target, content=body) if isinstance(body, bytes) else http.put(target, json=body)
    assert r.status_code == 422 and r.json()["detail"], r.text
    assert aiding(http, url, "rov-2") == before


@pytest.mark.parametrize("path", ["depth", "orientation"])
def test_a_body_that_is_not_json_is_a_documented_400_and_changes_nothing(server, path):
    """Bytes that are not UTF-8 (found by the fuzzer's stateful phase on the orientation PUT, whose
    document listed no 400)."""
    url, http = server
    before = aiding(http, url, "rov-2")
    body, json_type = b"r\xff4\xe0(\xce\xbd\xfd;", {"Content-Type": "application/json"}
    r = http.put(f"{url}/ugps/rov-2/api/v1/external/{path}", content=body, headers=json_type)
    assert r.status_code == 400 and r.json()["detail"], r.text
    assert aiding(http, url, "rov-2") == before
    documented = http.get(f"{url}/openapi.json").json()["paths"][f"/ugps/{{target_id}}/api/v1/external/{path}"]
    assert "400" in documented["put"]["responses"]


def test_a_current_fix_is_answered_in_the_acoustic_and_global_frames_then_goes_stale(server):
    url, http = server
    client = UgpsClient(http, f"{url}/ugps/rov-1")
    filtered = dive(http, url, "rov-1")[-1]
    assert filtered["valid"] is True
    acoustic, position = client.acoustic(), client.position()
    x, y, z = filtered["position"]
    assert acoustic["position_valid"] is True
    assert (acoustic["x"], acoustic["y"]) == (x, -y)  # forward along the site heading, y to starboard
    assert acoustic["z"] == pytest.approx(filtered["geo"]["depth"], abs=1e-3)  # depth below the surface
    assert acoustic["std"] == pytest.approx(math.hypot(*filtered["std"][:2]), rel=1e-12)
    assert abs(position["lat"] - filtered["geo"]["lat"]) <= 1e-7
    assert abs(position["lon"] - filtered["geo"]["lon"]) <= 1e-7
    assert position["fix_quality"] == 1 and (position["hdop"], position["numsats"]) == (-1, -1)
    # cog and sog from the filter's velocity, found here through the site's own geodesy
    ahead = SITE.to_geodetic(np.add(filtered["position"], filtered["velocity"]))
    east, north, _ = pymap3d.geodetic2enu(*ahead[:2], 0.0, filtered["geo"]["lat"], filtered["geo"]["lon"], 0.0)
    assert position["cog"] == pytest.approx(math.degrees(math.atan2(east, north)) % 360, abs=1e-3)
    assert position["sog"] == pytest.approx(3.6 * math.hypot(*filtered["velocity"][:2]), rel=1e-6)
    raw = client.acoustic("raw")
    latest_raw = http.get(f"{url}/v1/targets/rov-1/latest?kind=raw").json()
    assert (raw["x"], raw["y"]) == (latest_raw["position"][0], -latest_raw["position"][1])

    time.sleep(MAX_AGE_S + 0.5)  # the vehicle goes silent
    stale, position = client.acoustic(), client.position()
    assert stale["position_valid"] is False and (stale["x"], stale["y"]) == (x, -y)  # the last fix, not current
    assert position["fix_quality"] == 0 and (position["cog"], position["sog"]) == (-1, -1)
    assert position["orientation"] == -1  # the heading PUT is no longer current either
    assert (position["lat"], position["lon"]) == (filtered["geo"]["lat"], filtered["geo"]["lon"])


@pytest.mark.anyio
async def test_off_by_default_every_path_is_a_404(make_client):
    client = await make_client()
    for method, path in [("GET", "about"), ("GET", "position/global"), ("PUT", "external/orientation")]:
        r = await client.request(method, f"/ugps/rov-1/api/v1/{path}", json={"orientation": 10.0})
        assert r.status_code == 404 and "EFILN_UGPS_TARGETS is empty" in r.json()["detail"]
    assert (await client.get("/v1/targets/rov-1/aiding")).json()["samples"] == []
    document = (await client.get("/openapi.json")).json()["paths"]  # each answer under the vendor's media type
    for path, media in MEDIA.items():
        method = "put" if "external" in path else "get"
        content = document[f"/ugps/{{target_id}}{path}"][method]["responses"]["200"]["content"]
        assert list(content) == [media] and "$ref" in content[media]["schema"], path
        errors = document[f"/ugps/{{target_id}}{path}"][method]["responses"]["404"]["content"]
        assert list(errors) == ["application/json"], path


@pytest.mark.anyio
async def test_without_a_site_the_acoustic_frame_answers_and_the_earth_is_a_409(make_client):
    client = await make_client(ugps_targets=["rov-1"])
    readings = [{"t": time.time(), "field": physics.field(LAYOUT, np.array([[40.0, 30.0, 70.0]]))[0].tolist()}]
    fix = (await client.post("/v1/targets/rov-1/fixes", json={"readings": readings, "noise": 0.05})).json()["filtered"][
        0
    ]
    acoustic = (await client.get("/ugps/rov-1/api/v1/position/acoustic/filtered")).json()
    x, y, z = fix["position"]
    assert (acoustic["x"], acoustic["y"], acoustic["z"]) == (x, -y, -z)  # heading 0, origin at the surface
    for path in ("position/global", "position/master"):
        r = await client.get(f"/ugps/rov-1/api/v1/{path}")
        assert r.status_code == 409 and "EFILN_SITE_ORIGIN" in r.json()["detail"]
    r = await client.put("/ugps/rov-1/api/v1/external/depth", json={"depth": 3.0, "temp": 10.0})
    assert r.status_code == 409
    config = (await client.get("/ugps/rov-1/api/v1/config/generic")).json()
    assert config["static_lat"] is None and config["gps"] == "static"
    assert (await client.get("/v1/targets/rov-1/aiding")).json()["samples"] == []


@pytest.mark.anyio
async def test_the_puts_and_the_fix_round_trip_on_either_store(make_client, store_url):
    site = f"{SITE.lat},{SITE.lon},{SITE.depth}"
    client = await make_client(database_url=store_url, ugps_targets=["rov-1"], site_origin=site, api_keys=[KEY])
    base = "/ugps/rov-1/api/v1"
    assert (await client.put(f"{base}/external/orientation", json={"orientation": 0})).status_code == 200
    assert (await client.put(f"{base}/external/depth", json={"depth": 0, "temp": -10})).status_code == 200
    readings = [{"t": time.time(), "field": physics.field(LAYOUT, np.array([[40.0, 30.0, 70.0]]))[0].tolist()}]
    r = await client.post("/v1/targets/rov-1/fixes", json={"readings": readings}, headers={"X-API-Key": KEY})
    assert r.status_code == 201, r.text
    latest = (await client.get("/v1/targets/rov-1/latest")).json()
    position = (await client.get(f"{base}/position/global")).json()
    assert (position["lat"], position["lon"]) == (latest["geo"]["lat"], latest["geo"]["lon"])
    assert position["orientation"] == 0.0  # north, as reported
    samples = (await client.get("/v1/targets/rov-1/aiding")).json()["samples"]
    assert sorted(s["z"] for s in samples if s["z"] is not None) == [SITE.depth]  # at the surface


def test_course_and_bearings():
    assert ugps.course(None, 30.0) == (-1, -1)
    assert ugps.course([0.0, 0.0, 1.0], 0.0)[0] == -1  # straight down: no course over ground
    cog, sog = ugps.course([1.0, 0.0, 0.0], 90.0)  # along x, x pointing east
    assert cog == pytest.approx(90.0) and sog == pytest.approx(3.6)
    assert ugps.course([0.0, 1.0, 0.0], 0.0)[0] == pytest.approx(270.0)  # y is 90 degrees left of x: west
    assert ugps.bearing(-1e-17) == 0.0 and ugps.bearing(-90.0) == 270.0
    assert ugps.heading_samples(1.0, -1.0, 10.0) is None
    stored = ugps.heading_samples(5.0, 90.0, 10.0).rows()
    assert ugps.orientation(stored, 6.0, 2.0) == pytest.approx(90.0) and ugps.orientation(stored, 8.0, 2.0) == -1
