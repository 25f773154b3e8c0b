"""The small-request lane (service/lane.py): the same answers and metrics as the framework's path."""

import httpx
import numpy as np
import orjson
import pytest
from fastapi import APIRouter
from prometheus_client.parser import text_string_to_metric_families
from starlette.middleware.gzip import GZipMiddleware
from starlette.responses import PlainTextResponse
from starlette.routing import Route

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


def test_the_lane_holds_fixed_path_plain_routes_only(models_dir):
    app = create_app(Settings(models_dir=models_dir))
    assert set(app.lanes) == {("/v1/localize", "POST")}  # ingest is a PlainRoute too, with a path parameter
    assert create_app(Settings(models_dir=models_dir, lane=False)).lanes == {}
    assert create_app(Settings(models_dir=models_dir, cors_origins=["http://x"])).lanes == {}


def test_a_router_included_under_a_prefix_keeps_its_lane(models_dir):
    """The lane's route looked for where it is served: under the prefixes it is included with, nested or
    twice."""
    from efiln.service.routes import localize

    app = create_app(Settings(models_dir=models_dir))
    outer = APIRouter()
    outer.include_router(localize.router, prefix="/inner")
    app.include_router(localize.router, prefix="/api")
    app.include_router(outer, prefix="/outer")
    app.open_lane()
    served = {"/v1/localize", "/api/v1/localize", "/outer/inner/v1/localize"}
    assert set(app.lanes) == {(path, "POST") for path in served}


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
    assert app.lanes == {}

    app = create_app(Settings(models_dir=models_dir))  # a plain Starlette route, in a router included first
    plain = APIRouter()
    plain.routes.append(Route("/v1/localize", PlainTextResponse, methods=["POST"]))
    app.include_router(plain)
    app.router.routes.insert(0, app.router.routes.pop())
    app.open_lane()
    assert app.lanes == {}

    app = create_app(Settings(models_dir=models_dir))
    app.add_exception_handler(418, lambda request, exc: None)
    app.open_lane()
    assert app.lanes == {}


async def test_each_answer_is_the_frameworks(make_client):
    lane, framework = await make_client(), await make_client(lane=False)
    for body in BODIES:
        content = body if isinstance(body, bytes) else orjson.dumps(body)
        a, b = [await c.post("/v1/localize", content=content) for c in (lane, framework)]
        assert (a.status_code, a.content) == (b.status_code, b.content), body
        assert a.headers.multi_items() == b.headers.multi_items()
        assert a.headers["content-type"] == "application/json"


def localize_counts(metrics: str) -> dict:
    return {
        (s.labels["status"], s.labels["model"]): s.value
        for family in text_string_to_metric_families(metrics)
        for s in family.samples
        if s.name == "efiln_requests_total" and s.labels["route"] == "/v1/localize" and s.labels["method"] == "POST"
    }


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
