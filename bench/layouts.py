"""Layouts compared on the same fresh points: what the trained bundles answer.

    python -m bench layouts [--points 20000] [--noise 0.05] [BUNDLE ...]

For every bundle (default: the newest of each name under models/), the same
fresh points of the shared domain are read with that bundle's own layout and
the paper's noise model (the same random draws for every layout), localized
by the Localizer (refined, posterior at the stated noise), and scored: 3-D
error percentiles, per-axis MAE, the Cramer-Rao 3-D bound's p95 on the same
points, the share flagged unobservable; and, noise-free, the refined
answers' 99.9th-percentile and largest 3-D error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from efiln import physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer
from efiln.uncertainty import fisher_covariance

ROOT = Path(__file__).resolve().parents[1]


def newest_of_each(models: Path) -> list[Path]:
    newest = {}
    for path in find_bundles(models):
        newest[path.parent.name] = path  # find_bundles sorts by name, then version
    return list(newest.values())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundles", nargs="*")
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args(argv)
    paths = [Path(b) for b in args.bundles] or newest_of_each(ROOT / "models")
    bundles = [load_bundle(p) for p in paths]
    domains = {b.domain for b in bundles}
    if len(domains) != 1:
        sys.exit(f"the bundles must share one domain to be compared on the same points; got {domains}")
    domain = domains.pop()
    truth = domain.sample(args.points, np.random.default_rng(args.seed))
    unit = np.random.default_rng(args.seed + 1).standard_normal(truth.shape)  # the same draws for every layout

    print(
        f"{args.points:,} fresh points in {list(domain.min)}..{list(domain.max)} m, "
        f"{args.noise:.0%} noise, seed {args.seed}"
    )
    print(
        f"{'bundle':24s} {'electrodes':>10s} {'3-D p50':>8s} {'p95':>7s} {'p99':>7s} {'bound p95':>10s} "
        f"{'MAE x / y / z (m)':>22s} {'unobs.':>7s} {'noise-free p99.9':>17s} {'max':>9s}"
    )
    for bundle in bundles:
        layout = bundle.layout
        clean = physics.field(layout, truth)
        noisy = clean + args.noise * np.abs(clean) * unit
        localizer = Localizer.from_bundle(bundle)
        fixes = localizer.localize(noisy, refine=True, noise=args.noise)
        err = np.linalg.norm(fixes.positions - truth, axis=1)
        mae = np.abs(fixes.positions - truth).mean(axis=0)
        unobservable = np.mean(["azimuth-unobservable" in f or "poorly-conditioned" in f for f in fixes.flags])
        bound = np.sqrt(np.einsum("iin->n", fisher_covariance(layout, np.ascontiguousarray(truth.T), args.noise)))
        exact = localizer.localize(clean, refine=True, noise=0.0)
        exact_err = np.linalg.norm(exact.positions - truth, axis=1)
        name = f"{bundle.name}@{bundle.version}"
        print(
            f"{name:24s} {len(layout.electrodes):10d} {np.percentile(err, 50):8.2f} {np.percentile(err, 95):7.2f} "
            f"{np.percentile(err, 99):7.2f} {np.percentile(bound, 95):10.2f} "
            f"{' / '.join(f'{v:.3f}' for v in mae):>22s} "
            f"{unobservable:7.2%} {np.percentile(exact_err, 99.9):17.2e} {exact_err.max():9.2e}"
        )
