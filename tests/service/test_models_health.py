import pytest
from openapi_spec_validator import validate

pytestmark = pytest.mark.anyio


async def test_health_ready_and_metrics(client):
    assert (await client.get("/healthz")).json() == {"status": "ok"}
    ready = await client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    await client.post("/v1/localize", json={"fields": [[1e5, 2e5, -3e6]]})
    text = (await client.get("/metrics")).text
    assert 'efiln_requests_total{method="POST",model="efiln@2",route="/v1/localize",status="200"}' in text
    assert 'efiln_rows_total{model="efiln@2",route="/v1/localize"}' in text
    assert "efiln_request_seconds_bucket" in text


async def test_not_ready_without_the_default_model(make_client):
    client = await make_client(default_model="absent")
    r = await client.get("/readyz")
    assert r.status_code == 503 and "not ready" in r.json()["status"]
    assert (await client.get("/healthz")).status_code == 200


async def test_model_listing(client):
    listing = (await client.get("/v1/models")).json()["models"]
    assert sorted((m["name"], m["version"], m["default"]) for m in listing) == [
        ("efiln", "1", False),
        ("efiln", "2", True),
    ]
    info = listing[0]
    for key in ("created", "layout", "domain", "training", "metrics", "sha256"):
        assert key in info
    assert info["domain"] == {"min": [10.0, 10.0, 10.0], "max": [110.0, 110.0, 110.0]}
    assert info["layout"]["medium"] == {"kind": "electrostatic", "permittivity": 8.854e-12}
    versions = (await client.get("/v1/models/efiln")).json()
    assert versions["default"] == "2" and [v["version"] for v in versions["versions"]] == ["2", "1"]
    one = (await client.get("/v1/models/efiln/versions/1")).json()
    assert one["version"] == "1" and one["default"] is False
    assert (await client.get("/v1/models/nope")).status_code == 404
    assert (await client.get("/v1/models/efiln/versions/7")).status_code == 404
    assert (await client.get("/no/such/route")).json() == {"detail": "Not Found"}


async def test_openapi_document_validates_and_describes_the_batch_bodies(client):
    doc = (await client.get("/openapi.json")).json()
    validate(doc)
    body = doc["paths"]["/v1/localize"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert set(body["properties"]) == {
        *("fields", "model", "refine", "noise"),
        *("noise_floor", "z", "z_std", "depth", "depth_std"),
        *("attitude", "attitude_q", "attitude_std", "source_scale"),
    }
    ok = doc["paths"]["/v1/localize"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert ok == {"$ref": "#/components/schemas/LocalizeResponse"}
    assert {"400", "404", "413", "422"} <= set(doc["paths"]["/v1/localize"]["post"]["responses"])
