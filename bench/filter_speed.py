"""The tracking filter's speed alone: `TrackFilter.run` over runs of 100 readings.

    python bench/filter_speed.py [--rounds 3] [--checkout DIR ...]

The paper's spiral flown at 1.5 m/s, read at 10 Hz with 5 % noise, fed to
one filter in runs of 100 fixes as ingest feeds it (`efiln.tracking.Readings`:
an update on each reading), after a first run to compile. Per round, the
median over the spiral's runs of the microseconds a run takes, best of 5
passes. With several --checkout, each round times every checkout once, in
turn, in a process of its own (that checkout's code): an A/B on one machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from loadgen import in_checkout

ROOT = Path(__file__).resolve().parents[1]
RUN = 100


def measure() -> float:
    """This process's code (PYTHONPATH): microseconds a run of RUN fixes, median over the spiral, best of 5."""
    import numpy as np

    from efiln import layouts, physics, tracking, trajectories

    layout, domain = layouts.paper()
    times, truth = trajectories.fly(trajectories.spiral, domain, 1.5, 10.0)
    rng = np.random.default_rng(0)
    fields = physics.add_noise(physics.field(layout, truth), 0.05, rng)
    positions = truth + rng.normal(0.0, 1.0, truth.shape)
    covs = np.tile(np.eye(3), (len(truth), 1, 1))

    def readings(a: int, b: int) -> tracking.Readings:
        k = b - a
        none = np.full(k, np.nan)
        return tracking.Readings(layout, fields[a:b], np.full(k, 0.05), np.zeros(k), none, none.copy())

    tracking.TrackFilter().run(times[:RUN], positions[:RUN], covs[:RUN], readings(0, RUN))  # compile
    passes = []
    for _ in range(5):
        f, spans = tracking.TrackFilter(), []
        for a in range(0, len(times) - RUN, RUN):
            start = time.perf_counter()
            f.run(times[a : a + RUN], positions[a : a + RUN], covs[a : a + RUN], readings(a, a + RUN))
            spans.append(time.perf_counter() - start)
        passes.append(float(np.median(spans)))
    return min(passes) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--checkout", type=Path, action="append", help="a checkout's code (repeat: A/B)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure()))
        return
    checkouts = args.checkout or [ROOT]
    print(f"µs a run of {RUN} fixes (median over the spiral, best of 5)")
    for round_ in range(1, args.rounds + 1):
        cells = []
        for checkout in checkouts:
            cells.append(f"{checkout.resolve().name}: {in_checkout(__file__, checkout):.0f}")
        print(f"round {round_}: " + ", ".join(cells), flush=True)


if __name__ == "__main__":
    main()
