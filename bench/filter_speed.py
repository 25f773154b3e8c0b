"""The tracking filter's speed alone: `TrackFilter.run` over runs of 100 readings.

    python -m bench filter_speed [--rounds 3] [--checkout DIR ...]

The paper's spiral flown at 1.5 m/s, read at 10 Hz with 5 % noise, fed to
one filter in runs of 100 fixes as ingest feeds it (`efiln.tracking.Readings`:
an update on each reading), after a first run to compile. Per round, the
median over the spiral's runs of the microseconds a run takes, best of 5
passes. With --checkout (repeat it: an A/B on one machine), each round times
every checkout once, in turn, in a process of its own running that
checkout's code; without, this process times the installed code.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import checkout
from efiln import layouts, physics, tracking, trajectories

RUN = 100


def measure() -> float:
    """This process's code: microseconds a run of RUN fixes, median over the spiral, best of 5."""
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    checkout.add_option(parser, "the filter")
    args = parser.parse_args(argv)
    print(f"µs a run of {RUN} fixes (median over the spiral, best of 5)")
    for round_ in range(1, args.rounds + 1):
        if args.checkout:
            cells = [f"{c.name}: {checkout.call(c, 'bench.filter_speed:measure'):.0f}" for c in args.checkout]
        else:
            cells = [f"installed: {measure():.0f}"]
        print(f"round {round_}: " + ", ".join(cells), flush=True)
