"""The contract's details: the model object form, 405 Allow, schema-level refusals, the fast-path
settings, the one Fix record, and no HTTP error inside a store transaction."""

import dataclasses

import numpy as np
import pytest

from efiln import physics
from efiln.service import schemas, tracks
from efiln.service.fixes import Fix
from efiln.service.settings import Settings
from efiln.tracking import DEFAULT_GATE

pytestmark = pytest.mark.anyio
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()


def fields(n, seed=0):
    return physics.field(LAYOUT, DOMAIN.sample(n, np.random.default_rng(seed))).tolist()


async def test_the_model_of_an_answer_may_be_posted_as_it_is(client):
    forward = (await client.post("/v1/forward", json={"positions": [[10.0, 5.0, 50.0]], "model": "efiln@1"})).json()
    assert forward["model"] == {"name": "efiln", "version": "1"}
    r = await client.post("/v1/localize", json={"fields": forward["fields"], "model": forward["model"]})
    assert r.status_code == 200 and r.json()["model"] == forward["model"]
    by_string = await client.post("/v1/localize", json={"fields": forward["fields"], "model": "efiln@1"})
    assert by_string.content == r.content
    named = await client.post("/v1/localize", json={"fields": forward["fields"], "model": {"name": "efiln"}})
    assert named.status_code == 200 and named.json()["model"]["version"] == "2"  # that name's default


@pytest.mark.parametrize(
    "model, status",
    [({"name": "efiln", "version": "9"}, 404), ({"name": "efiln", "extra": 1}, 422), ({"version": "1"}, 422), (3, 422)],
)
async def test_a_bad_model_object_is_refused_clearly(client, model, status):
    r = await client.post("/v1/localize", json={"fields": fields(1), "model": model})
    assert r.status_code == status and "detail" in r.json()


async def test_a_405_names_exactly_the_methods_of_the_path(client):
    r = await client.options("/v1/models/reload")  # its own path, POST only: not a name under /v1/models/{name}
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    r = await client.delete("/v1/models/efiln")
    assert r.status_code == 405 and r.headers["allow"] == "GET"
    r = await client.delete("/v1/localize")
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    r = await client.post("/v1/models/efiln/default")
    assert r.status_code == 405 and r.headers["allow"] == "PUT"
    document = (await client.get("/openapi.json")).json()
    for path, operations in document["paths"].items():  # every path's Allow is the document's own methods
        concrete = path.replace("{name}", "efiln").replace("{version}", "1").replace("{target_id}", "t")
        r = await client.request("PATCH", concrete)
        assert r.status_code == 405 and r.headers["allow"] == ", ".join(sorted(m.upper() for m in operations)), path


