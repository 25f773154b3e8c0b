"""In-process timing shared by the benches: cases interleaved, so a slow spell of the machine falls on all."""

from __future__ import annotations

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
