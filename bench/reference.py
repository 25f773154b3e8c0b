"""Reference answers, to check that a refactor changes nothing.

    python bench/reference.py save /tmp/ref.npz     # on the code before the change
    python bench/reference.py check /tmp/ref.npz    # on the code after: bit-identical or it says where

For every bundle under models/, readings from fresh random points in its
domain (and a few from outside it), localized noise-free and with 5 % noise,
raw and refined; the positions, std, residuals, flags and in-domain masks are
compared bit for bit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from efiln import physics
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer

ROOT = Path(__file__).resolve().parents[1]
POINTS = 3000  # per bundle and case


def cases():
    for path in find_bundles(ROOT / "models"):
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
                    yield (
                        key,
                        {
                            "positions": fixes.positions,
                            "std": fixes.std,
                            "residual": fixes.residual,
                            "in_domain": fixes.in_domain,
                            "flags": flags,
                        },
                    )


def main() -> None:
    action, target = sys.argv[1], sys.argv[2]
    arrays = {f"{key}/{name}": value for key, fields in cases() for name, value in fields.items()}
    if action == "save":
        np.savez(target, **arrays)
        print(f"saved {len(arrays) // 5} cases, {len(arrays) // 5 * POINTS} readings, to {target}")
        return
    saved = np.load(target)
    compared = [k for k in saved.files if k in arrays]
    bad = [k for k in compared if not np.array_equal(saved[k], arrays[k], equal_nan=saved[k].dtype.kind == "f")]
    bad += [k for k in saved.files if k not in arrays]  # a case that went missing
    new = sorted({k.split("/")[0] for k in arrays if k not in saved.files})  # bundles added since the save
    verdict = "bit-identical" if not bad else f"{len(bad)} arrays differ: {bad[:10]}"
    print(f"{len(compared) // 5} cases, {len(compared) // 5 * POINTS} readings: {verdict}")
    if new:
        print(f"not compared (no saved answer): {len(new)} new cases, e.g. {new[0]}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
