"""Small requests while ingest runs at full rate: how long a ground station's poll waits behind the fleet.

    python -m bench isolation [VARIANT ...] [--duration 30] [--connections 8] [--flood 64] [--rounds 1]
                              [--checkout DIR ...]

One server (one uvicorn worker, SQLite). wrk posts ingest batches as `bench tracking --only ingest` does
(100 readings, 5 % noise, 8 targets) over --connections connections for --duration seconds; meanwhile a
client polls `GET /healthz` and a batch-1 `POST /v1/localize`, each every 50 ms on its own keep-alive
connection, and records each answer's latency. Printed: ingest readings/s and its non-2xx answers, the
two polls' p50/p99/max, and how many polls failed.

With --flood N, a second spell drives ingest over N connections (past what the server can take) and checks
the backpressure: the share of 429s, that every 429 carries Retry-After, how long answers took, and that every
acknowledged batch (201) is in the store afterwards. Each VARIANT (EFILN_* settings, "A=1 B=2"; "" the
defaults) and each --checkout gets a server of its own, in turn, for --rounds rounds.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from bench import checkout
from bench.ab import settings
from bench.checkout import Checkout
from bench.loadgen import Server, default_model, serve, wrk
from bench.tracking import BATCH, ingest_script, stored_raw
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.05


def percentiles(samples: list[float]) -> str:
    if not samples:
        return "no answers"
    ms = np.asarray(samples) * 1e3
    return f"p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.1f} ms"


class Poller(threading.Thread):
    """GET /healthz and a batch-1 POST /v1/localize every PERIOD_S, each on its own connection."""

    def __init__(self, url: str, field: list[float]) -> None:
        super().__init__(daemon=True)
        self.url, self.field = url, field
        self.stop = threading.Event()
        self.latency: dict[str, list[float]] = {"healthz": [], "localize": []}
        self.failed: dict[str, int] = {"healthz": 0, "localize": 0}

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as health, httpx.Client(base_url=self.url, timeout=10) as one:
            calls = {
                "healthz": lambda: health.get("/healthz"),
                "localize": lambda: one.post("/v1/localize", json={"fields": [self.field]}),
            }
            while not self.stop.is_set():
                turn = time.perf_counter()
                for name, call in calls.items():
                    start = time.perf_counter()
                    try:
                        ok = call().status_code == 200
                    except httpx.HTTPError:
                        ok = False
                    if ok:
                        self.latency[name].append(time.perf_counter() - start)
                    else:
                        self.failed[name] += 1
                self.stop.wait(max(0.0, PERIOD_S - (time.perf_counter() - turn)))


def spell(server: Server, tmp: Path, duration: int, connections: int, base: float) -> None:
    layout, domain = default_model(server.url)
    one = physics.field(layout, domain.sample(1, np.random.default_rng(1)))[0].tolist()
    poller = Poller(server.url, one)
    script = ingest_script(server.url, tmp / f"isolation-{base:.0f}.lua", base)
    poller.start()
    result = wrk(f"{server.url}/v1/targets", duration, connections, script)
    poller.stop.set()
    poller.join()
    print(
        f"   ingest over {connections} connections, {duration} s: {result['rps'] * BATCH:,.0f} readings/s, "
        f"p99 {result['p99'] * 1e3:.1f} ms a batch, non-2xx {result['non_2xx']}",
        flush=True,
    )
    for name in ("healthz", "localize"):
        label = "/healthz" if name == "healthz" else "batch-1 /v1/localize"
        print(f"   {label:<22} {percentiles(poller.latency[name])}; failed {poller.failed[name]}", flush=True)


INGEST_ROUTE = "/v1/targets/{target_id}/fixes"


def served_within(url: str) -> dict[float, float]:
    """The server's own count of ingest answers (every status) taken within each bucket's seconds, from its
    efiln_request_seconds histogram on /metrics."""
    counts: dict[float, float] = {}
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics").text):
        for sample in family.samples:
            if sample.name == "efiln_request_seconds_bucket" and sample.labels["route"] == INGEST_ROUTE:
                le = float(sample.labels["le"])
                counts[le] = counts.get(le, 0.0) + sample.value
    return counts


def flood(server: Server, connections: int, duration: float) -> None:
    """Ingest past capacity from Python threads (wrk does not report statuses one by one): 429s with
    Retry-After, how long answers took (as the clients saw them: their threads share one GIL; and as the
    server did, by its latency histogram's buckets), and every 201 in the store."""
    layout, domain = default_model(server.url)
    rng = np.random.default_rng(2)
    fields = physics.add_noise(physics.field(layout, domain.sample(BATCH, rng)), 0.05, rng).tolist()
    counts = {"201": 0, "429": 0, "other": 0, "429 without Retry-After": 0}
    took_s: list[float] = []
    lock = threading.Lock()
    end = time.monotonic() + duration

    def client(k: int) -> None:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            n = 0
            while time.monotonic() < end:
                n += 1
                t0 = 1_800_000_000 + k * 1e6 + n * 20
                body = {"readings": [{"t": t0 + i * 0.1, "field": f} for i, f in enumerate(fields)], "noise": 0.05}
                start = time.perf_counter()
                r = http.post(f"/v1/targets/bench-flood-{k % 8}/fixes", json=body)
                took = time.perf_counter() - start
                with lock:
                    took_s.append(took)
                    key = str(r.status_code) if r.status_code in (201, 429) else "other"
                    counts[key] += 1
                    if r.status_code == 429 and "retry-after" not in r.headers:
                        counts["429 without Retry-After"] += 1
                if r.status_code == 429:
                    time.sleep(float(r.headers.get("retry-after", "1")) * 0.1)  # impatient: a tenth of it

    before, served_before = stored_raw(server.url), served_within(server.url)
    threads = [threading.Thread(target=client, args=(k,)) for k in range(connections)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    stored = stored_raw(server.url) - before
    served = {le: n - served_before.get(le, 0.0) for le, n in served_within(server.url).items()}
    total = served.get(float("inf"), 0.0)
    late = ", ".join(f"{total - served.get(le, 0.0):.0f} past {le:g} s" for le in (0.5, 1.0))
    flooded = sum(1 for t in httpx.get(f"{server.url}/v1/targets").json()["targets"] if "flood" in t["id"])
    print(
        f"   flood, {connections} clients for {duration:.0f} s: {counts}; answers {percentiles(took_s)} "
        f"(the server's own: {late} of {total:.0f}); acknowledged {counts['201'] * BATCH:,} readings, "
        f"stored {stored:,} ({flooded} targets)",
        flush=True,
    )


def run(where: Checkout | None, variant: str, base: float, args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{tmp}/s.db"}
        with serve({**env, **settings(variant)}, where) as server:
            print(f"{where.name if where else 'this tree'} {variant or '(defaults)'}:", flush=True)
            spell(server, Path(tmp), args.duration, args.connections, base)
            if args.flood:
                flood(server, args.flood, min(args.duration, 15))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="*", default=[""], help='settings to compare, e.g. "EFILN_INGEST_ACTIVE=8"')
    parser.add_argument("--duration", type=int, default=30)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=1, help="rounds over every server and variant, in turn")
    parser.add_argument("--flood", type=int, default=0, help="then ingest over this many clients (0: no flood)")
    checkout.add_option(parser, "the server (several: one after the other)")
    args = parser.parse_args(argv)
    for r in range(args.rounds):
        for where in args.checkout or [None]:
            for variant in args.variants:
                run(where, variant, 1765600000 + 1e7 * r, args)


if __name__ == "__main__":
    main()
