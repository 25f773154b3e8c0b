"""Targets and tracks, measured: filter accuracy, ingest throughput, durability.

    python -m bench tracking [--seeds 5] [--duration 15] [--connections 8]
    python -m bench tracking --only ingest [--checkout DIR ...] [--rounds 3] [--healthz]
    python -m bench tracking --only ingest --in-turn [--checkout DIR ...] [--rounds 10] [VARIANT ...]

1. Accuracy: `efiln simulate`'s vehicle flies the paper's spiral at 1.5 m/s,
   read at 10 Hz with 5 % noise, once per seed, into a running service; the
   per-axis MAE of the raw and the filtered fixes it got back.
2. Ingest: wrk posts batches of 100 readings with 5 % noise stated (fresh
   timestamps each time, spread over 4 targets per wrk thread: 8 targets
   for wrk's 2 threads) over --connections connections into the SQLite
   store for --duration seconds; readings/s, latency, and the server's CPU a
   batch (the process's, and its event loop's). `--only ingest`
   runs this section alone; with `--checkout DIR`, against that checkout's code;
   with `--checkout A --checkout B`, both at the same time, for `--rounds`
   rounds, with B's readings over A's (the fair A/B on a noisy machine);
   with `--healthz`, a client polling /healthz meanwhile and how long it waited.
   With `--in-turn`, a server for every checkout and every VARIANT (EFILN_*
   settings, "A=1 B=2"; "" the default), each alone in its turn: two servers
   at once share the two cores, so they compare CPU a batch, not what one
   server gets alone, which is what ingest's rate is.
3. Out of order: the spiral's readings posted in batches of 10, once in
   time order and once with each batch up to 3 batches (3 s) late, within
   EFILN_TRACK__REORDER_S; the wall time of each and the largest difference
   between the two filtered tracks (0 expected: a rerun is exact).
4. Durability: the service is stopped and started again on the same file;
   every acknowledged fix (201 answers x 100) must still be there.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np

from bench import checkout
from bench.ab import start
from bench.checkout import Checkout
from bench.loadgen import Server, default_model, serve, wrk
from efiln import physics, trajectories

ROOT = Path(__file__).resolve().parents[1]

BATCH = 100

# Each request: the same 100 readings with timestamps no request has used.
INGEST_SCRIPT = """
local fields = {{ {fields} }}
local counter = 0
local tid = 0
local next_tid = 0
function setup(thread)
  next_tid = next_tid + 1
  thread:set("tid", next_tid)
end
function init(args)
  tid = wrk.thread:get("tid")
end
function request()
  counter = counter + 1
  local target = "bench-" .. tid .. "-" .. (counter % 4)
  local t0 = {base} + counter * 10
  local parts = {{}}
  for i, f in ipairs(fields) do
    parts[i] = string.format('{{"t":%.2f,"field":%s}}', t0 + i * 0.1, f)
  end
  local body = '{{"readings":[' .. table.concat(parts, ",") .. '],"noise":0.05}}'
  return wrk.format("POST", "/v1/targets/" .. target .. "/fixes", {{["Content-Type"] = "application/json"}}, body)
