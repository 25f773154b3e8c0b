"""The small-request lane (service/lane.py): the same answers and metrics as the framework's path."""

import httpx
import numpy as np
import orjson
import pytest
from fastapi import APIRouter
from prometheus_client.parser import text_string_to_metric_families
from starlette.middleware.gzip import GZipMiddleware
from starlette.responses import PlainTextResponse
from starlette.routing import Host, Route, Router

from efiln import physics
from efiln.service.main import create_app
from efiln.service.settings import Settings

pytestmark = pytest.mark.anyio
FIELDS = physics.field(physics.paper_layout(), physics.Domain().sample(3, np.random.default_rng(4))).tolist()

# Bodies that each take another branch of the route: answers, the network alone, noise, and refusals.
BODIES = [
    {"fields": FIELDS[:1]},
    {"fields": FIELDS, "refine": False},
    {"fields": FIELDS, "noise": 0.05},
    {"fields": FIELDS, "model": "efiln@1"},
    {"fields": FIELDS, "model": "nobody"},  # 404
    {"fields": [[1.0, 2.0]]},  # 422
    {"fields": FIELDS, "colour": "red"},  # 422, an unknown key
    {"fields": [[0.0, 0.0, 0.0]]},  # 422 from the solver
    b"{not json",
    b"",
]


INGEST_LANE = ("/v1/targets/{target_id}/fixes", "POST")


def test_the_lane_holds_plain_routes_only(models_dir):
    app = create_app(Settings(models_dir=models_dir))
    assert set(app.lanes) == {("/v1/localize", "POST"), INGEST_LANE}
    assert create_app(Settings(models_dir=models_dir, lane=False)).lanes == {}
    assert create_app(Settings(models_dir=models_dir, cors_origins=["http://x"])).lanes == {}


def test_a_router_included_under_a_prefix_keeps_its_lane(models_dir):
    """The lane's route looked for where it is served: under the prefixes it is included with, nested or
    twice."""
    from efiln.service.routes import localize, targets

    app = create_app(Settings(models_dir=models_dir))
    outer = APIRouter()
    outer.include_router(localize.router, prefix="/inner")
    outer.include_router(targets.router, prefix="/inner")
    app.include_router(localize.router, prefix="/api")
    app.include_router(outer, prefix="/outer")
    app.open_lane()
    served = {"/v1/localize", "/api/v1/localize", "/outer/inner/v1/localize"}
    served |= {"/v1/targets/{target_id}/fixes", "/outer/inner/v1/targets/{target_id}/fixes"}
    assert set(app.lanes) == {(path, "POST") for path in served}
    matched = [lane.served.path for lane in app._by_pattern["POST"] if lane.params("/outer/inner/v1/targets/a/fixes")]
    assert matched == ["/outer/inner/v1/targets/{target_id}/fixes"]


def test_the_lane_stays_closed_where_the_framework_would_answer_otherwise(models_dir):
    """Middleware it would skip, a route matched before it, a handler it would run otherwise."""
    app = create_app(Settings(models_dir=models_dir))
    app.add_middleware(GZipMiddleware)
    app.open_lane()
    assert app.lanes == {}

    app = create_app(Settings(models_dir=models_dir))
    shadow = APIRouter()

    @shadow.post("/v1/{anything}")
    async def anything(anything: str):
        return {}

    app.router.routes.insert(0, *shadow.routes)
    app.open_lane()
    assert set(app.lanes) == {INGEST_LANE}  # its pattern matches no path of ingest's

    app = create_app(Settings(models_dir=models_dir))  # a plain Starlette route, in a router included first
    plain = APIRouter()
    plain.routes.append(Route("/v1/localize", PlainTextResponse, methods=["POST"]))
    app.include_router(plain)
    app.router.routes.insert(0, app.router.routes.pop())
    app.open_lane()
    assert set(app.lanes) == {INGEST_LANE}

    app = create_app(Settings(models_dir=models_dir))
    app.add_exception_handler(418, lambda request, exc: None)
    app.open_lane()
    assert app.lanes == {}

    for host_first in (Host("api.other.example", app=Router()), None):  # a Host takes whatever its host asks
        app = create_app(Settings(models_dir=models_dir))
        hosted = APIRouter()
        if host_first is None:
            hosted.host("api.other.example", app=Router())
        else:
            hosted.routes.append(host_first)
        app.include_router(hosted)
        app.router.routes.insert(0, app.router.routes.pop())
        app.open_lane()
        assert app.lanes == {}


