"""Soak: mixed traffic at fixed rates for minutes; errors, latency per route, memory.

    python -m bench soak [--minutes 5] [--warmup 60]

Starts `efiln serve` (one worker, SQLite store) and drives it open-loop (each
request is sent on its schedule whether or not the previous one has
answered, so a slow server meets more load, not less) with:
localize batch 1 (40/s), batch 100 (5/s), batch 10,000 (1 every 4 s),
ingest of 10 readings for 3 vehicles (10/s in all), and a dashboard polling
once a second (the target list, then each track with its cursor and each
latest fix with its ETag). The client is Python (httpx, asyncio), so its
latencies include its own scheduling; the server's resident memory is read
from /proc after a warm-up of the same traffic (--warmup, 60 s) and at
the end, and every 30 s between.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx
import numpy as np

from bench.loadgen import default_model, serve
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]


async def run(url: str, minutes: float) -> dict:
    layout, domain = default_model(url)
    rng = np.random.default_rng(0)

    def fields(n, noise=0.05):
        return physics.add_noise(physics.field(layout, domain.sample(n, rng)), noise, rng).tolist()

    bodies = {n: {"fields": fields(n), "noise": 0.05} for n in (1, 100, 10_000)}
    results: dict[str, list[tuple[int, float]]] = defaultdict(list)
    clock = {"t": 1_765_600_000.0}
    cursors: dict[str, int] = defaultdict(int)
    etags: dict[str, str] = {}
    ingest_fields = fields(10)

    async with httpx.AsyncClient(base_url=url, timeout=60, limits=httpx.Limits(max_connections=64)) as client:

        async def timed(name, method, path, **kw):
            started = time.perf_counter()
            try:
                r = await client.request(method, path, **kw)
                status = r.status_code
            except httpx.HTTPError:
                r, status = None, 0
            results[name].append((status, time.perf_counter() - started))
            return r

        async def ingest(k):
            target = f"soak-{k % 3}"
            clock["t"] += 1.0
            t0 = clock["t"]
            body = {"readings": [{"t": t0 + 0.1 * i, "field": f} for i, f in enumerate(ingest_fields)], "noise": 0.05}
            await timed("ingest 10", "POST", f"/v1/targets/{target}/fixes", json=body)

        async def dashboard(_):
            r = await timed("GET /v1/targets", "GET", "/v1/targets")
            if r is None or r.status_code != 200:
                return
            for target in [t["id"] for t in r.json()["targets"]]:
                page = await timed(
                    "GET track?after", "GET", f"/v1/targets/{target}/track", params={"after": cursors[target]}
                )
                if page is not None and page.status_code == 200:
                    cursors[target] = page.json()["next"]
                headers = {"If-None-Match": etags[target]} if target in etags else {}
                latest = await timed("GET latest (ETag)", "GET", f"/v1/targets/{target}/latest", headers=headers)
                if latest is not None and latest.status_code in (200, 304):
                    etags[target] = latest.headers.get("etag", etags.get(target, ""))

        def localize(n):
            return lambda _: timed(f"localize batch {n:,}", "POST", "/v1/localize", json=bodies[n])

        schedule = [
            (40.0, localize(1)),
            (5.0, localize(100)),
            (0.25, localize(10_000)),
            (10.0, ingest),
            (1.0, dashboard),
        ]
        end = time.perf_counter() + 60 * minutes
        pending: set[asyncio.Task] = set()

        async def paced(rate, make):
            k, start = 0, time.perf_counter()
            while (now := time.perf_counter()) < end:
                due = start + k / rate
                if due > now:
                    await asyncio.sleep(due - now)
                    continue
                task = asyncio.create_task(make(k))
                pending.add(task)
                task.add_done_callback(pending.discard)
                k += 1

        await asyncio.gather(*[paced(rate, make) for rate, make in schedule])
        await asyncio.gather(*pending)
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument(
        "--warmup", type=float, default=60.0, help="seconds of the same traffic before the start is measured"
    )
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="efiln-soak-"))
    env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3"}
    with serve(env) as server:
        warm = asyncio.run(run(server.url, args.warmup / 60))  # warm-up: caches, pools, the allocator's working set
        start_mb = server.rss_mb()
        timeline, done = [], threading.Event()

        def sample():
            while not done.wait(30):
                timeline.append(server.rss_mb())

        sampler = threading.Thread(target=sample)
        sampler.start()
        results = asyncio.run(run(server.url, args.minutes))
        done.set()
        sampler.join()
        end_mb = server.rss_mb()
    errors_warm = sum(1 for r in warm.values() for s, _ in r if not (200 <= s < 400))
    print(
        f"soak: {args.minutes:g} min of mixed traffic after {args.warmup:g} s of warm-up, one uvicorn worker, "
        f"SQLite (warm-up errors: {errors_warm})"
    )
    print(f"{'route':24s} {'requests':>9s} {'errors':>7s} {'p50 ms':>8s} {'p99 ms':>9s}")
    total_errors = 0
    for name, rows in results.items():
        statuses = np.array([s for s, _ in rows])
        latency = np.array([t for _, t in rows]) * 1e3
        errors = int(np.sum((statuses < 200) | (statuses >= 400)))
        total_errors += errors
        print(
            f"{name:24s} {len(rows):9,d} {errors:7d} {np.percentile(latency, 50):8.1f} "
            f"{np.percentile(latency, 99):9.1f}"
        )
    growth = (end_mb - start_mb) / start_mb
    print(
        f"errors in all: {total_errors}; resident memory {start_mb:.0f} MB at the start, {end_mb:.0f} MB at the "
        f"end ({growth:+.1%})"
    )
    print("resident memory every 30 s (MB): " + ", ".join(f"{mb:.0f}" for mb in timeline))
    shutil.rmtree(tmp, ignore_errors=True)