end
"""


def ingest_script(url: str, path: Path, base: float) -> Path:
    """The wrk script of section 2 at `path`: BATCH readings of the served model's domain at 5 % noise,
    timestamps from `base` on."""
    layout, domain = default_model(url)
    rng = np.random.default_rng(0)
    fields = physics.add_noise(physics.field(layout, domain.sample(BATCH, rng)), 0.05, rng)
    listed = ", ".join(f"'[{a!r},{b!r},{c!r}]'" for a, b, c in fields.tolist())
    path.write_text(INGEST_SCRIPT.format(fields=listed, base=repr(base)))
    return path


def stored_raw(url: str) -> int:
    return sum(t["count"] for t in httpx.get(f"{url}/v1/targets").json()["targets"] if t["id"].startswith("bench-"))


def out_of_order(url: str, layout, domain, seed: int = 0) -> None:
    """Section 3: in order against shuffled within the reorder window."""
    times, truth = trajectories.fly(trajectories.spiral, domain, 1.5, 10.0)
    fields = physics.add_noise(physics.field(layout, truth), 0.05, np.random.default_rng(seed)).tolist()
    t0 = 1765000000.0
    readings = [{"t": t0 + t, "field": f} for t, f in zip(times.tolist(), fields, strict=True)]
    chunks = [readings[i : i + 10] for i in range(0, len(readings), 10)]
    rng = np.random.default_rng(seed)
    shuffled = sorted(range(len(chunks)), key=lambda k: k + rng.uniform(0, 3))  # each at most 3 batches late
    late = sum(1 for i, k in enumerate(shuffled) if k < max(shuffled[: i + 1]))
    tracks = {}
    with httpx.Client(base_url=url, timeout=60) as client:
        for name, order in (("in-order", range(len(chunks))), ("shuffled", shuffled)):
            started = time.perf_counter()
            for k in order:
                client.post(f"/v1/targets/{name}/fixes", json={"readings": chunks[k], "noise": 0.05}).raise_for_status()
            wall = time.perf_counter() - started
            fixes, after = {}, 0
            while page := client.get(f"/v1/targets/{name}/track", params={"after": after, "limit": 10000}).json():
                if not page["fixes"]:
                    break
                fixes.update((f["t"], f["position"]) for f in page["fixes"])
                after = page["next"]
            tracks[name] = fixes
            print(f"   {name}: {len(readings)} readings in {wall:.2f} s ({len(readings) / wall:,.0f} readings/s)")
    a, b = tracks["in-order"], tracks["shuffled"]
    difference = (
        max(max(abs(x - y) for x, y in zip(a[t], b[t], strict=True)) for t in a) if a.keys() == b.keys() else None
    )
    print(f"   {late} of {len(chunks)} batches arrived after a newer one; max |shuffled - in order| = {difference} m")


def ingest(
    server: Server,
    tmp: Path,
    duration: int,
    connections: int,
    label: str = "",
    base: float = 1765600000,
    healthz: bool = False,
) -> int:
    """Section 2; returns the readings acknowledged. `base`: the first batch's time (a later run on the same
    store needs a later one, or its readings are all repeats). `healthz`: also GET /healthz on one more
    connection meanwhile (from 1 s in to 1 s before the end), and say how long it waited."""
    url = server.url
    script = ingest_script(url, tmp / f"ingest-{url.rpartition(':')[2]}.lua", base)
    beside: dict[str, dict] = {}

    def poll() -> None:
        time.sleep(1)
        beside["healthz"] = wrk(f"{url}/healthz", duration - 2, 1, threads=1)

    poller = threading.Thread(target=poll)
    if healthz:
        poller.start()
    before = server.cpu_seconds()
    result = wrk(f"{url}/v1/targets", duration, connections, script)
    process, loop = (b - a for a, b in zip(before, server.cpu_seconds(), strict=True))
    if healthz:
        poller.join()
    print(
        f"2. ingest{label}, batches of {BATCH} at 5 % noise, 8 targets, SQLite, wrk -t2 -c{connections} "
        f"-d{duration}s: {result['rps'] * BATCH:,.0f} readings/s ({result['rps']:.1f} batches/s), p50 "
        f"{result['p50'] * 1e3:.1f} ms, "
        f"p99 {result['p99'] * 1e3:.1f} ms, non-2xx {result['non_2xx']} {result['socket_errors']}; "
        f"server CPU {process * 1e3 / result['requests']:.2f} ms a batch "
        f"(event loop {loop * 1e3 / result['requests']:.2f})",
        flush=True,
    )
    if healthz:
        h = beside["healthz"]
        print(
            f"   /healthz beside it, 1 connection: p50 {h['p50'] * 1e3:.2f} ms, p90 {h['p90'] * 1e3:.2f} ms, "
            f"p99 {h['p99'] * 1e3:.2f} ms, {h['rps']:,.0f} /s",
            flush=True,
        )
    return (result["requests"] - result["non_2xx"]) * BATCH


def ingest_at_once(checkouts: list[Checkout], tmp: Path, duration: int, connections: int, rounds: int) -> None:
    """Section 2 for several checkouts at the same time, each its own server and wrk, for `rounds` rounds:
    a slow spell of the machine falls on all alike, so their ratio holds where one after the other does not
    (two servers share the 2 cores, so this compares their CPU a batch, not what one gets alone)."""
    with ExitStack() as stack:
        servers = []
        for i, where in enumerate(checkouts):
            env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store{i}.sqlite3"}
            servers.append(stack.enter_context(serve(env, where)))
        for r in range(1, rounds + 1):
            got: dict[int, int] = {}

            def drive(i: int, server: Server, r: int = r, got: dict[int, int] = got) -> None:
                label, base = f" (round {r}, {checkouts[i].name})", 1765600000 + 1e7 * r
                got[i] = ingest(server, tmp, duration, connections, label, base)

            threads = [threading.Thread(target=drive, args=(i, server)) for i, server in enumerate(servers)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            ratios = ", ".join(f"{got[i] / got[0]:.3f}" for i in range(1, len(servers)))
            print(f"   round {r}: readings acknowledged, each against the first: {ratios}", flush=True)


def ingest_in_turn(
    servers: dict[str, Server], tmp: Path, duration: int, connections: int, rounds: int
) -> dict[str, list[float]]:
    """Section 2 for each of `servers` (by label, all started: ab.start), each alone in its turn: each round
    drives each of them, the order reversed every other round, so a slow spell of the machine falls on all
    alike. Each server's readings/s, round by round."""
    rates: dict[str, list[float]] = {label: [] for label in servers}
    for r in range(rounds):
        for label, server in list(servers.items())[:: 1 if r % 2 == 0 else -1]:
            base = 1765600000 + 1e7 * r  # later than the round before: none of its readings repeats one stored
            rates[label].append(
                ingest(server, tmp, duration, connections, f" ({label}, round {r + 1})", base) / duration
            )
    return rates


