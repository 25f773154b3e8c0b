"""A field as it is laid: `efiln calibrate` on a perturbed seabed hub, source_scale, and drift over HTTP.

    python -m bench calibration [--bundle models/seabed-hub/1] [--cases 3] [--survey 60] [--points 1000]
                                [--bound-points 1000] [--drift 300] [--seed 31] [--skip-bound] [--skip-http]

Each case is a field as laid, our own perturbation of the bundle's planned
layout: every current off by up to +-6 %, one return electrode 0.5 m from
its plan (case 0: the issue's kind, electrode 2 +0.5 m in x; the others in a
random direction, z included), and the sensor's gains off by up to 2 %.

1. Calibration: a survey of --survey readings at known positions uniform in
   the domain, 1 % noise, into `efiln calibrate` (a temporary models folder
   holding a copy of the bundle); then --points noise-free readings from the
   true field, localized by the planned and the calibrated bundle: per-axis
   MAE, p95 3-D error, their ratio, and the share of answers that say valid.
2. 5 % noise (--bound-points): the calibrated bundle's per-axis MAE against
   the Bayes bound of the true field (training/bayes.py, the true layout on the
   readings with the true sensor undone: a diagonal gain scales a reading and
   its noise alike, so the likelihood is the same).
3. source_scale: readings from a source at 0.9 x nominal, with source_scale
   0.9 stated, against the nominal readings: noise-free and at 5 % noise.
4. Drift over HTTP (--drift readings with z, std 0.05 m, at 1 % noise, along the
   paper's spiral, ingested as one target a run): the planned bundle on the
   planned field and on the true field, then the calibrated bundle on the true
   field; `fit` from /v1/models after each, the readings' chi-square and the
   track's innovations (EFILN_FIT_WINDOW = --drift).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

from bench.loadgen import serve
from efiln import physics, trajectories
from efiln.bundle import find_bundles, load_bundle
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound

ROOT = Path(__file__).resolve().parents[1]
SURVEY_NOISE, DRIFT_NOISE, BOUND_NOISE, Z_STD = 0.01, 0.01, 0.05, 0.05


def field_as_laid(layout: physics.Layout, case: int, rng: np.random.Generator) -> physics.Layout:
    """The planned layout as it was laid: currents, one return electrode and the sensor's gains off."""
    count = len(layout.electrodes)
    if case == 0:
        factors = np.array([1.06, 0.96, 1.03, 0.98][:count] + [1.0] * max(0, count - 4))
        moved, shift, gains = 2 % count, np.array([0.5, 0.0, 0.0]), (1.02, 0.99, 1.0)
    else:
        factors = 1.0 + rng.uniform(-0.06, 0.06, count)
        moved = int(rng.integers(1, count)) if count > 1 else 0
        direction = rng.standard_normal(3)
        shift = 0.5 * direction / np.linalg.norm(direction)
        gains = tuple(1.0 + rng.uniform(-0.02, 0.02, 3))
    electrodes = tuple(
        physics.Electrode(tuple(np.add(e.position, shift if i == moved else 0.0)), e.strength * factors[i])
        for i, e in enumerate(layout.electrodes)
    )
    return physics.Layout(electrodes, layout.medium, layout.constant, physics.Sensor(gains))


def readings_of(truth: physics.Layout, points: np.ndarray, level: float, rng) -> np.ndarray:
    """What the true sensor reads at points in the true field, with relative noise `level` per channel."""
    return physics.add_noise(truth.sensor.measure(physics.field(truth, points)), level, rng)


