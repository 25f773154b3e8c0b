"""The amortized posterior head against the Bayes bound and the sampler, in one process.

    python -m bench amortized [BUNDLE] [--points 2000] [--batch 10000] [--repeats 7]

On fresh uniform random points at 5 % and 10 % noise (the same readings for
every estimator), per-axis MAE as a ratio to the Bayes bound
(training/bayes.py) for: the network alone, the amortized head, the head
with the chi-square gate's fallback (rows whose answer does not explain the
reading within uncertainty.CHI2_GATE are answered by the sampler instead),
the Localizer's own amortized path (the same, with its flags), and the
sampling path (Localizer.localize with the noise stated, amortized=False). Coverage:
the share of per-axis errors within 1 and 2 sigma, sigma for the head being
the Cramer-Rao std at its answer (level x the per-unit-noise covariance,
no other factor). Then readings/s at one batch: the network alone (as
the solver bench times it: localize with refine off), the head's forward
pass, the head with its Cramer-Rao std and the gate (the fast path's work),
the Localizer's amortized path and the sampling path; interleaved so machine
noise hits them alike.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench.timing import interleaved
from efiln import physics
from efiln.bundle import load_bundle
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound
from efiln.uncertainty import CHI2_GATE, chi_square, fisher_covariance

ROOT = Path(__file__).resolve().parents[1]

LEVELS = (0.05, 0.10)


def amortized_fix(bundle, readings: np.ndarray, level: float):
    """The fast path's work: the head's answer (clipped to the domain, where its prior lives),
    its Cramer-Rao std and the chi-square gate. Returns positions (N, 3), std (N, 3), passed (N,)."""
    head = bundle.amortized
    p = np.clip(head.predict(readings, level), bundle.domain.min, bundle.domain.max)
    stacked = np.ascontiguousarray(p.T)
    cov = fisher_covariance(bundle.layout, stacked, 0.0)  # per unit relative noise
    std = level * np.sqrt(np.einsum("iin->in", cov))
    chi2 = chi_square(bundle.layout, stacked, np.ascontiguousarray(readings.T), level)
    return p, np.ascontiguousarray(std.T), chi2 <= CHI2_GATE


def coverage(truth, positions, std) -> dict:
    ratio = np.abs(positions - truth) / std
    return {
        "within_1sigma": np.mean(ratio <= 1, axis=0).tolist(),
        "within_2sigma": np.mean(ratio <= 2, axis=0).tolist(),
    }


def accuracy(bundle, localizer, points: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    results = {}
    for level in LEVELS:
        truth = bundle.domain.sample(points, rng)
        readings = physics.add_noise(physics.field(bundle.layout, truth), level, rng)
        started = time.perf_counter()
        bound = np.array(bayes_bound(bundle.layout, bundle.domain, truth, readings, level)["mae"])
        bound_seconds = time.perf_counter() - started
        sampled = localizer.localize(readings, refine=True, noise=level, amortized=False)
        solver = localizer.localize(readings, refine=True, noise=level)  # the Localizer's own fast path
        p, std, passed = amortized_fix(bundle, readings, level)
        gated, gated_std = p.copy(), std.copy()
        gated[~passed], gated_std[~passed] = sampled.positions[~passed], sampled.std[~passed]
        raw = bundle.amortized.predict(readings, level)
        rows = {
            "network alone": (bundle.predictor.predict(readings), None),
            "amortized head (unclipped)": (raw, None),
            "amortized head": (p, std),
            "amortized + gate fallback": (gated, gated_std),
            "Localizer, amortized path": (solver.positions, solver.std),
            "sampling path": (sampled.positions, sampled.std),
        }
        table = {}
        for label, (estimate, sigma) in rows.items():
            mae = np.abs(estimate - truth).mean(0)
            table[label] = {"mae": mae.tolist(), "ratio": (mae / bound).tolist()}
            if sigma is not None:
                table[label].update(coverage(truth, estimate, sigma))
        results[level] = {
            "bound": bound.tolist(),
            "bound_seconds": bound_seconds,
            "gate_fallback": float(np.mean(~passed)),
            "rows": table,
        }
    return results


def speed(bundle, localizer, batch: int, repeats: int) -> dict:
    rng = np.random.default_rng(1)
    truth = bundle.domain.sample(batch, rng)
    clean = physics.field(bundle.layout, truth)
    noisy = physics.add_noise(clean, 0.05, rng)
    cases = {
        "network alone (localize, refine off)": lambda: localizer.localize(clean, refine=False, noise=0.0),
        "amortized head, forward pass": lambda: bundle.amortized.predict(noisy, 0.05),
        "amortized head + CR std + gate": lambda: amortized_fix(bundle, noisy, 0.05),
        "Localizer, amortized path, 5 % stated": lambda: localizer.localize(noisy, refine=True, noise=0.05),
        "sampling path (localize, 5 % stated)": lambda: localizer.localize(
            noisy, refine=True, noise=0.05, amortized=False
        ),
    }
    seconds = interleaved(cases, repeats)
    return {name: batch / statistics.median(times) for name, times in seconds.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle", nargs="?", default=str(ROOT / "models" / "efiln" / "3"))
    parser.add_argument("--points", type=int, default=2000, help="fresh points per noise level")
    parser.add_argument("--seed", type=int, default=20261216)
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--no-accuracy", action="store_true", help="rates only")
    args = parser.parse_args(argv)
    bundle = load_bundle(args.bundle)
    if bundle.amortized is None:
        sys.exit(f"{args.bundle} has no amortized head")
    localizer = Localizer.from_bundle(bundle)
    lo, hi = bundle.amortized.noise_levels
    print(f"bundle {args.bundle}: amortized head trained for noise {lo:g}-{hi:g}")
    if not args.no_accuracy:
        for level, result in accuracy(bundle, localizer, args.points, args.seed).items():
            b = result["bound"]
            print(
                f"\n{level:.0%} noise, {args.points} fresh points; Bayes bound MAE "
                f"{b[0]:.3f} / {b[1]:.3f} / {b[2]:.3f} m ({result['bound_seconds']:.0f} s); "
                f"gate fallback {result['gate_fallback']:.2%} of rows"
            )
            print(f"{'estimator':30s} {'MAE / bound x y z':>24s} {'1 sigma x y z':>22s} {'2 sigma x y z':>22s}")
            for label, row in result["rows"].items():
                ratio = " ".join(f"{r:.3f}" for r in row["ratio"])
                one = " ".join(f"{c:.1%}" for c in row.get("within_1sigma", []))
                two = " ".join(f"{c:.1%}" for c in row.get("within_2sigma", []))
                print(f"{label:30s} {ratio:>24s} {one:>22s} {two:>22s}")
    rates = speed(bundle, localizer, args.batch, args.repeats)
    base = rates["network alone (localize, refine off)"]
    print(f"\nreadings/s, batch {args.batch}, median of {args.repeats}")
    for name, rate in rates.items():
        print(f"{name:40s} {rate:12,.0f} {rate / base:8.2f} x network")