async def test_a_route_with_parameters_leaves_to_the_framework_what_a_route_ahead_of_it_takes(models_dir, tmp_path):
    """Ingest's pattern in the lane, but a request that a route served before it matches goes to that route:
    a fixed path the pattern matches, or another pattern; one that takes another method does not count."""
    app = create_app(Settings(models_dir=models_dir, database_url=f"sqlite:///{tmp_path}/s.db"))
    ahead = APIRouter()

    @ahead.post("/v1/targets/special/fixes")
    async def special():
        return {"special": True}

    @ahead.post("/v1/targets/{target_id}/fixes/")  # a pattern of its own, with the slash
    async def slashed(target_id: str):
        return {"slashed": target_id}

    @ahead.get("/v1/targets/{target_id}/fixes")  # another method: the lane's POSTs are not its
    async def listed(target_id: str):
        return {"get": target_id}

    async def plain(request):  # plain Starlette routes, served in a context that keeps no path of theirs
        return PlainTextResponse(f"plain {dict(request.path_params)}")

    ahead.routes.append(Route("/v1/targets/plain/fixes", plain, methods=["POST"]))
    ahead.routes.append(Route("/v1/targets/{x:int}/fixes", plain, methods=["POST"]))
    app.include_router(ahead)
    app.router.routes.insert(0, app.router.routes.pop())
    app.open_lane()
    assert INGEST_LANE in app.lanes
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            assert (await client.post("/v1/targets/special/fixes", json={})).json() == {"special": True}
            assert (await client.post("/v1/targets/a-1/fixes/", json={})).json() == {"slashed": "a-1"}
            assert (await client.get("/v1/targets/a-1/fixes")).json() == {"get": "a-1"}
            assert (await client.post("/v1/targets/plain/fixes", json={})).text == "plain {}"
            assert (await client.post("/v1/targets/42/fixes", json={})).text == "plain {'x': 42}"
            body = {"readings": [{"t": 1.0, "field": FIELDS[0]}]}
            assert (await client.post("/v1/targets/a-1/fixes", json=body)).status_code == 201

    app = create_app(Settings(models_dir=models_dir))
    catch_all = APIRouter()

    @catch_all.post("/v1/{rest:path}")
    async def anything(rest: str):
        return {"rest": rest}

    app.include_router(catch_all)
    app.router.routes.insert(0, app.router.routes.pop())
    app.open_lane()
    assert set(app.lanes) == {INGEST_LANE}  # a path, not a pattern, is seen to be another route's up front
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
        assert (await client.post("/v1/targets/a-1/fixes", json={})).json() == {"rest": "targets/a-1/fixes"}
        assert (await client.post("/v1/localize", json={})).json() == {"rest": "localize"}


async def test_each_answer_is_the_frameworks(make_client):
    lane, framework = await make_client(), await make_client(lane=False)
    for body in BODIES:
        content = body if isinstance(body, bytes) else orjson.dumps(body)
        a, b = [await c.post("/v1/localize", content=content) for c in (lane, framework)]
        assert (a.status_code, a.content) == (b.status_code, b.content), body
        assert a.headers.multi_items() == b.headers.multi_items()
        assert a.headers["content-type"] == "application/json"


# Ingest bodies that each take another branch: all new, a repeat of a stored time, one out of order, and
# refusals (a bad target id, an unknown key, a reading the solver refuses, no JSON, an unknown model).
INGEST = [
    ("v-1", {"readings": [{"t": 10.0 + i, "field": f} for i, f in enumerate(FIELDS)], "noise": 0.05}),
    ("v-1", {"readings": [{"t": 11.0, "field": FIELDS[1]}, {"t": 20.0, "field": FIELDS[0]}]}),
    ("v-1", {"readings": [{"t": 19.5, "field": FIELDS[2]}]}),
    ("not a target!", {"readings": [{"t": 1.0, "field": FIELDS[0]}]}),
    ("v-2", {"readings": [{"t": 1.0, "field": FIELDS[0]}], "colour": "red"}),
    ("v-2", {"readings": [{"t": 1.0, "field": [0.0, 0.0, 0.0]}]}),
    ("v-2", b"{not json"),
    ("v-2", {"readings": [{"t": 1.0, "field": FIELDS[0]}], "model": "nobody"}),
]