def in_turn_summary(rates: dict[str, list[float]]) -> list[str]:
    """A line per server: its median readings/s, and round by round its rate over the first server's
    in the same round, with the median of those ratios."""
    first = next(iter(rates.values()))
    lines = []
    for label, got in rates.items():
        ratios = [b / a for a, b in zip(first, got, strict=True)]
        lines.append(
            f"   {label}: median {statistics.median(got):,.0f} readings/s; over the first, round by round "
            f"{' / '.join(f'{x:.3f}' for x in ratios)}: median {statistics.median(ratios):.3f}"
        )
    return lines


def accuracy(url: str, seeds: int) -> None:
    """Section 1: the simulator's spiral, once per seed."""
    from efiln.clients.simulator import simulate  # the client program; only this section needs it

    print("1. spiral, 1.5 m/s, 10 Hz, 5 % noise (per-axis MAE, m)")
    maes = []
    for seed in range(seeds):
        r = simulate(
            url, f"spiral-{seed}", "spiral", 1.5, 10.0, 0.05, batch=BATCH, fast=True, seed=seed, log=lambda _: None
        )
        maes.append(r["filtered_mae"])
        print(f"   seed {seed}: raw {r['raw_mae']}  filtered {r['filtered_mae']}")
    print(f"   worst filtered over {seeds} seeds: {np.max(maes, axis=0).round(3).tolist()}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--duration", type=int, default=15)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--only", choices=["ingest"], help="run one section alone")
    checkout.add_option(parser, "the server (--only ingest; several: their ingests at the same time)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of ingests (at the same time, or in turn)")
    parser.add_argument("--in-turn", action="store_true", help="--only ingest: each server alone, in turn")
    parser.add_argument(
        "variants", nargs="*", default=[""], metavar="VARIANT", help="with --in-turn: a server's settings"
    )
    parser.add_argument(
        "--healthz", action="store_true", help="ingest alone: also poll /healthz meanwhile, and give its latency"
    )
    args = parser.parse_args(argv)
    if (args.checkout or args.in_turn) and args.only != "ingest":
        parser.error("--checkout and --in-turn run the ingest section: add --only ingest")
    if args.variants != [""] and not args.in_turn:
        parser.error("a VARIANT runs with --in-turn")
    if args.healthz and (args.in_turn or len(args.checkout or []) > 1):
        parser.error("--healthz polls a server that ingests alone: one server, not --in-turn")
    if args.healthz and args.duration < 3:
        parser.error("--healthz polls from 1 s in to 1 s before the end: --duration 3 or more")

    tmp = Path(tempfile.mkdtemp(prefix="efiln-tracking-"))
    env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3"}
    if args.in_turn:
        with ExitStack() as stack:
            servers = start(stack, args.checkout, args.variants, tmp)
            rates = ingest_in_turn(servers, tmp, args.duration, args.connections, args.rounds)
        print("\n".join(in_turn_summary(rates)))
    elif args.checkout and len(args.checkout) > 1:
        ingest_at_once(args.checkout, tmp, args.duration, args.connections, args.rounds)
    elif args.only == "ingest":
        with serve(env, (args.checkout or [None])[0]) as server:
            ingest(server, tmp, args.duration, args.connections, healthz=args.healthz)
    else:
        with serve(env) as server:
            accuracy(server.url, args.seeds)
            acknowledged = ingest(server, tmp, args.duration, args.connections)
            layout, domain = default_model(server.url)
            print("3. out of order: batches of 10, the spiral, each batch up to 3 s late")
            out_of_order(server.url, layout, domain)
            before = stored_raw(server.url)
        with serve(env) as server:
            after = stored_raw(server.url)
        print(
            f"4. restart: {acknowledged:,} readings acknowledged by wrk, {before:,} stored before the restart, "
            f"{after:,} after"
        )
    shutil.rmtree(tmp, ignore_errors=True)
