"""Faults, as tests: a killed server, a store that goes away, bad bundles, hostile clients."""

import logging
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from efiln import physics
from tests.service.conftest import add_version, free_port, http, postgres_schema, postgres_url, running_service

LAYOUT = physics.paper_layout()
rng = np.random.default_rng(0)
FIELDS = physics.field(LAYOUT, physics.Domain().sample(20, rng)).tolist()


def batch(t0, n=20):
    return {"readings": [{"t": t0 + 0.1 * i, "field": FIELDS[i % len(FIELDS)]} for i in range(n)], "noise": 0.05}


def raw_times(url, target):
    times, cursor = [], 0
    while True:
        page = http.get(
            f"{url}/v1/targets/{target}/track", params={"kind": "raw", "after": cursor, "limit": 10000}
        ).json()
        times += [f["t"] for f in page["fixes"]]
        if not page["fixes"]:
            return times
        cursor = page["next"]


@pytest.fixture(params=["sqlite", "postgresql"])
def durable_store(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path}/kill.sqlite3"
    else:
        with postgres_schema() as schema:
            yield postgres_url(schema)


def test_sigkill_mid_ingest_loses_no_acknowledged_fix(models_dir, tmp_path, durable_store):
    acked: dict[str, list[float]] = {"auv-a": [], "auv-b": []}
    with running_service(models_dir, tmp_path, EFILN_DATABASE_URL=durable_store) as (url, server):
        stop = threading.Event()

        def vehicle(target, start):
            with httpx.Client(base_url=url, timeout=10) as client:
                t = start
                while not stop.is_set():
                    try:
                        r = client.post(f"/v1/targets/{target}/fixes", json=batch(t))
                    except httpx.HTTPError:
                        return  # the server is gone: this batch was never acknowledged
                    if r.status_code == 201:
                        acked[target] += [f["t"] for f in r.json()["fixes"]]
                    t += 10.0

        threads = [threading.Thread(target=vehicle, args=(target, 1e9)) for target in acked]
        for thread in threads:
            thread.start()
        time.sleep(2.5)
        server.kill()  # SIGKILL: no shutdown, no flush
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
    assert all(len(times) >= 40 for times in acked.values()), {k: len(v) for k, v in acked.items()}
    with running_service(models_dir, tmp_path, EFILN_DATABASE_URL=durable_store) as (url, _):
        for target, times in acked.items():
            stored = set(raw_times(url, target))
            missing = [t for t in times if t not in stored]
            assert missing == [], f"{len(missing)} acknowledged fixes of {target} lost"


class Proxy:
    """A TCP forwarder to PostgreSQL that the test can take down and bring back."""

    def __init__(self, target=("127.0.0.1", 5432)):
        self.target, self.port = target, free_port()
        self.listener, self.conns = None, []

    def up(self):
        self.listener = socket.create_server(("127.0.0.1", self.port), reuse_port=True)
        threading.Thread(target=self._accept, args=(self.listener,), daemon=True).start()

    def down(self):
        listener, self.listener = self.listener, None
        listener.shutdown(socket.SHUT_RDWR)  # wakes the accept(); close() alone would leave it listening
        listener.close()
        for conn in self.conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            conn.close()
        self.conns = []

    def _accept(self, listener):
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            self.conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src, dst):
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


def test_postgres_away_at_start_and_later_then_back(models_dir, tmp_path):
    proxy = Proxy()
    with postgres_schema() as schema:
        db = postgres_url(schema, f"127.0.0.1:{proxy.port}")
        with running_service(models_dir, tmp_path, EFILN_DATABASE_URL=db) as (url, _):  # the store is down at start
            ready = http.get(f"{url}/readyz")
            assert ready.status_code == 200 and ready.json()["store"].startswith("down")
            assert http.post(f"{url}/v1/localize", json={"fields": FIELDS}).status_code == 200
            refused = http.post(f"{url}/v1/targets/auv-1/fixes", json=batch(1e9))
            assert refused.status_code == 503 and refused.headers["retry-after"] == "5"

            proxy.up()  # the database returns: the service recovers by itself
            first = http.post(f"{url}/v1/targets/auv-1/fixes", json=batch(1e9), timeout=30)
            assert first.status_code == 201
            assert http.get(f"{url}/readyz").json()["store"] == "up"

            proxy.down()  # and goes away again, with connections open in the pool
            later = http.post(f"{url}/v1/targets/auv-1/fixes", json=batch(1e9 + 10), timeout=30)
            assert later.status_code == 503 and "retry-after" in later.headers
            assert http.post(f"{url}/v1/localize", json={"fields": FIELDS}).status_code == 200
            assert http.get(f"{url}/readyz").json()["store"].startswith("down")

            proxy.up()
            again = http.post(f"{url}/v1/targets/auv-1/fixes", json=batch(1e9 + 10), timeout=30)
            assert again.status_code == 201
            assert len(raw_times(url, "auv-1")) == 40  # both acknowledged batches, nothing from the refused ones
        proxy.down()


def test_a_corrupt_bundle_at_start_is_refused_and_logged(own_models, tmp_path, caplog):
    bad = add_version(own_models, 3)
    (bad / "weights.safetensors").write_bytes(b"not a tensor file")
    from efiln.service.registry import Registry

    with caplog.at_level(logging.ERROR, logger="efiln.registry"):
        registry = Registry.scan(own_models, "efiln")
    assert f"refused bundle {bad}" in caplog.text and "sha256" in caplog.text
    assert sorted(registry.models["efiln"]) == [1, 2] and registry.resolve(None).version == 2
    with running_service(own_models, tmp_path) as (url, _):
        ready = http.get(f"{url}/readyz").json()
        assert str(bad) in ready["refused_bundles"]
        assert http.post(f"{url}/v1/localize", json={"fields": FIELDS}).json()["model"]["version"] == "2"


def read_response(sock, timeout=5.0) -> bytes:
    sock.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


def test_oversized_bodies_get_413_before_they_are_read(models_dir, tmp_path):
    with running_service(models_dir, tmp_path, EFILN_MAX_BODY_BYTES="100000") as (url, _):
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port)) as sock:  # declares 1 GB, sends 1 kB
            sock.sendall(
                b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: 1000000000\r\n\r\n" + b"[" * 1000
            )
            assert read_response(sock).startswith(b"HTTP/1.1 413")
        with socket.create_connection(("127.0.0.1", port)) as sock:  # chunked, no length: cut off at the limit
            sock.sendall(
                b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n"
            )
            for _ in range(30):  # 30 x 8 kB = 240 kB, never finished
                sock.sendall(b"2000\r\n" + b" " * 0x2000 + b"\r\n")
            assert read_response(sock).startswith(b"HTTP/1.1 413")


def test_a_slow_client_does_not_hold_up_the_others(models_dir, tmp_path):
    with running_service(models_dir, tmp_path) as (url, _):
        port = int(url.rsplit(":", 1)[1])
        slow = socket.create_connection(("127.0.0.1", port))
        slow.sendall(
            b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"
        )
        trickle = threading.Event()

        def drip():
            while not trickle.wait(0.2):
                try:
                    slow.sendall(b" ")
                except OSError:
                    return

        threading.Thread(target=drip, daemon=True).start()
        try:
            with httpx.Client(base_url=url) as client:
                for _ in range(20):
                    started = time.perf_counter()
                    assert client.post("/v1/localize", json={"fields": FIELDS}).status_code == 200
                    assert time.perf_counter() - started < 1.0
        finally:
            trickle.set()
            slow.close()
