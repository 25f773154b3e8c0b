"""`python -m efiln.service.warm [--part solver|tracking]`: compile every loop the service runs into the
disk cache, and exit.

The serving image runs it at build (Dockerfile), so that a container loads the compiled loops instead of
compiling them at each start (efiln.jit: a cache folder the container cannot write is used through a
copy); the test suite runs it before its workers start (tests/conftest.py), so they and the servers they
start load the loops instead of each compiling them. It warms the default bundle of EFILN_MODELS_DIR as
the service's start does. Without --part, the parts compile side by side in processes of their own where
there is more than one CPU: numba compiles holding the GIL. numba writes each cache file whole (a
temporary file, renamed), so a function both parts compile at once is kept once; at worst an index
written by both loses one signature, which is compiled again when first used.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from efiln import jit
from efiln.service.registry import WARM_PARTS, Registry
from efiln.service.settings import get_settings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", action="append", choices=WARM_PARTS, help="what to compile (default: all)")
    parts = tuple(parser.parse_args(argv).part or WARM_PARTS)
    if jit.CACHE_DIR is None:
        print("efiln warm: no cache folder (EFILN_JIT_CACHE=0, or none can be written): nothing kept", file=sys.stderr)
        return 1
    start = time.perf_counter()
    if len(parts) > 1 and (os.cpu_count() or 1) > 1:
        command = [sys.executable, "-m", "efiln.service.warm", "--part"]
        runs = [subprocess.Popen([*command, part]) for part in parts]
        if any([run.wait() for run in runs]):  # every part waited for, even after one has failed
            return 1
    else:
        settings = get_settings()
        registry = Registry.scan(settings.models_dir, settings.default_model, valid_max_std=settings.valid_max_std)
        registry.warm(parts)
    print(f"efiln warm: {', '.join(parts)} compiled in {time.perf_counter() - start:.0f} s into {jit.CACHE_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
