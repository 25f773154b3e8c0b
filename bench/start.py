"""How long `efiln serve` takes to be ready, with the compiled loops' disk cache and without, side by side.

    python -m bench start [--rounds 2] [--checkout DIR ...]

Each round starts `efiln serve` (one uvicorn worker) three ways and reports
the seconds from the process's start to /readyz answering 200, and the
process's CPU seconds by then:
- with the disk cache (efiln.jit; the first start after an edit of the core
  fills it), on a fresh SQLite store, which it migrates;
- the same on a store that an earlier start migrated: a restart, as a
  deployment's are;
- with EFILN_JIT_CACHE=0 (every loop compiled at start), on a fresh store.
With `--checkout DIR` (repeatable, '.' this working tree), each checkout's
server in turn within every round, on stores of its own.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench import checkout
from bench.checkout import Checkout
from bench.loadgen import serve

ROOT = Path(__file__).resolve().parents[1]
WAYS = ("with the disk cache", "a restart on its store", "compiling at start")


def ready_s(extra: dict[str, str], where: Checkout | None = None, store: Path | None = None) -> tuple[float, float]:
    """Seconds to /readyz 200 and the server's CPU seconds by then, on `store` (default: a fresh one)."""
    store = store or Path(tempfile.mkdtemp(prefix="efiln-start-")) / "s.db"
    env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{store}", **extra}
    with serve(env, where) as server:
        return server.ready_s, server.cpu_seconds()[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    checkout.add_option(parser, "the servers")
    args = parser.parse_args(argv)
    wheres: list[Checkout | None] = args.checkout or [None]
    stores = [Path(tempfile.mkdtemp(prefix="efiln-start-")) / "s.db" for _ in wheres]
    for where, store in zip(wheres, stores, strict=True):
        ready_s({}, where, store)  # the cache filled, if an edit emptied it; the store migrated
    found: dict[tuple[int, str], list[tuple[float, float]]] = {(i, way): [] for i in range(len(wheres)) for way in WAYS}
    for _ in range(args.rounds):
        for i, where in enumerate(wheres):
            found[(i, WAYS[0])].append(ready_s({}, where))
            found[(i, WAYS[1])].append(ready_s({}, where, stores[i]))
            found[(i, WAYS[2])].append(ready_s({"EFILN_JIT_CACHE": "0"}, where))
    print("start: efiln serve to /readyz 200, seconds per round (the server's CPU seconds by then)")
    for i, where in enumerate(wheres):
        if len(wheres) > 1:
            print(f" {where.name if where else 'this tree'}:")
        for way in WAYS:
            runs = ", ".join(f"{s:.2f} ({cpu:.2f})" for s, cpu in found[(i, way)])
            print(f"  {way + ':':<26}{runs}")


if __name__ == "__main__":
    main()
