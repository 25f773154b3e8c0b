"""Process tuning for serving, in one place: malloc, the cyclic collector, BLAS threads.

Each knob is here because the service's load (large numpy temporaries in
worker threads, large JSON bodies parsed into many small objects, solvers
running two at a time) is not what the defaults assume; the measurements
behind them are in docs/benchmarks.md.
"""

from __future__ import annotations

import gc

from threadpoolctl import threadpool_limits


def tune_malloc(arenas: int = 2, mmap_threshold: int = 4 << 20, trim_threshold: int = 16 << 20) -> None:
    """Keep resident memory flat under mixed load, without paying for it in page faults (glibc only; elsewhere a no-op).

    glibc gives each allocating thread its own arena and raises its mmap
    threshold whenever a large block is freed, so the worker threads' large
    numpy temporaries stay resident. Two arenas and a fixed mmap threshold
    (larger blocks are mapped, and returned on free) keep memory flat; fixing
    that threshold also freezes the trim threshold at its small default, so a
    larger trim threshold keeps each arena's top from being handed back to the
    kernel and faulted in again on every request.

    The same settings go into the environment too: with EFILN_WORKERS > 1
    uvicorn spawns fresh worker processes, whose glibc reads them at start.
    """
    import ctypes
    import os

    os.environ.setdefault("MALLOC_ARENA_MAX", str(arenas))
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", str(mmap_threshold))
    os.environ.setdefault("MALLOC_TRIM_THRESHOLD_", str(trim_threshold))
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-8, arenas)  # M_ARENA_MAX
        libc.mallopt(-3, mmap_threshold)  # M_MMAP_THRESHOLD (fixing it also stops the adjustment)
        libc.mallopt(-1, trim_threshold)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


def tune_gc() -> None:
    """Once everything long-lived is loaded: freeze it and collect less often.

    The bundles live as long as the process, so the cyclic collector need not
    rescan them on every full collection; and a large body parses into tens of
    thousands of lists and floats, which at the default threshold would start
    a collection every 700 allocations.
    """
    gc.freeze()
    gc.set_threshold(50_000, 20, 20)


def limit_blas():
    """One BLAS thread per call; returns the limiter, whose restore_original_limits() undoes it.

    Large requests are solved a few at a time in worker threads, and each runs
    faster on its own core than all of them on a shared BLAS pool.
    """
    return threadpool_limits(1, user_api="blas")
