"""Small batches through the network: the stacked loop against mlp()'s matmuls, side by side in one run.

    python -m bench stack [BUNDLE] [--repeats 9]

1. The network alone, µs a call, by rows: efiln.network.Stack.run (one
   compiled loop) against mlp() (a matmul and a ufunc a layer), for the
   bundle's first guess (float32) and its amortized head (float64), and the
   largest difference between them. run_chunked takes the loop up to
   efiln.network.SMALL_ROWS rows.
2. The Localizer, µs a call, at batch 1, 4, 8 and 16, noise-free and at 5 %
   noise stated (the amortized head), served with the loop and without it,
   interleaved.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path

import numpy as np

from bench.timing import interleaved, per_call, repeated
from efiln import network, physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer

ROOT = Path(__file__).resolve().parents[1]


def microseconds(seconds: list[float], calls: int) -> float:
    return per_call(seconds, calls) * 1e6


def networks(located: Localizer, fields: np.ndarray, repeats: int) -> None:
    print(f"1. the network alone, µs a call (median of {repeats}); the loop serves up to {network.SMALL_ROWS} rows")
    nets = {"first guess": (located.predictor, located.predictor.normalized_features)}
    if located.amortized is not None:
        nets["amortized head"] = (located.amortized, partial(located.amortized.inputs, noise=0.05))
    for label, (net, inputs) in nets.items():
        if net.stack is None:
            print(f"   {label}: no stacked loop for this network")
            continue
        dtype = net.layers[0][0].dtype
        for rows in (1, 2, 4, 8, 16, 32):
            x = inputs(fields[:rows]).astype(dtype)
            calls = max(1, 4_000 // rows)
            cases = {
                "loop": repeated(partial(net.stack.run, x), calls),
                "mlp": repeated(partial(network.mlp, x, net.layers, net.activation), calls),
            }
            seconds = interleaved(cases, repeats)
            a, b = (microseconds(seconds[k], calls) for k in ("loop", "mlp"))
            gap = np.abs(net.stack.run(x) - network.mlp(x, net.layers, net.activation)).max()
            print(
                f"   {label:14s} {dtype.name:7s} rows {rows:3d}: loop {a:7.1f}   mlp {b:7.1f}   mlp / loop "
                f"{b / a:5.2f}   largest difference {gap:.1e}"
            )


def localizer(located: Localizer, fields: np.ndarray, repeats: int) -> None:
    print(f"2. the Localizer, µs a call (median of {repeats}), served with the loop and without it")
    stacks = located.predictor.stack, located.amortized.stack if located.amortized is not None else None

    def served(with_loop: bool, call):
        def run() -> None:
            located.predictor.stack = stacks[0] if with_loop else None
            if located.amortized is not None:
                located.amortized.stack = stacks[1] if with_loop else None
            call()

        return run

    try:
        for noise in (0.0, 0.05):
            for batch in (1, 4, 8, 16):
                calls = max(1, 2_000 // batch)
                call = repeated(partial(located.localize, fields[:batch], refine=True, noise=noise), calls)
                seconds = interleaved({"loop": served(True, call), "mlp": served(False, call)}, repeats)
                a, b = (microseconds(seconds[k], calls) for k in ("loop", "mlp"))
                print(f"   noise {noise:4.2f} batch {batch:3d}: loop {a:8.1f}   mlp {b:8.1f}   mlp / loop {b / a:5.2f}")
    finally:
        located.predictor.stack = stacks[0]
        if located.amortized is not None:
            located.amortized.stack = stacks[1]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle", nargs="?", help="a bundle (default: the newest under models/ with an amortized head)")
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args(argv)
    headed = [path for path in find_bundles(ROOT / "models") if load_bundle(path).amortized is not None]
    path = Path(args.bundle) if args.bundle else (headed or find_bundles(ROOT / "models"))[-1]
    bundle = load_bundle(path)
    located = Localizer.from_bundle(bundle)
    rng = np.random.default_rng(2)
    fields = physics.add_noise(physics.field(bundle.layout, bundle.domain.sample(32, rng)), 0.05, rng)
    print(path)
    networks(located, fields, args.repeats)
    localizer(located, fields, args.repeats)
