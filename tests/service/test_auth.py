import pytest

from efiln import physics

pytestmark = pytest.mark.anyio
BODY = {"readings": [{"t": 1.0, "field": physics.field(physics.paper_layout(), [[30.0, 40.0, 70.0]]).tolist()[0]}]}


async def test_without_keys_nothing_needs_one(client):
    assert (await client.post("/v1/targets/a/fixes", json=BODY)).status_code == 201


async def test_ingest_needs_a_valid_key_reads_stay_open(make_client):
    client = await make_client(api_keys="k-one,k-two")
    missing = await client.post("/v1/targets/a/fixes", json=BODY)
    assert missing.status_code == 401 and "required" in missing.json()["detail"]
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = await client.post("/v1/targets/a/fixes", json=BODY, headers={"X-API-Key": "k-three"})
    assert wrong.status_code == 401 and "k-three" not in wrong.text
    assert (await client.get("/v1/targets")).status_code == 200  # rows are unchanged: nothing stored
    assert (await client.get("/v1/targets")).json() == {"targets": []}
    assert (
        await client.post("/v1/targets/a/fixes", json=BODY, headers={"Authorization": "Bearer k-two"})
    ).status_code == 201
    assert (await client.post("/v1/targets/b/fixes", json=BODY, headers={"X-API-Key": "k-one"})).status_code == 201
    assert (await client.get("/v1/targets/a/latest")).status_code == 200


async def test_protected_reads(make_client):
    client = await make_client(api_keys="k-one", protect_reads=True)
    assert (await client.get("/v1/targets")).status_code == 401
    assert (await client.get("/v1/targets", headers={"X-API-Key": "k-one"})).status_code == 200
    fields = [BODY["readings"][0]["field"]]
    assert (
        await client.post("/v1/localize", json={"fields": fields})
    ).status_code == 200  # localization is not a target read
