"""The service over loopback, measured by wrk, baselines in the same run.

    python -m bench service [--duration 8] [--rounds 3] [--connections 8] [--models models]

Starts `efiln serve` (one uvicorn worker) on a free port, waits for /readyz,
then drives it with wrk (Debian's `wrk` package): /healthz as the baseline,
/v1/localize at batch 1, and at batch 10,000 with and without refinement and
with 5 % noise stated (the default model's amortized head where it has one,
else the sampler; the answers' posterior_path says which).
The cases run in turn, round after round, so a slow spell of the machine
falls on every case alike; each round's batch-1 share of /healthz is taken
from that round's own pair. Prints, per case, the median over rounds of
requests/s, readings/s and latency percentiles, then the shares per round.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import httpx
import numpy as np

from bench.loadgen import default_model, post_script, serve, wrk
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]
BIG = 10_000


def cases(url: str, tmp: Path) -> tuple[list[tuple[str, int, str, Path | None]], dict[str, float]]:
    """The cases (name, readings a request, URL, wrk script), and the share of rows by posterior path of
    the noisy batch."""
    layout, domain = default_model(url)
    rng = np.random.default_rng(0)
    noisy = physics.add_noise(physics.field(layout, domain.sample(BIG, rng)), 0.05, rng)
    paths = httpx.post(f"{url}/v1/localize", json={"fields": noisy.tolist(), "noise": 0.05}, timeout=60).json()
    path_shares = {p: paths["posterior_path"].count(p) / len(noisy) for p in sorted(set(paths["posterior_path"]))}

    def script(name: str, rows: int, **extra) -> Path:
        return post_script(tmp, name, {"fields": physics.field(layout, domain.sample(rows, rng)), **extra})

    localize = f"{url}/v1/localize"
    return [
        ("GET /healthz", 0, f"{url}/healthz", None),
        ("localize batch 1", 1, localize, script("one", 1)),
        ("localize batch 1, 5 % noise", 1, localize, script("one_noisy", 1, noise=0.05)),
        ("localize batch 10,000, refine false", BIG, localize, script("big_raw", BIG, refine=False)),
        ("localize batch 10,000, refined", BIG, localize, script("big", BIG)),
        (
            "localize batch 10,000, 5 % noise",
            BIG,
            localize,
            post_script(tmp, "big_noisy", {"fields": noisy, "noise": 0.05}),
        ),
    ], path_shares


def table(runs: dict[str, list[dict]]) -> None:
    print(
        f"{'case (median of rounds)':38s} {'req/s':>9s} {'readings/s':>11s} {'p50 ms':>8s} {'p99 ms':>8s} "
        f"{'errors':>7s}"
    )
    for name, rs in runs.items():
        rps, p50, p99 = (float(np.median([r[k] for r in rs])) for k in ("rps", "p50", "p99"))
        rows = rs[0]["rows"]
        readings = f"{rps * rows:,.0f}" if rows else "-"
        errors = sum(r["non_2xx"] for r in rs)
        print(
            f"{name:38s} {rps:9,.0f} {readings:>11s} {p50 * 1e3:8.2f} {p99 * 1e3:8.2f} {errors:7d} "
            f"{' '.join(filter(None, (r['socket_errors'] for r in rs)))}"
        )


def shares(runs: dict[str, list[dict]], path_shares: dict[str, float]) -> None:
    def ratio(case: str, base: str) -> list[float]:
        """Each round's throughput of `case` over that round's `base`."""
        return [one["rps"] / other["rps"] for one, other in zip(runs[case], runs[base], strict=True)]

    batch_one = ratio("localize batch 1", "GET /healthz")
    print(
        "batch-1 localize throughput / healthz throughput, per round: "
        + ", ".join(f"{s:.0%}" for s in batch_one)
        + f"; median {np.median(batch_one):.0%}"
    )
    for name in ("localize batch 10,000, refine false", "localize batch 10,000, refined"):
        print(f"{name} readings/s per round: " + ", ".join(f"{r['rps'] * r['rows']:,.0f}" for r in runs[name]))
    noisy = ratio("localize batch 10,000, 5 % noise", "localize batch 10,000, refine false")
    print(
        "batch 10,000 with 5 % noise / refine false, per round: "
        + ", ".join(f"{r:.2f}" for r in noisy)
        + f"; median {np.median(noisy):.2f}; rows by path: "
        + ", ".join(f"{p} {s:.1%}" for p, s in path_shares.items())
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=8, help="seconds per case per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--models", default=str(ROOT / "models"))
    args = parser.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="efiln-bench-"))
    env = {"EFILN_MODELS_DIR": args.models, "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3"}
    with serve(env) as server:
        todo, path_shares = cases(server.url, tmp)
        runs: dict[str, list[dict]] = {name: [] for name, *_ in todo}
        for _ in range(args.rounds):
            for name, rows, target, lua in todo:
                runs[name].append(wrk(target, args.duration, args.connections, lua) | {"rows": rows})
    print(
        f"one uvicorn worker, loopback, wrk -t2 -c{args.connections} -d{args.duration}s x {args.rounds} "
        f"rounds; ready after {server.ready_s:.1f} s"
    )
    table(runs)
    shares(runs, path_shares)
    shutil.rmtree(tmp, ignore_errors=True)