async def test_v2_input_name_and_datatype_are_enums_in_the_schema(client):
    document = (await client.get("/openapi.json")).json()
    body = document["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]["content"]["application/json"]
    inputs = body["schema"]["properties"]["inputs"]
    (tensor,) = inputs["prefixItems"]  # fields first, then optionally the others
    by_name = {t["properties"]["name"]["const"]: t for t in inputs["items"]["anyOf"]}
    assert set(by_name) == {"fields", "z", "ATTITUDE", "ATTITUDE_Q", "ATTITUDE_STD", "SOURCE_SCALE"}
    assert tensor["properties"]["name"]["const"] == "fields"
    depth = by_name["z"]
    assert [by_name[n]["properties"]["shape"]["prefixItems"][1] for n in ("ATTITUDE", "ATTITUDE_Q")] == [
        {"const": 3},
        {"const": 4},
    ]
    assert depth["properties"]["shape"]["maxItems"] == 1
    assert tensor["properties"]["datatype"]["enum"] == ["FP32", "FP64"]
    shape = tensor["properties"]["shape"]
    assert shape["minItems"] == shape["maxItems"] == 2 and shape["prefixItems"][1] == {"const": 3}
    # what the schema leaves out, the service refuses
    for tensor_fields in ({"name": "x"}, {"datatype": "INT8"}, {"shape": [1, 4]}):
        tensor = {"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": fields(1)[0]} | tensor_fields
        r = await client.post("/v2/models/efiln/infer", json={"inputs": [tensor]})
        assert r.status_code == 400 and "error" in r.json()


async def test_batches_are_bounded_by_max_rows_in_the_schema(make_client):
    client = await make_client(max_rows=7)
    document = (await client.get("/openapi.json")).json()
    for path, key in (
        ("/v1/localize", "fields"),
        ("/v1/forward", "positions"),
        ("/v1/targets/{target_id}/fixes", "readings"),
    ):
        schema = document["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
        assert schema["properties"][key]["maxItems"] == 7, path
    r = await client.post("/v1/localize", json={"fields": fields(8)})
    assert r.status_code == 413


def test_the_fast_path_seams_are_settings_with_todays_defaults(monkeypatch):
    settings = Settings()
    assert (settings.inline_rows, settings.inline_bytes) == (64, 4096)
    assert settings.batch_window_ms == 0 and settings.track.gate == DEFAULT_GATE
    monkeypatch.setenv("EFILN_INLINE_ROWS", "0")
    monkeypatch.setenv("EFILN_INLINE_BYTES", "10")
    settings = Settings()
    assert (settings.inline_rows, settings.inline_bytes) == (0, 10)


@pytest.mark.parametrize(
    "overrides",
    [
        {"inline_rows": 0},
        {"inline_bytes": 0},
        {"inline_rows": 100_000, "inline_bytes": 10_000_000},
        {"batch_window_ms": 1.0},
    ],
)
async def test_the_fast_path_settings_change_no_answer(make_client, client, overrides):
    other = await make_client(**overrides)
    for n in (1, 100):
        payload = {"fields": fields(n, seed=n), "noise": 0.05}
        assert (await other.post("/v1/localize", json=payload)).content == (
            await client.post("/v1/localize", json=payload)
        ).content
        v2 = {"inputs": [{"name": "fields", "datatype": "FP64", "shape": [n, 3], "data": payload["fields"]}]}
        assert (await other.post("/v2/models/efiln/infer", json=v2)).content == (
            await client.post("/v2/models/efiln/infer", json=v2)
        ).content
    bad = await other.post("/v1/localize", json={"fields": [[0, 0, 0]]})
    assert bad.status_code == 422 and "zero field" in bad.json()["detail"]
    # ingest (a PlainRoute too), each client into a target of its own of the one store
    readings = {"readings": [{"t": 1.0 + i, "field": f} for i, f in enumerate(fields(20, seed=5))], "noise": 0.05}
    ingested = [
        (await c.post(f"/v1/targets/{name}/fixes", json=readings)).json() for c, name in ((client, "a"), (other, "b"))
    ]
    assert [answer.pop("target_id") for answer in ingested] == ["a", "b"]
    assert ingested[0] == ingested[1] and len(ingested[0]["filtered"]) == 20


async def test_inline_thresholds_decide_where_a_request_is_solved(make_client, monkeypatch):
    from efiln.service.batcher import Batcher

    batched = []
    original = Batcher.localize

    async def spy(self, localizer, rows, *args):
        batched.append(len(rows))
        return await original(self, localizer, rows, *args)

    monkeypatch.setattr(Batcher, "localize", spy)
    client = await make_client(inline_rows=2)
    assert (await client.post("/v1/localize", json={"fields": fields(2)})).status_code == 200
    assert (await client.post("/v1/localize", json={"fields": fields(3)})).status_code == 200
    assert batched == [2]
    client = await make_client(inline_bytes=0)  # every body decoded and solved whole in a worker thread
    assert (
        await client.post(
            "/v2/models/efiln/infer",
            json={"inputs": [{"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": fields(1)[0]}]},
        )
    ).status_code == 200
    assert batched == [2]


def test_the_openapi_fix_describes_the_one_fix_record():
    from efiln.service.fixes import ANSWERED, UNANSWERED

    assert set(UNANSWERED) == {"kind", "reading", "state", "stated"}  # what the store keeps and no answer shows
    record = {f.name for f in dataclasses.fields(Fix)} - set(UNANSWERED)
    assert record | set(ANSWERED) == set(schemas.Fix.model_fields)


async def test_ingest_refused_changes_nothing_and_never_reaches_the_store(make_client, store_url, monkeypatch):
    from efiln.service.store import Store

    client = await make_client(database_url=store_url)
    good = {"readings": [{"t": 1.0, "field": fields(1)[0]}]}
    assert (await client.post("/v1/targets/v1/fixes", json=good)).status_code == 201
    before = (await client.get("/v1/targets/v1/track", params={"kind": "raw"})).json()

    commits = []  # a plan refused is refused before any write: the store sees nothing of it
    original = Store.commit

    async def watching(self, batch, expected, **options):
        commits.append(batch)
        return await original(self, batch, expected, **options)

    def unanswerable(*args):
        raise tracks.Unanswerable(0, "answer")

    monkeypatch.setattr(Store, "commit", watching)
    monkeypatch.setattr(tracks, "plan", unanswerable)
    later = {"readings": [{"t": 2.0, "field": fields(1, seed=3)[0]}]}
    r = await client.post("/v1/targets/v1/fixes", json=later)
    assert r.status_code == 422 and "'readings' item 0" in r.json()["detail"]
    assert not commits
    monkeypatch.undo()

    for bad in (
        {"readings": [{"t": 3.0, "field": fields(1)[0]}], "model": "nope"},
        {"readings": [{"t": 3.0, "field": fields(1)[0]}], "model": {"name": "efiln", "version": "9"}},
        {"readings": [{"t": 3.0, "field": [0, 0, 0]}]},
    ):
        r = await client.post("/v1/targets/v1/fixes", json=bad)
        assert r.status_code in (404, 422) and "detail" in r.json()
    assert (await client.get("/v1/targets/v1/track", params={"kind": "raw"})).json() == before
    assert (await client.get("/v1/targets")).json()["targets"][0]["count"] == 1
    assert (await client.get("/v1/targets/nope/latest")).status_code == 404


def test_ingest_documents_its_target_id_as_the_other_target_routes_do():
    """Ingest reads its path parameter itself (a PlainRoute declares none); its OpenAPI entry is the one
    FastAPI writes for the routes that declare it."""
    from efiln.service.main import create_app

    paths = create_app(Settings()).openapi()["paths"]

    def target_id(path: str, method: str) -> dict:
        return next(p for p in paths[path][method]["parameters"] if p["name"] == "target_id")

    assert target_id("/v1/targets/{target_id}/fixes", "post") == target_id("/v1/targets/{target_id}/latest", "get")


# Depth aiding in one body (a /v1/localize request, or one ingest reading): what JSON Schema states of
# z, z_std, depth and depth_std together; None: a depth below the surface, accepted only with a site.
DEPTH_AIDING = [
    ({}, True),
    ({"z": "Z"}, True),
    ({"z": "Z", "z_std": 0.1}, True),
    ({"z": None}, True),
    ({"z_std": None}, True),
    ({"z": None, "z_std": None}, True),
    ({"depth": None}, True),
    ({"depth": None, "depth_std": None}, True),
    ({"depth": "Z"}, None),
    ({"depth": "Z", "depth_std": 0.1}, None),
    ({"depth": "Z", "depth_std": None}, None),
    ({"z": "Z", "depth": "Z"}, False),
    ({"z": None, "depth": None}, False),
    ({"z": "Z", "depth": None}, False),
    ({"z_std": 0.1}, False),
    ({"z": None, "z_std": 0.1}, False),
    ({"z": "Z", "z_std": 0}, False),
    ({"depth": "Z", "z_std": 0.1}, False),
    ({"depth": None, "z_std": None}, False),
    ({"depth_std": 0.1}, False),
    ({"depth_std": None}, False),
    ({"z": "Z", "depth_std": None}, False),
    ({"depth": None, "depth_std": 0.1}, False),
]


def request_schema(document: dict, path: str) -> dict:
    return document["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]


@pytest.mark.parametrize("site", [None, "10,20,30"])
async def test_the_schema_states_which_depth_aiding_the_service_accepts(make_client, site):
    """z or depth, not both; each std beside its own value only; a depth only where a model has a site:
    every body the document calls valid is answered 2xx, and every body it refuses is refused (422)."""
    from jsonschema import Draft202012Validator

    client = await make_client(site_origin=site)
    document = (await client.get("/openapi.json")).json()
    localize = Draft202012Validator(request_schema(document, "/v1/localize"))
    ingest = Draft202012Validator(request_schema(document, "/v1/targets/{target_id}/fixes"))
    for i, (aiding, accepted) in enumerate(DEPTH_AIDING):
        expected = (site is not None) if accepted is None else accepted
        body = {"fields": fields(1)} | {k: [62.0] if v == "Z" else v for k, v in aiding.items()}
        r = await client.post("/v1/localize", json=body)
        assert localize.is_valid(body) is expected and r.status_code == (200 if expected else 422), (aiding, r.text)
        reading = {"t": 1.0, "field": fields(1)[0]} | {k: 62.0 if v == "Z" else v for k, v in aiding.items()}
        r = await client.post(f"/v1/targets/aided-{i}/fixes", json={"readings": [reading]})
        assert ingest.is_valid({"readings": [reading]}) is expected, aiding
        assert r.status_code == (201 if expected else 422), (aiding, r.text)


async def test_the_schema_states_that_the_v2_z_std_needs_the_z_input(client):
    from jsonschema import Draft202012Validator

    document = (await client.get("/openapi.json")).json()
    schema = Draft202012Validator(request_schema(document, "/v2/models/{name}/infer"))
    tensor = {"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": fields(1)[0]}
    depth = {"name": "z", "datatype": "FP64", "shape": [1], "data": [62.0]}
    for body, accepted in (
        ({"inputs": [tensor], "parameters": {"z_std": 0.1}}, False),
        ({"inputs": [tensor, depth], "parameters": {"z_std": 0.1}}, True),
        ({"inputs": [tensor], "parameters": {"z_std": None}}, True),
        ({"inputs": [tensor], "parameters": {}}, True),
        ({"inputs": [tensor, depth]}, True),
    ):
        r = await client.post("/v2/models/efiln/infer", json=body)
        assert schema.is_valid(body) is accepted and r.status_code == (200 if accepted else 400), (body, r.text)
