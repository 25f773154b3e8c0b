"""Depth aiding and the sensor noise floor: accuracy against the Bayes bound, coverage, the floor's flag.

    python -m bench depth_floor [--bundle models/efiln/2] [--seawater models/paper-seawater/1]
                                [--points 2000] [--tail-points 20000] [--seed 2027]

(a) Depth-aided, noise-free: the refined answers' 3-D error p99.9 and max,
    z given at its true value (and, for the record, with 0.05 m depth noise).
(b) 5 % relative noise, z given at its true value plus N(0, 0.05^2) m:
    per-axis MAE of the depth-aided answers against the depth-aided Bayes
    bound on the same readings and depths (posterior median summed on a fine
    grid, training/bayes.py) and against the answers without depth; 1- and
    2-sigma coverage per axis.
(c) The paper-seawater bundle at 1 % relative noise and a 1 uV/m floor:
    2-sigma coverage per axis in the domain, and readings from points where
    the field is below the floor (far outside the domain: inside it the
    field is 9 uV/m or more): the share flagged below-noise-floor and the
    share answered valid (must be 0).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from efiln import physics
from efiln.bundle import load_bundle
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound

ROOT = Path(__file__).resolve().parents[1]
Z_STD = 0.05  # m


def axes(values) -> str:
    return " / ".join(f"{v:.4f}" for v in values)


def shares(values) -> str:
    return " / ".join(f"{v:.1%}" for v in values)


def coverage(truth, fixes, k: float) -> np.ndarray:
    return np.mean(np.abs(fixes.positions - truth) <= k * fixes.std, axis=0)


def noise_free(localizer, bundle, count: int, rng) -> None:
    truth = bundle.domain.sample(count, rng)
    clean = physics.field(bundle.layout, truth)
    for label, z in (
        ("z true", truth[:, 2]),
        (f"z + N(0, {Z_STD}^2)", truth[:, 2] + Z_STD * rng.standard_normal(count)),
    ):
        fixes = localizer.localize(clean, refine=True, noise=0.0, z=z, z_std=Z_STD)
        err = np.linalg.norm(fixes.positions - truth, axis=1)
        print(
            f"(a) noise-free, depth-aided ({label}), {count:,} points: "
            f"3-D error p99.9 {np.percentile(err, 99.9):.2e} m, "
            f"max {err.max():.2e} m, not converged {sum('not-converged' in f for f in fixes.flags)}"
        )


def at_five_percent(localizer, bundle, count: int, rng) -> None:
    truth = bundle.domain.sample(count, rng)
    readings = physics.add_noise(physics.field(bundle.layout, truth), 0.05, rng)
    z = truth[:, 2] + Z_STD * rng.standard_normal(count)
    start = time.perf_counter()
    bound = np.array(bayes_bound(bundle.layout, bundle.domain, truth, readings, 0.05, z=z, z_std=Z_STD)["mae"])
    seconds = time.perf_counter() - start
    aided = localizer.localize(readings, refine=True, noise=0.05, z=z, z_std=Z_STD)
    alone = localizer.localize(readings, refine=True, noise=0.05)
    mae_aided = np.abs(aided.positions - truth).mean(axis=0)
    mae_alone = np.abs(alone.positions - truth).mean(axis=0)
    print(
        f"(b) 5 % noise, z + N(0, {Z_STD}^2) m, {count:,} paired points (bound: grid posterior median, {seconds:.0f} s)"
    )
    print(f"    depth-aided Bayes bound MAE x / y / z   {axes(bound)} m")
    print(f"    depth-aided MAE                         {axes(mae_aided)} m  ({axes(mae_aided / bound)} x bound)")
    print(f"    without depth MAE                       {axes(mae_alone)} m  ({axes(mae_alone / bound)} x bound)")
    print(f"    depth-aided coverage 1 sigma            {shares(coverage(truth, aided, 1))}")
    print(f"    depth-aided coverage 2 sigma            {shares(coverage(truth, aided, 2))}")
    print(f"    without depth coverage 2 sigma          {shares(coverage(truth, alone, 2))}")
    print(f"    depth-aided valid {aided.valid.mean():.1%}, without depth {alone.valid.mean():.1%}")


def seawater_floor(path: str, count: int, rng, level: float = 0.01, floor: float = 1e-6) -> None:
    bundle = load_bundle(path)
    localizer = Localizer.from_bundle(bundle)
    truth = bundle.domain.sample(count, rng)
    readings = physics.add_noise(physics.field(bundle.layout, truth), level, rng, floor)
    fixes = localizer.localize(readings, refine=True, noise=level, noise_floor=floor)
    z = truth[:, 2] + Z_STD * rng.standard_normal(count)
    aided = localizer.localize(readings, refine=True, noise=level, noise_floor=floor, z=z, z_std=Z_STD)
    print(f"(c) {path}, {level:.0%} relative noise, {floor:g} V/m floor, {count:,} points in the domain")
    print(f"    2-sigma coverage x / y / z              {shares(coverage(truth, fixes, 2))}")
    print(f"    1-sigma coverage x / y / z              {shares(coverage(truth, fixes, 1))}")
    print(f"    with depth: 2-sigma coverage            {shares(coverage(truth, aided, 2))}")
    print(f"    MAE x / y / z                           {axes(np.abs(fixes.positions - truth).mean(axis=0))} m")
    print(f"    flagged below-noise-floor {np.mean(['below-noise-floor' in f for f in fixes.flags]):.2%}")
    # Points where the true field is below the floor: far outside (a shell around the layout's centre).
    centre = np.mean(bundle.layout.positions, axis=0)
    direction = rng.standard_normal((40 * count, 3))
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    far = centre + direction * rng.uniform(200.0, 3000.0, (40 * count, 1))
    far = far[np.linalg.norm(physics.field(bundle.layout, far), axis=1) < floor][:count]
    weak = physics.add_noise(physics.field(bundle.layout, far), level, rng, floor)
    weak_fixes = localizer.localize(weak, refine=True, noise=level, noise_floor=floor)
    weak_aided = localizer.localize(weak, refine=True, noise=level, noise_floor=floor, z=far[:, 2], z_std=Z_STD)
    for label, f in (("", weak_fixes), (" (depth-aided)", weak_aided)):
        flagged = np.mean(["below-noise-floor" in flags for flags in f.flags])
        print(
            f"    {len(far):,} readings where |E| < floor{label}: flagged below-noise-floor {flagged:.2%}, "
            f"valid {int(f.valid.sum())} ({f.valid.mean():.2%}), in_domain {f.in_domain.mean():.2%}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=str(ROOT / "models/efiln/2"))
    parser.add_argument("--seawater", default=str(ROOT / "models/paper-seawater/1"))
    parser.add_argument("--points", type=int, default=2000)
    parser.add_argument("--tail-points", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=2027)
    args = parser.parse_args(argv)
    print("command: " + " ".join(sys.argv))
    rng = np.random.default_rng(args.seed)
    bundle = load_bundle(args.bundle)
    localizer = Localizer.from_bundle(bundle)
    print(f"bundle {args.bundle}, seed {args.seed}")
    noise_free(localizer, bundle, args.tail_points, rng)
    at_five_percent(localizer, bundle, args.points, rng)
    seawater_floor(args.seawater, args.points, rng)
