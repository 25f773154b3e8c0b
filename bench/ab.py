"""Two or more builds or settings of the service, side by side in one run.

    python bench/ab.py [--rounds 3] [--duration 6] [--rows 1] [--no-refine] [--healthz] VARIANT [VARIANT ...]

A VARIANT is space-separated KEY=VALUE pairs: EFILN_* settings and other
environment variables for that server, plus CHECKOUT=<dir> to run another
checkout's code (e.g. `git worktree add /tmp/base <commit>`); "" is this
checkout as it is. Every server starts first; then each round drives each of
them in turn with wrk (POST /v1/localize at --rows readings, and with
--healthz /healthz too), so a slow spell of the machine falls on all alike.
Prints each variant's median requests/s (and share of its own /healthz).

    git worktree add /tmp/base HEAD~3
    python bench/ab.py --healthz "CHECKOUT=/tmp/base" ""
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from contextlib import ExitStack
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from loadgen import post_script, serve, wrk  # noqa: E402

from efiln import physics  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="+")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=int, default=6, help="seconds per variant per case per round")
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--rows", type=int, default=1, help="readings per localize request")
    parser.add_argument("--no-refine", action="store_true", help='send "refine": false')
    parser.add_argument(
        "--healthz", action="store_true", help="also measure /healthz and give each variant's share of it"
    )
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="efiln-ab-"))
    layout, domain = physics.paper_layout(), physics.Domain()
    fields = physics.field(layout, domain.sample(args.rows, np.random.default_rng(0)))
    lua = post_script(tmp, "body", {"fields": fields, **({"refine": False} if args.no_refine else {})})

    localize = {variant: [] for variant in args.variants}
    healthz = {variant: [] for variant in args.variants}
    with ExitStack() as servers:  # every server is up before the first is measured
        urls = {}
        for i, variant in enumerate(args.variants):
            env = {"EFILN_DATABASE_URL": f"sqlite:///{tmp}/store{i}.sqlite3"}
            env.update(pair.split("=", 1) for pair in variant.split())
            checkout = Path(env.pop("CHECKOUT", ROOT))
            urls[variant], _ = servers.enter_context(serve(env, checkout=checkout))
        for _ in range(args.rounds):
            for variant, url in urls.items():
                if args.healthz:
                    healthz[variant].append(wrk(f"{url}/healthz", args.duration, args.connections)["rps"])
                localize[variant].append(wrk(f"{url}/v1/localize", args.duration, args.connections, lua)["rps"])

    print(
        f"POST /v1/localize, {args.rows} reading(s) a request{', refine false' if args.no_refine else ''}, wrk "
        f"-t2 -c{args.connections} -d{args.duration}s x {args.rounds} rounds"
    )
    for variant in args.variants:
        rps = localize[variant]
        line = f"{variant or '(this checkout)':40s} median {statistics.median(rps):9,.1f} req/s  rounds: " + ", ".join(
            f"{x:,.1f}" for x in rps
        )
        if args.healthz:
            shares = [a / b for a, b in zip(rps, healthz[variant], strict=False)]
            line += (
                f"  | share of its /healthz: median {statistics.median(shares):.0%} ("
                + ", ".join(f"{x:.0%}" for x in shares)
                + ")"
            )
        print(line)


if __name__ == "__main__":
    main()