async def test_each_ingest_answer_is_the_frameworks(make_client, tmp_path):
    """Batches of one target sent both ways, each way into a store of its own: the same answers, and the same
    requests counted (one registry serves both apps: each way's counts are what it added)."""
    lane = await make_client()
    framework = await make_client(lane=False, database_url=f"sqlite:///{tmp_path}/framework.sqlite3")
    assert INGEST_LANE in lane._transport.app.lanes
    answers, counted = [], []
    for client in (lane, framework):
        before = route_counts((await client.get("/metrics")).text, INGEST_LANE[0])
        sent = [await client.post(f"/v1/targets/{t}/fixes", content=b if isinstance(b, bytes) else orjson.dumps(b))
                for t, b in INGEST]  # fmt: skip
        answers.append([(a.status_code, a.content, a.headers.multi_items()) for a in sent])
        after = route_counts((await client.get("/metrics")).text, INGEST_LANE[0])
        counted.append({key: after[key] - before.get(key, 0) for key in after})
    assert answers[0] == answers[1]
    assert {status for status, _, _ in answers[0]} == {201, 400, 404, 422}
    assert counted[0] == counted[1] and sum(counted[0].values()) == len(INGEST)


def route_counts(metrics: str, route: str) -> dict:
    return {
        (s.labels["status"], s.labels["model"]): s.value
        for family in text_string_to_metric_families(metrics)
        for s in family.samples
        if s.name == "efiln_requests_total" and s.labels["route"] == route and s.labels["method"] == "POST"
    }


def localize_counts(metrics: str) -> dict:
    return route_counts(metrics, "/v1/localize")


async def test_lane_requests_bypass_the_middleware_stack_and_are_counted(make_client):
    client = await make_client()
    app = client._transport.app
    before = localize_counts((await client.get("/metrics")).text)  # and the framework's stack is built
    entered = []
    stack = app.middleware_stack

    async def counted(scope, receive, send):
        entered.append(scope["path"])
        await stack(scope, receive, send)

    app.middleware_stack = counted
    assert (await client.post("/v1/localize", json={"fields": FIELDS})).status_code == 200
    assert (await client.post("/v1/localize", json={"fields": [[1.0]]})).status_code == 422
    assert (await client.get("/v1/localize")).status_code == 405  # another method: the framework answers
    after = localize_counts((await client.get("/metrics")).text)
    assert entered == ["/v1/localize", "/metrics"]
    for key in (("200", "efiln@2"), ("422", "")):
        assert after[key] - before.get(key, 0) == 1


async def test_an_unexpected_fault_is_the_same_logged_500_raised_for_the_server(models_dir, tmp_path, caplog):
    for lane in (True, False):
        app = create_app(Settings(models_dir=models_dir, database_url=f"sqlite:///{tmp_path}/s.db", lane=lane))
        assert bool(app.lanes) == lane
        async with app.router.lifespan_context(app):
            app.state.registry = Broken()
            caplog.clear()
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
                with pytest.raises(RuntimeError, match="a fault of ours"):  # the server sees it, as Starlette raises
                    await client.post("/v1/localize", json={"fields": FIELDS})
            async with httpx.AsyncClient(
                transport=httpx.ASGITransport(app=app, raise_app_exceptions=False), base_url="http://test"
            ) as client:
                answer = await client.post("/v1/localize", json={"fields": FIELDS})
            assert answer.status_code == 500 and answer.json() == {"detail": "internal error; it has been logged"}
            logged = [r for r in caplog.records if r.getMessage().startswith("unexpected error on POST /v1/localize")]
            assert len(logged) == 2  # once a request


class Broken:
    def resolve(self, selector):
        raise RuntimeError("a fault of ours")
