"""Which tanh the network serves with: numpy's own against the exp and rational forms, side by side in one run.

    python -m bench tanh [BUNDLE] [--repeats 9]

1. The activation alone, on (rows, 64) arrays of float32 and float64: np.tanh
   against efiln.activations.exp_tanh (1 - 2 / (exp(2x) + 1), a compiled loop)
   and, for float32, efiln.activations.rational_tanh (a ratio of polynomials, the
   form float32 is served with); and whether `tanh` serves float64 with
   numpy's own on this CPU (efiln.activations.SIMD_TANH, from numpy's dispatch report).
2. The Localizer at 5 % noise stated (the amortized head: float64
   activations) at batch 1, 8, 100 and 10,000, served once with each tanh for
   float64, interleaved.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from bench.timing import interleaved, per_call, repeated
from efiln import activations, physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer

ROOT = Path(__file__).resolve().parents[1]


def served_by(simd: frozenset[str], run: Callable[[], None]) -> Callable[[], None]:
    """`run` with np.tanh serving the dtypes `simd` (tanh() reads SIMD_TANH at each call)."""

    def with_simd() -> None:
        activations.SIMD_TANH = simd
        run()

    return with_simd


def alone(repeats: int) -> None:
    print(
        f"1. the activation alone, µs a call (median of {repeats}); served by np.tanh: {sorted(activations.SIMD_TANH)}"
    )
    rng = np.random.default_rng(0)
    for rows in (1, 8, 100, 2048):
        for dtype in (np.float32, np.float64):
            x = rng.uniform(-3, 3, (rows, 64)).astype(dtype)
            calls = max(1, 20_000 // rows)
            cases = {"np.tanh": partial(np.tanh, x), "exp form": partial(activations.exp_tanh, x)}
            if dtype == np.float32:
                cases["rational"] = partial(activations.rational_tanh, x)
            seconds = interleaved({name: repeated(form, calls) for name, form in cases.items()}, repeats)
            line = "   ".join(f"{name} {per_call(seconds[name], calls) * 1e6:9.1f}" for name in cases)
            print(f"   ({rows:5d}, 64) {np.dtype(dtype).name:8s} {line}")


def localizer(path: Path, repeats: int) -> None:
    bundle = load_bundle(path)
    located = Localizer.from_bundle(bundle)
    print(f"2. {path}, 5 % noise stated, ms a call (median of {repeats}): float64 activations by each form")
    served = activations.SIMD_TANH
    rng = np.random.default_rng(1)
    try:
        for batch in (1, 8, 100, 10_000):
            fields = physics.add_noise(physics.field(bundle.layout, bundle.domain.sample(batch, rng)), 0.05, rng)
            calls = max(1, 2_000 // batch)
            call = partial(located.localize, fields, refine=True, noise=0.05)
            cases = {
                "np": served_by(served | {"d"}, repeated(call, calls)),
                "exp": served_by(served - {"d"}, repeated(call, calls)),
            }
            seconds = interleaved(cases, repeats)
            a, b = (per_call(seconds[k], calls) * 1e3 for k in ("np", "exp"))
            print(f"   batch {batch:6d}: np.tanh {a:9.3f}   exp form {b:9.3f}   np / exp {a / b:5.2f}")
    finally:
        activations.SIMD_TANH = served


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle", nargs="?", help="a bundle with an amortized head (default: the newest under models/)")
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args(argv)
    alone(args.repeats)
    if args.bundle:
        localizer(Path(args.bundle), args.repeats)
        return
    headed = [path for path in find_bundles(ROOT / "models") if load_bundle(path).amortized is not None]
    if not headed:
        parser.error("no bundle under models/ has an amortized head: name one")
    localizer(headed[-1], args.repeats)
