"""Live streams of fixes (Server-Sent Events) through a real uvicorn on 127.0.0.1: ids are the store's
cursors, a reconnect with Last-Event-ID misses nothing and repeats nothing, and a fix stored through one
replica reaches a stream held on another."""

import json
import threading
import time
from contextlib import contextmanager

import anyio
import httpx
import pytest
import uvicorn
from fastapi import routing

from efiln.service.main import create_app
from efiln.service.routes.streams import Held
from efiln.service.settings import Settings
from efiln.service.streams import parse_vector, vector
from tests.service.conftest import free_port, http, postgres_schema, postgres_url
from tests.service.test_targets import batch, flight


@contextmanager
def serving(models_dir, database_url, **overrides):
    """The app on uvicorn in a thread of its own, ready; yields its base URL."""
    app = create_app(Settings(models_dir=models_dir, database_url=database_url, **overrides))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=free_port(), log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 120
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{server.config.port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def events(response: httpx.Response):
    """The stream's events as dicts (event, id, data parsed; comment for a ping), as they arrive."""
    current: dict = {}
    if not hasattr(response, "lines"):  # one iterator a response: a second take goes on where the first ended
        response.lines = response.iter_lines()
    for line in response.lines:
        if not line:
            if current:
                yield current
            current = {}
        elif line.startswith(":"):
            current["comment"] = line[1:].strip()
        else:
            name, _, value = line.partition(": ")
            current[name] = json.loads(value) if name == "data" else value


def take(response: httpx.Response, n: int) -> list[dict]:
    """The next n fix or correction events (pings skipped)."""
    out = []
    for item in events(response):
        if "event" in item:
            out.append(item)
            if len(out) == n:
                break
    return out


def post(base: str, target: str, t, truth, seed=0):
    r = http.post(f"{base}/v1/targets/{target}/fixes", json=batch(t, truth, seed=seed), timeout=60)
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path}/store.sqlite3"


def test_events_are_the_stored_fixes_with_their_cursors(models_dir, sqlite_url):
    t, truth = flight(40)
    with serving(models_dir, sqlite_url) as base:
        stored = post(base, "auv-1", t[:20], truth[:20])
        track = http.get(f"{base}/v1/targets/auv-1/track").json()["fixes"]
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream", timeout=30) as stream:
            assert stream.status_code == 200
            assert stream.headers["content-type"].startswith("text/event-stream")
            assert stream.headers["x-accel-buffering"] == "no" and stream.headers["cache-control"] == "no-cache"
            first = take(stream, 20)
            assert [e["data"] for e in first] == track  # the track's own answers
            assert [e["id"] for e in first] == [str(f["seq"]) for f in stored["filtered"]]
            assert {e["event"] for e in first} == {"fix"}
            later = post(base, "auv-1", t[20:], truth[20:])  # stored while the stream is open
            assert [e["data"]["seq"] for e in take(stream, 20)] == [f["seq"] for f in later["filtered"]]
        raw = stored["fixes"]
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream?kind=raw", timeout=30) as stream:
            assert [e["id"] for e in take(stream, 20)] == [str(f["seq"]) for f in raw]


def test_a_reconnect_with_last_event_id_misses_nothing_and_repeats_nothing(models_dir, sqlite_url):
    t, truth = flight(240)
    seen: list[int] = []
    with serving(models_dir, sqlite_url) as base:
        post(base, "auv-1", t[:40], truth[:40])
        cursor = None
        for start in range(40, 240, 40):  # a batch stored between each drop and reconnect
            headers = {} if cursor is None else {"Last-Event-ID": cursor}
            with http.stream("GET", f"{base}/v1/targets/auv-1/stream", headers=headers, timeout=30) as stream:
                got = take(stream, 25)  # drops mid-way through what is there
            seen += [int(e["id"]) for e in got]
            cursor = got[-1]["id"]
            post(base, "auv-1", t[start : start + 40], truth[start : start + 40])
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream?after={cursor}", timeout=30) as stream:
            seen += [int(e["id"]) for e in take(stream, 240 - len(seen))]
        stored = [f["seq"] for f in http.get(f"{base}/v1/targets/auv-1/track?limit=1000").json()["fixes"]]
    assert seen == stored and len(seen) == 240


def test_a_rerun_arrives_as_corrections(models_dir, sqlite_url):
    t, truth = flight(30)
    with serving(models_dir, sqlite_url) as base:
        post(base, "auv-1", t[:20], truth[:20])
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream", timeout=30) as stream:
            take(stream, 20)
            late = [i for i in range(20, 30) if i != 24]
            post(base, "auv-1", t[late], truth[late])
            news = take(stream, 9)
            assert {e["event"] for e in news} == {"fix"}
            rerun = post(base, "auv-1", t[24:25], truth[24:25])  # out of order: refiltered from before it
            got = take(stream, len(rerun["filtered"]))
    assert len(rerun["filtered"]) == 6  # the missing one and the five after it
    assert [e["event"] for e in got] == ["correction"] * 6
    assert [e["data"]["t"] for e in got] == t[24:30].tolist()