def calibrate(bundle_path: Path, truth: physics.Layout, survey: int, tmp: Path, rng) -> Path:
    """A copy of the bundle calibrated by `efiln calibrate` on a survey of the true field; its path."""
    models = tmp / "models"
    shutil.rmtree(models, ignore_errors=True)
    shutil.copytree(bundle_path, models / bundle_path.parent.name / bundle_path.name)
    bundle = load_bundle(bundle_path)
    points = bundle.domain.sample(survey, rng)
    fields = readings_of(truth, points, SURVEY_NOISE, rng)
    pairs = zip(points.tolist(), fields.tolist(), strict=True)
    lines = [json.dumps({"position": p, "field": f, "noise": SURVEY_NOISE}) for p, f in pairs]
    (tmp / "survey.jsonl").write_text("\n".join(lines) + "\n")
    command = [
        sys.executable,
        "-m",
        "efiln.cli",
        "calibrate",
        "--model",
        bundle.name,
        "--survey",
        str(tmp / "survey.jsonl"),
    ]
    run = subprocess.run([*command, "--models-dir", str(models)], capture_output=True, text=True, cwd=ROOT)
    if run.returncode != 0:
        sys.exit(f"efiln calibrate failed ({run.returncode}):\n{run.stdout}\n{run.stderr}")
    print("\n".join("      " + line for line in run.stdout.strip().splitlines()))
    return find_bundles(models)[-1]


def errors(localizer: Localizer, readings: np.ndarray, points: np.ndarray, **kwargs) -> dict:
    fixes = localizer.localize(readings, **kwargs)
    miss = fixes.positions - points
    return {
        "mae": np.abs(miss).mean(axis=0),
        "p95": float(np.percentile(np.linalg.norm(miss, axis=1), 95)),
        "valid": float(fixes.valid.mean()),
    }


def section_calibration(planned: Localizer, calibrated: Localizer, truth, points, rng) -> dict:
    readings = readings_of(truth, points, 0.0, rng)
    before, after = errors(planned, readings, points), errors(calibrated, readings, points)
    for name, e in (("planned   ", before), ("calibrated", after)):
        mae = " / ".join(f"{v:.3f}" for v in e["mae"])
        print(f"   1. noise-free, {name}: MAE {mae} m, p95 {e['p95']:.3f} m, {100 * e['valid']:.1f} % valid")
    print(f"      calibrated p95 / planned p95 = {after['p95'] / before['p95']:.4f} (target <= 0.1, and <= 0.3 m)")
    return after


def section_bound(calibrated: Localizer, truth, count: int, rng) -> None:
    points = calibrated.domain.sample(count, rng)
    readings = readings_of(truth, points, BOUND_NOISE, rng)
    mae = errors(calibrated, readings, points, noise=BOUND_NOISE)["mae"]
    plain_truth = physics.Layout(truth.electrodes, truth.medium, truth.constant)
    bound = np.asarray(
        bayes_bound(plain_truth, calibrated.domain, points, truth.sensor.correct(readings), BOUND_NOISE)["mae"]
    )
    ratio = " / ".join(f"{v:.3f}" for v in mae / bound)
    print(f"   2. 5 % noise, {count} points: MAE {' / '.join(f'{v:.3f}' for v in mae)} m, bound "
          f"{' / '.join(f'{v:.3f}' for v in bound)} m, ratio {ratio} (target <= 1.05)")  # fmt: skip


def section_scale(planned: Localizer, count: int, rng) -> None:
    points = planned.domain.sample(count, rng)
    nominal = physics.field(planned.layout, points)
    exact = planned.localize(0.9 * nominal, source_scale=0.9).positions
    print(f"   3. source_scale 0.9, noise-free: max 3-D error {np.linalg.norm(exact - points, axis=1).max():.2e} m")
    noisy = physics.add_noise(nominal, BOUND_NOISE, rng)
    at_nominal = planned.localize(noisy, noise=BOUND_NOISE)
    at_scale = planned.localize(0.9 * noisy, noise=BOUND_NOISE, source_scale=0.9)
    unstated = errors(planned, 0.9 * noisy, points, noise=BOUND_NOISE)["mae"]
    gap = np.abs(at_scale.positions - at_nominal.positions).max()
    print(f"      5 % noise: stated, the answers differ from the nominal readings' by at most {gap:.2e} m; "
          f"unstated, MAE {' / '.join(f'{v:.2f}' for v in unstated)} m")  # fmt: skip


