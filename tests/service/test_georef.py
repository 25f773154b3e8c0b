"""Site, validity, depth aiding and the noise floor through the HTTP API."""

import json

import numpy as np
import orjson
import pytest

from efiln import physics
from efiln.geo import Site
from efiln.solver import valid

TRUTH = np.array([[40.0, 30.0, 70.0], [20.0, 50.0, 30.0], [80.0, 10.0, 50.0]])
FIELDS = physics.field(physics.paper_layout(), TRUTH).tolist()
SITE = Site(59.91, 10.75, 35.0, 37.5)
pytestmark = pytest.mark.anyio


async def test_without_a_site_the_answer_is_the_old_one_plus_valid(client):
    answer = await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.05})
    body = answer.json()
    assert list(body) == ["model", "positions", "residual", "std", "in_domain", "flags", "valid", "posterior_path"]
    expected = valid(np.array(body["in_domain"]), [tuple(f) for f in body["flags"]], np.array(body["std"]))
    assert body["valid"] == expected.tolist()
    old = {k: v for k, v in body.items() if k not in ("valid", "posterior_path")}
    added = b',"valid":' + orjson.dumps(body["valid"]) + b',"posterior_path":' + orjson.dumps(body["posterior_path"])
    assert answer.content == orjson.dumps(old)[:-1] + added + b"}"
    info = (await client.get("/v1/models/efiln/versions/2")).json()
    assert "site" not in info


async def test_a_site_gives_geo_everywhere(make_client, tmp_path):
    client = await make_client(site_origin="59.91,10.75,35", site_heading_deg=37.5)
    body = (await client.post("/v1/localize", json={"fields": FIELDS})).json()
    np.testing.assert_allclose(body["geo"], SITE.to_geodetic(np.array(body["positions"])), rtol=0, atol=1e-12)
    info = (await client.get("/v1/models/efiln/versions/2")).json()
    assert info["site"] == {"lat": 59.91, "lon": 10.75, "depth": 35.0, "heading_deg": 37.5}
    readings = [{"t": 100.0 + i, "field": FIELDS[0]} for i in range(3)]
    ingested = (await client.post("/v1/targets/a/fixes", json={"readings": readings})).json()
    latest = (await client.get("/v1/targets/a/latest")).json()
    for fix in [*ingested["fixes"], *ingested["filtered"], latest]:
        lat, lon, depth = SITE.to_geodetic(np.array(fix["position"]))
        assert fix["geo"] == pytest.approx({"lat": lat, "lon": lon, "depth": depth}, abs=1e-12)
        assert fix["valid"] is True
    track = (await client.get("/v1/targets/a/track")).json()["fixes"]
    assert all("geo" in f and "valid" in f for f in track)
    # per model from a site file
    site_file = tmp_path / "sites.json"
    site_file.write_text(json.dumps({"efiln": {"lat": -10.0, "lon": 20.0, "depth": 5.0}}))
    other = await make_client(site_origin="59.91,10.75,35", site_file=site_file)
    info = (await other.get("/v1/models/efiln/versions/2")).json()
    assert info["site"] == {"lat": -10.0, "lon": 20.0, "depth": 5.0, "heading_deg": 0.0}


async def test_valid_follows_the_max_std_setting(make_client):
    client = await make_client(valid_max_std=1e-6)
    body = (await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.05})).json()
    assert body["valid"] == [False] * 3


async def test_depth_aiding_and_noise_floor(make_client):
    client = await make_client(site_origin="59.91,10.75,100")
    z = TRUTH[:, 2].tolist()
    by_z = (await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.05, "z": z, "z_std": 0.05})).json()
    depth = (100.0 - TRUTH[:, 2]).tolist()
    by_depth = (
        await client.post(
            "/v1/localize", json={"fields": FIELDS, "noise": 0.05, "depth": depth, "depth_std": [0.05] * 3}
        )
    ).json()
    assert by_z["positions"] == by_depth["positions"]
    free = (await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.05})).json()
    assert all(a[2] <= b[2] for a, b in zip(by_z["std"], free["std"], strict=True))  # z pinned by depth
    partial = await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.05, "z": [z[0], None, None]})
    assert partial.status_code == 200
    floored = await client.post("/v1/localize", json={"fields": FIELDS, "noise": 0.01, "noise_floor": 1e-3})
    assert floored.status_code == 200
    readings = [{"t": 1.0, "field": FIELDS[0], "z": z[0]}, {"t": 2.0, "field": FIELDS[0], "depth": depth[0]}]
    ingested = await client.post("/v1/targets/d/fixes", json={"readings": readings, "noise_floor": 1e-4})
    assert ingested.status_code == 201


@pytest.mark.parametrize(
    "extra",
    [
        {"depth": [1.0, 2.0, 3.0]},  # no site
        {"z": [1.0]},
        {"z": [1.0, 2.0, "x"]},
        {"z_std": 0.1},
        {"z": [1.0, 2.0, 3.0], "z_std": 0},
        {"z": [1.0, 2.0, 3.0], "depth": [1.0, 2.0, 3.0]},
        {"noise_floor": -1},
    ],
)
async def test_bad_aiding_is_a_422(client, extra):
    answer = await client.post("/v1/localize", json={"fields": FIELDS, **extra})
    assert answer.status_code == 422, answer.text


async def test_ingest_depth_needs_a_site(client):
    readings = [{"t": 1.0, "field": FIELDS[0], "depth": 30.0}]
    answer = await client.post("/v1/targets/d/fixes", json={"readings": readings})
    assert answer.status_code == 422 and "site" in answer.json()["detail"]
