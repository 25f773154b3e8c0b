"""Throughput of the localizer in one process, side by side in one run.

    python -m bench solver [BUNDLE] [--batch 10000] [--repeats 7]

Prints readings/s for the network alone, network + refinement noise-free, and
network + refinement with 5 % noise stated (root, then posterior median), on
the same readings, interleaved so machine noise hits them alike. A bundle
with an amortized posterior head answers the 5 % case through it (the
default path); the sampling path is then timed beside it, and the share of
rows each took is printed.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import numpy as np

from bench.timing import interleaved
from efiln import physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle", nargs="?", help="bundle folder (default: newest under models/)")
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    path = args.bundle or find_bundles(ROOT / "models")[-1]
    bundle = load_bundle(path)
    localizer = Localizer.from_bundle(bundle)
    rng = np.random.default_rng(0)
    truth = bundle.domain.sample(args.batch, rng)
    clean = physics.field(bundle.layout, truth)
    noisy = physics.add_noise(clean, 0.05, rng)
    cases = {
        "network alone": lambda: localizer.localize(clean, refine=False, noise=0.0),
        "network + refine, noise-free": lambda: localizer.localize(clean, refine=True, noise=0.0),
        "network + refine, 5 % noise stated": lambda: localizer.localize(noisy, refine=True, noise=0.05),
    }
    if bundle.amortized is not None:
        cases["sampling path, 5 % noise stated"] = lambda: localizer.localize(
            noisy, refine=True, noise=0.05, amortized=False
        )
    seconds = interleaved(cases, args.repeats)
    base = statistics.median(seconds["network alone"])
    print(f"bundle {path}, batch {args.batch}, median of {args.repeats}")
    print(f"{'case':40s} {'readings/s':>12s} {'ms/batch':>9s} {'x network':>10s}")
    for name, times in seconds.items():
        t = statistics.median(times)
        print(f"{name:40s} {args.batch / t:12,.0f} {t * 1e3:9.1f} {t / base:10.1f}")
    paths = np.array(localizer.localize(noisy, refine=True, noise=0.05).posterior)
    print("5 % noise stated, rows by path: " + ", ".join(f"{p} {np.mean(paths == p):.2%}" for p in sorted(set(paths))))
