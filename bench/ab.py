"""Builds or settings of the service side by side in one run: POST /v1/localize under wrk.

    python -m bench ab [--checkout DIR ...] [--rounds 3] [--duration 6] [--rows 1] [--no-refine] [--healthz]
                       [VARIANT ...]

A server runs for every checkout (--checkout, repeatable; default this
working tree as installed) and every VARIANT: space-separated KEY=VALUE
pairs, EFILN_* settings and other environment variables for that server
("" for none, the default); every server serves this working tree's
models/. Every server starts first; then each round drives each of them in
turn with wrk (POST /v1/localize at --rows readings, and with --healthz
/healthz too), so a slow spell of the machine falls on all alike. Prints
each server's median requests/s (and its share of its own /healthz).

    git worktree add /tmp/before HEAD~3
    python -m bench ab --healthz --checkout /tmp/before --checkout .
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from bench import checkout
from bench.loadgen import Server, post_script, serve, wrk
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]


def settings(variant: str) -> dict[str, str]:
    pairs = dict(pair.split("=", 1) for pair in variant.split())
    if "CHECKOUT" in pairs:
        raise SystemExit(f"{variant!r}: another checkout's code runs with --checkout DIR")
    return pairs


def start(servers: ExitStack, checkouts: list | None, variants: list[str], tmp: Path) -> dict[str, Server]:
    """A server for every checkout (None: this working tree, as installed) and every VARIANT, each on a
    SQLite store of its own under tmp, all up before this returns; by label ("checkout: variant")."""
    started = {}
    for i, (where, variant) in enumerate((c, v) for c in checkouts or [None] for v in variants):
        label = f"{where.name if where else 'installed'}: {variant or '(as configured)'}"
        store = f"sqlite:///{tmp}/store{i}.sqlite3"
        env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": store, **settings(variant)}
        started[label] = servers.enter_context(serve(env, where))
    return started


def report(rows: int, args: argparse.Namespace, localize: dict[str, list[float]], healthz: dict[str, list[float]]):
    print(
        f"POST /v1/localize, {rows} reading(s) a request{', refine false' if args.no_refine else ''}, wrk "
        f"-t2 -c{args.connections} -d{args.duration}s x {args.rounds} rounds"
    )
    for label, rps in localize.items():
        line = f"{label:40s} median {statistics.median(rps):9,.1f} req/s  rounds: "
        line += ", ".join(f"{x:,.1f}" for x in rps)
        if args.healthz:
            shares = [a / b for a, b in zip(rps, healthz[label], strict=True)]
            line += f"  | share of its /healthz: median {statistics.median(shares):.0%} ("
            line += ", ".join(f"{x:.0%}" for x in shares) + ")"
        print(line)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="*", default=[""], metavar="VARIANT")
    checkout.add_option(parser, "a server")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=int, default=6, help="seconds per server per case per round")
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--rows", type=int, default=1, help="readings per localize request")
    parser.add_argument("--no-refine", action="store_true", help='send "refine": false')
    parser.add_argument("--healthz", action="store_true", help="also measure /healthz and each server's share of it")
    args = parser.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="efiln-ab-"))
    fields = physics.field(physics.paper_layout(), physics.Domain().sample(args.rows, np.random.default_rng(0)))
    lua = post_script(tmp, "body", {"fields": fields, **({"refine": False} if args.no_refine else {})})
    with ExitStack() as servers:  # every server is up before the first is measured
        urls = {label: server.url for label, server in start(servers, args.checkout, args.variants, tmp).items()}
        localize: dict[str, list[float]] = {label: [] for label in urls}
        healthz: dict[str, list[float]] = {label: [] for label in urls}
        for _ in range(args.rounds):
            for label, url in urls.items():
                if args.healthz:
                    healthz[label].append(wrk(f"{url}/healthz", args.duration, args.connections)["rps"])
                localize[label].append(wrk(f"{url}/v1/localize", args.duration, args.connections, lua)["rps"])
    report(args.rows, args, localize, healthz)
