"""Reference answers of the Localizer, to check that a refactor changes nothing.

    python -m bench reference save /tmp/ref.npz [--checkout DIR] [--models DIR]   # the code before the change
    python -m bench reference check /tmp/ref.npz [--checkout DIR] [--models DIR]  # after: bit-identical or where not

For every bundle under --models (default: this working tree's models/),
readings from fresh random points in its domain (and a few from outside it),
localized noise-free and with 5 % noise, raw and refined; the positions, std,
residuals, flags and in-domain masks are compared bit for bit (where they
differ, the largest difference of each array is said). With --checkout, the
answers are those of that checkout's code (on the same bundles), e.g. `save`
with `--checkout` a worktree of the commit before.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bench import checkout
from efiln import physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer

ROOT = Path(__file__).resolve().parents[1]
POINTS = 3000  # per bundle and case
FIELDS = ("positions", "std", "residual", "in_domain", "flags")


def cases(models: Path):
    for path in find_bundles(models):
        bundle = load_bundle(path)
        localizer = Localizer.from_bundle(bundle)
        rng = np.random.default_rng(20261215)
        lo, hi = np.asarray(bundle.domain.min), np.asarray(bundle.domain.max)
        points = rng.uniform(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), (POINTS, 3))
        clean = physics.field(bundle.layout, points)
        noisy = clean * (1 + 0.05 * rng.standard_normal(clean.shape))
        for label, readings in (("clean", clean), ("noisy", noisy)):
            for refine in (False, True):
                for noise in (0.0, 0.05):
                    key = f"{path.parent.name}-{path.name}-{label}-refine{int(refine)}-noise{noise}"
                    fixes = localizer.localize(readings, refine=refine, noise=noise)
                    flags = np.array(["|".join(f) for f in fixes.flags])
                    values = (fixes.positions, fixes.std, fixes.residual, fixes.in_domain, flags)
                    yield key, dict(zip(FIELDS, values, strict=True))


def answers(models: str) -> dict[str, np.ndarray]:
    return {f"{key}/{name}": value for key, fields in cases(Path(models)) for name, value in fields.items()}


def save(target: str, models: str) -> str:
    arrays = answers(models)
    np.savez(target, **arrays)
    count = len(arrays) // len(FIELDS)
    return f"saved {count} cases, {count * POINTS} readings, to {target}"


def check(target: str, models: str) -> dict:
    """The answers of this process's code against those saved in `target`: {"ok", "report"}."""
    arrays, saved = answers(models), np.load(target)
    compared = [k for k in saved.files if k in arrays]
    bad = [k for k in compared if not np.array_equal(saved[k], arrays[k], equal_nan=saved[k].dtype.kind == "f")]
    bad += [k for k in saved.files if k not in arrays]  # a case that went missing
    new = sorted({k.split("/")[0] for k in arrays if k not in saved.files})  # bundles added since the save
    verdict = "bit-identical" if not bad else f"{len(bad)} arrays differ: {bad[:10]}"
    for key in bad[:10]:  # how far: a change at rounding or a change of answers
        if key in arrays and saved[key].dtype.kind == "f" and saved[key].shape == arrays[key].shape:
            with np.errstate(invalid="ignore"):
                gap = np.abs(saved[key] - arrays[key])
            changed = np.isnan(saved[key]) != np.isnan(arrays[key])
            verdict += (
                f"\n  {key}: largest difference {np.nanmax(gap, initial=0.0):.3g}, NaN moved in {int(changed.sum())}"
            )
    count = len(compared) // len(FIELDS)
    report = f"{count} cases, {count * POINTS} readings: {verdict}"
    if new:
        report += f"\nnot compared (no saved answer): {len(new)} new cases, e.g. {new[0]}"
    return {"ok": not bad, "report": report}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=["save", "check"])
    parser.add_argument("target", help="the .npz of saved answers")
    parser.add_argument("--models", default=str(ROOT / "models"), help="the bundles localized with")
    checkout.add_option(parser, "the Localizer")
    args = parser.parse_args(argv)
    if args.checkout and len(args.checkout) > 1:
        parser.error("reference takes one --checkout")
    kwargs = {"target": str(Path(args.target).resolve()), "models": str(Path(args.models).resolve())}
    function = {"save": save, "check": check}[args.action]
    if args.checkout:
        result = checkout.call(args.checkout[0], f"bench.reference:{args.action}", **kwargs)
    else:
        result = function(**kwargs)
    if args.action == "save":
        print(result)
        return
    print(result["report"])
    sys.exit(0 if result["ok"] else 1)
