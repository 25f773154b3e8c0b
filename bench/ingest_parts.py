"""Where an ingest batch's time goes, in process, one thread, no HTTP.

    python bench/ingest_parts.py [--batches 300] [--rounds 3] [--checkout DIR ...]

Each batch is what bench/tracking.py's wrk posts (100 readings, 5 % noise
stated, 8 targets in turn, fresh times), taken through what the ingest route
calls: `tracks.localize`, the batch planned (`Store.plan_ahead`: the filter
and the rows, in a read transaction; the route does this on the event loop),
then written (`Store.write`) into a fresh SQLite store (one writer, so each
batch is its own group commit: one fsync; since the store's writer thread,
the write is handed to that thread and waited for), then the answer built and
encoded. A checkout from before plan_ahead times its `tracks.record` as the
write (plan 0). Per part: the 10th percentile and the median over the
batches, after 20 to warm up; the calling thread's CPU time a batch, and the
process's (every thread's: the writer thread's too). With
several --checkout, each round runs every checkout once, in turn, in a
process of its own (that checkout's code): an A/B on one machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from loadgen import in_checkout

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("localize", "plan", "write", "answer built", "answer encoded", "total", "thread CPU", "process CPU")
WARM = 20


def measure(batches: int) -> dict[str, list[float]]:
    """This process's code (PYTHONPATH), timed: seconds per part per batch."""
    import numpy as np

    from efiln import physics
    from efiln.service import tracks, tuning
    from efiln.service.body import answer
    from efiln.service.registry import Registry
    from efiln.service.routes.targets import localizers
    from efiln.service.settings import Settings
    from efiln.service.store import Store
    from efiln.tracking import warm

    checkout = Path(os.environ.get("PYTHONPATH", ROOT))
    settings = Settings(models_dir=str(checkout / "models"))
    registry = Registry.scan(checkout / "models", settings.default_model)
    served = registry.resolve(settings.default_model)
    store = Store(f"sqlite:///{tempfile.mkdtemp(prefix='efiln-parts-')}/store.sqlite3")
    store.ensure_schema()
    warm(served.localizer.layout)
    tuning.tune_gc()  # as the service does once loaded
    blas = tuning.limit_blas()
    rng = np.random.default_rng(0)
    domain = served.localizer.domain
    fields = physics.add_noise(physics.field(served.localizer.layout, domain.sample(100, rng)), 0.05, rng)
    params, others = settings.filter_params, localizers(registry)
    out: dict[str, list[float]] = {part: [] for part in PARTS}
    for i in range(batches):
        times = 1765600000.0 + i * 10 + 0.1 * np.arange(1, 101)
        cpu, process, start = time.thread_time(), time.process_time(), time.perf_counter()
        localized = tracks.localize(served, times, fields, 0.05)
        localized_at = time.perf_counter()
        target = f"bench-{i % 8}"
        if hasattr(store, "plan_ahead"):  # the route's two steps: on the event loop, then the writer's
            r = tracks.recording(params, target, localized, settings.track_reorder_s, others)
            ahead = store.plan_ahead(target, r.first_t, r.last_t, r.plan)
            planned_at = time.perf_counter()
            result = r.ingested(store.write(target, r.first_t, r.last_t, r.plan, ahead))
        else:  # a checkout from before plan_ahead: the whole record is the write
            planned_at = time.perf_counter()
            result = tracks.record(store, params, target, localized, settings.track_reorder_s, others)
        recorded_at = time.perf_counter()
        content = result.to_json(settings)
        built_at = time.perf_counter()
        answer(content, status_code=201)
        end = time.perf_counter()
        if i >= WARM:
            spans = (
                localized_at - start,
                planned_at - localized_at,
                recorded_at - planned_at,
                built_at - recorded_at,
                end - built_at,
            )
            cpus = (time.thread_time() - cpu, time.process_time() - process)
            for part, value in zip(PARTS, (*spans, end - start, *cpus), strict=True):
                out[part].append(value)
    blas.restore_original_limits()
    return out


def summary(values: list[float]) -> str:
    ordered = sorted(values)
    return f"{ordered[len(ordered) // 10] * 1e3:6.2f} / {statistics.median(ordered) * 1e3:6.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--checkout", type=Path, action="append", help="a checkout's code (repeat: A/B)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.batches)))
        return
    checkouts = args.checkout or [ROOT]
    print(f"ms a batch of 100, p10 / median over {args.batches - WARM} batches")
    print(f"{'round':5s} {'checkout':24s} " + " ".join(f"{part:>15s}" for part in PARTS))
    for round_ in range(1, args.rounds + 1):
        for checkout in checkouts:
            result = in_checkout(__file__, checkout, "--batches", str(args.batches), env={"EFILN_LOG_LEVEL": "warning"})
            cells = " ".join(f"{summary(result[part]):>15s}" for part in PARTS)
            print(f"{round_:<5d} {checkout.resolve().name[:24]:24s} {cells}", flush=True)


if __name__ == "__main__":
    main()