def ingest(url: str, target: str, model: str, layout, domain, count: int, rng) -> dict:
    """`count` readings along the paper's spiral (1.5 m/s, sampled evenly over its whole length) into a target."""
    t, truth = trajectories.fly(trajectories.spiral, domain, 1.5, 10.0)
    pick = np.linspace(0, len(t) - 1, count).round().astype(int)
    t, points = t[pick], truth[pick]
    fields = readings_of(layout, points, DRIFT_NOISE, rng)
    z = points[:, 2] + Z_STD * rng.standard_normal(count)
    items = [
        {"t": 1000.0 + ti, "field": f, "z": zi, "z_std": Z_STD}
        for ti, f, zi in zip(t.tolist(), fields.tolist(), z.tolist(), strict=True)
    ]
    with httpx.Client(base_url=url, timeout=120) as client:
        for start in range(0, count, 100):
            body = {"readings": items[start : start + 100], "noise": DRIFT_NOISE, "model": model}
            client.post(f"/v1/targets/{target}/fixes", json=body).raise_for_status()
        name, version = model.split("@")
        info = next(v for v in client.get(f"/v1/models/{name}").json()["versions"] if v["version"] == version)
    return info["fit"]


def section_drift(bundle, models_dir: Path, truth, count: int, tmp: Path, case: int, rng) -> None:
    env = {
        "EFILN_MODELS_DIR": str(models_dir),
        "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store-{case}.sqlite3",
        "EFILN_DEFAULT_MODEL": bundle.name,
        "EFILN_FIT_WINDOW": str(count),
    }
    planned = physics.Layout(bundle.layout.electrodes, bundle.layout.medium, bundle.layout.constant)
    newest = find_bundles(models_dir)[-1].name
    with serve(env) as server:
        runs = (
            ("planned bundle, planned field", f"{bundle.name}@{bundle.version}", planned),
            ("planned bundle, true field   ", f"{bundle.name}@{bundle.version}", truth),
            ("calibrated bundle, true field", f"{bundle.name}@{newest}", truth),
        )
        for i, (label, model, layout) in enumerate(runs):
            fit = ingest(server.url, f"drift-{case}-{i}", model, layout, bundle.domain, count, rng)
            tracks = fit["tracks"]
            print(
                f"   4. {label}: {fit['readings']} readings, chi2/dof {fit['chi2_per_dof']:.3f}; the track's "
                f"{tracks['updates']} updates with a depth, NIS/dof {tracks['nis_per_dof']:.3f}; drift {fit['drift']}"
            )


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default="models/seabed-hub/1")
    parser.add_argument("--cases", type=int, default=3)
    parser.add_argument("--survey", type=int, default=60)
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--bound-points", type=int, default=1000)
    parser.add_argument("--drift", type=int, default=300)
    parser.add_argument("--seed", type=int, default=31)
    parser.add_argument("--skip-bound", action="store_true")
    parser.add_argument("--skip-http", action="store_true")
    args = parser.parse_args(argv)
    bundle_path = (ROOT / args.bundle).resolve()
    bundle = load_bundle(bundle_path)
    planned = Localizer.from_bundle(bundle)
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        for case in range(args.cases):
            truth = field_as_laid(bundle.layout, case, rng)
            print(f"case {case}: the true field {json.dumps(truth.to_dict())}")
            calibrated_path = calibrate(bundle_path, truth, args.survey, tmp / f"case-{case}", rng)
            calibrated = Localizer.from_bundle(load_bundle(calibrated_path))
            section_calibration(planned, calibrated, truth, bundle.domain.sample(args.points, rng), rng)
            if not args.skip_bound:
                section_bound(calibrated, truth, args.bound_points, rng)
            if not args.skip_http:
                section_drift(bundle, calibrated_path.parents[1], truth, args.drift, tmp, case, rng)
        section_scale(planned, args.points, rng)