def test_the_every_target_stream_resumes_each_target(models_dir, sqlite_url):
    t, truth = flight(20)
    with serving(models_dir, sqlite_url) as base:
        post(base, "auv-1", t[:10], truth[:10])  # before the stream: not sent (it starts from now)
        with http.stream("GET", f"{base}/v1/targets/stream", timeout=30) as stream:
            post(base, "auv-2", t[:5], truth[:5])
            got = take(stream, 5)
            assert {e["data"]["target_id"] for e in got} == {"auv-2"}
            assert parse_vector(got[-1]["id"]) == {"auv-1": 20, "auv-2": 10}
        post(base, "auv-1", t[10:], truth[10:])
        post(base, "auv-2", t[5:], truth[5:], seed=1)
        with http.stream("GET", f"{base}/v1/targets/stream", headers={"Last-Event-ID": got[-1]["id"]}) as stream:
            rest = take(stream, 25)
        bad = http.get(f"{base}/v1/targets/stream", headers={"Last-Event-ID": "auv-1:x"})
    assert sorted((e["data"]["target_id"], e["data"]["t"]) for e in rest) == sorted(
        [("auv-1", x) for x in t[10:].tolist()] + [("auv-2", x) for x in t[5:].tolist()]
    )
    assert bad.status_code == 422 and "Last-Event-ID" in bad.json()["detail"]


def test_streams_beyond_the_limit_are_429_and_an_unknown_target_404(models_dir, sqlite_url):
    t, truth = flight(5)
    with serving(models_dir, sqlite_url, max_streams=1) as base:
        assert http.get(f"{base}/v1/targets/nobody/stream").status_code == 404  # as /track answers
        assert http.get(f"{base}/v1/targets/auv-1/stream", headers={"Last-Event-ID": "-3"}).status_code == 422
        post(base, "auv-1", t, truth)
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream", timeout=30) as stream:
            take(stream, 1)
            busy = http.get(f"{base}/v1/targets/auv-1/stream")
            assert busy.status_code == 429 and busy.headers["retry-after"] and "streams" in busy.json()["detail"]
        for _ in range(100):  # the slot is given back once the server sees the client gone
            with http.stream("GET", f"{base}/v1/targets/auv-1/stream", timeout=30) as again:
                if again.status_code == 200:
                    break
            time.sleep(0.05)
        assert again.status_code == 200


def test_reads_need_a_key_where_the_track_does(models_dir, sqlite_url):
    with serving(models_dir, sqlite_url, api_keys=["k"], protect_reads=True) as base:
        assert http.get(f"{base}/v1/targets/stream").status_code == 401
        assert http.get(f"{base}/v1/targets/auv-1/stream").status_code == 401


def test_an_idle_stream_is_pinged(models_dir, sqlite_url, monkeypatch):
    monkeypatch.setattr(routing, "_PING_INTERVAL", 0.2)  # FastAPI's own keep-alive, 15 s by default
    t, truth = flight(3)
    with serving(models_dir, sqlite_url) as base:
        post(base, "auv-1", t, truth)
        with http.stream("GET", f"{base}/v1/targets/auv-1/stream", timeout=30) as stream:
            kinds = []
            for item in events(stream):
                kinds.append(item.get("event", item.get("comment")))
                if "ping" in kinds:
                    break
    assert kinds == ["fix"] * 3 + ["ping"]


def test_a_fix_through_one_replica_reaches_a_stream_on_the_other(models_dir):
    t, truth = flight(20)
    with postgres_schema() as schema, serving(models_dir, postgres_url(schema)) as one:
        with serving(models_dir, postgres_url(schema)) as two:
            post(one, "auv-1", t[:10], truth[:10])
            with http.stream("GET", f"{two}/v1/targets/auv-1/stream", timeout=30) as stream:
                take(stream, 10)
                later = post(one, "auv-1", t[10:], truth[10:])  # the other replica's poll finds it
                assert [int(e["id"]) for e in take(stream, 10)] == [f["seq"] for f in later["filtered"]]


def test_a_send_that_blocks_past_the_timeout_ends_the_stream_and_frees_its_slot():
    class Hub:
        released = 0

        def release(self):
            self.released += 1

    async def response(scope, receive, send):
        await send({"type": "http.response.start", "status": 200, "headers": []})

    async def blocked(message):
        await anyio.sleep_forever()  # a client that stopped reading

    hub = Hub()
    anyio.run(Held(response, hub, 0.05), {"path": "/v1/targets/stream"}, None, blocked)
    assert hub.released == 1


def test_the_id_of_every_target_names_each_cursor():
    assert vector({}) == ""
    assert parse_vector("a.b:1=3,c=0") == {"a.b:1": 3, "c": 0}
    assert parse_vector("a=x") is None and parse_vector("a") is None
