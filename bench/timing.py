"""In-process timing shared by the benches: cases interleaved, so a slow spell of the machine falls on all."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def interleaved(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Seconds per call of each case, `repeats` times, one round of every case after another, after one
    call of each to warm up (compiling included)."""
    for run in cases.values():
        run()
    seconds: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, run in cases.items():
            start = time.perf_counter()
            run()
            seconds[name].append(time.perf_counter() - start)
    return seconds


def repeated(function: Callable[[], object], calls: int) -> Callable[[], None]:
    """`function` called `calls` times: one case of `interleaved` for a call too short to time alone."""

    def run() -> None:
        for _ in range(calls):
            function()

    return run


def per_call(seconds: list[float], calls: int) -> float:
    """Seconds a call: the median of a `repeated` case's rounds over its calls."""
    return statistics.median(seconds) / calls
