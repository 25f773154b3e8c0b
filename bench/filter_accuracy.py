"""The tracking filter and smoother, measured in-process against the truth and the PCRB.

    python -m bench filter_accuracy [--seeds 5] [--grid]

Per trajectory (the paper's spiral as `efiln simulate` flies it, the circle, a
survey with 90-degree turns: legs of 60 m, 12 m apart, at z = 40 m, and a
straight run across the midplane z = 50), at 1.5 m/s, 10 Hz, 5 % noise, once
per seed: readings from `physics.field` with 5 % relative noise, localized by
the committed bundle models/efiln/2 (noise = 0.05); each fix's covariance is
the Cramer-Rao covariance at the fix. Then:

- the IMM filter (`efiln.tracking.TrackFilter`) fed the fixes and their 3x3
  covariance only ("on fixes": what the reading update adds),
- the IMM filter fed each fix's reading too, as the service feeds it when a
  noise is stated (it updates on the reading where the reading observes every
  direction, on the fix elsewhere), and the smoother over all of its per-fix
  states (`efiln.tracking.smooth`): "filtered" and "smoothed";

per-axis MAE and RMSE of raw, on-fixes, filtered and smoothed fixes,
the average NEES of the filtered fixes with their own `cov`, restarts after the
first fix, and the PCRB of the trajectory: the information-form recursion
J_{k+1} = (Q + F J_k^-1 F')^-1 + H' R_k^-1 H with R_k the Cramer-Rao
covariance at the TRUE position and Q the IMM's quiet model (`process_noise`),
J_0 from the first fix and the velocity prior. It shares nothing with the
filter's code but the trajectory. The table shows the worst seed of each
figure (the largest error, NEES farthest from 3). The survey's corners are
instantaneous 90-degree turns, which the quiet model's PCRB does not bound (its
truth is no constant-velocity path there): its ratio is also shown away from
the corners (more than 5 s from one).

--grid runs a few process-noise settings over all trajectories (the tuning,
one setting for all of them) and prints the criteria of each.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from efiln import physics, tracking, trajectories, uncertainty
from efiln.bundle import load_bundle
from efiln.solver import Localizer
from efiln.tracking import FilterParams, Reading, TrackFilter, smooth

ROOT = Path(__file__).resolve().parents[1]

NOISE, RATE, SPEED = 0.05, 10.0, 1.5
INGEST_BATCH = 100  # fixes per TrackFilter.run, as a vehicle posts them
BUNDLE = ROOT / "models" / "efiln" / "2"
PATHS = {
    "spiral": trajectories.spiral,
    "circle": trajectories.circle,
    "survey": trajectories.survey,
    "straight": functools.partial(trajectories.straight, z0=25.0, z1=75.0),
    "midplane": functools.partial(trajectories.straight, z0=50.0, z1=50.0),
}


# --- The runs -------------------------------------------------------------------------------------


@dataclass
class Flight:
    times: np.ndarray  # (N,)
    truth: np.ndarray  # (N, 3)
    fixes: np.ndarray  # (N, 3)
    std: np.ndarray  # (N, 3) the localizer's
    cov: np.ndarray  # (N, 3, 3) Cramer-Rao at the fix
    cov_truth: np.ndarray  # (N, 3, 3) Cramer-Rao at the truth (the PCRB's R_k)
    readings: list[Reading]  # (N,) what each fix was localized from, with the noise stated
    away: np.ndarray  # (N,) bool: more than 5 s from a corner of the path


def flights(seeds: int) -> dict[str, list[Flight]]:
    bundle = load_bundle(BUNDLE)
    localizer = Localizer.from_bundle(bundle)
    out: dict[str, list[Flight]] = {}
    for name, path in PATHS.items():
        times, truth = trajectories.fly(path, bundle.domain, SPEED, RATE)
        cov_truth = np.moveaxis(uncertainty.fisher_covariance(bundle.layout, truth.T.copy(), NOISE), -1, 0)
        out[name] = []
        for seed in range(seeds):
            readings = physics.add_noise(physics.field(bundle.layout, truth), NOISE, np.random.default_rng(seed))
            fixes = localizer.localize(readings, True, NOISE)
            cov = np.moveaxis(uncertainty.fisher_covariance(bundle.layout, fixes.positions.T.copy(), NOISE), -1, 0)
            stated = [Reading(bundle.layout, m, NOISE) for m in readings.tolist()]
            out[name].append(
                Flight(times, truth, fixes.positions, fixes.std, cov, cov_truth, stated, away(times, truth))
            )
    return out


def away(times: np.ndarray, truth: np.ndarray, margin_s: float = 5.0) -> np.ndarray:
    """Which fixes are more than margin_s from a corner (a change of the true velocity's heading)."""
    v = np.gradient(truth, times, axis=0)
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    corners = times[np.abs(np.diff(heading, prepend=heading[0])) > 0.05]  # > ~3 degrees in one step
    if not len(corners):
        return np.ones(len(times), dtype=bool)
    return np.abs(times[:, None] - corners[None, :]).min(axis=1) > margin_s


def pcrb(flight: Flight, params: FilterParams) -> np.ndarray:
    """Per-axis position variance bounds (N, 3) under the quiet constant-velocity model."""
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    j = np.zeros((6, 6))
    j[:3, :3] = np.linalg.inv(flight.cov_truth[0])
    j[3:, 3:] = np.eye(3) / params.initial_speed_std**2
    bounds = [np.diag(np.linalg.inv(j))[:3]]
    for k in range(1, len(flight.times)):
        dt = flight.times[k] - flight.times[k - 1]
        f = np.eye(6) + np.diag([dt] * 3, 3)
        q = params.process_noise * np.block(
            [[dt**3 / 3 * np.eye(3), dt**2 / 2 * np.eye(3)], [dt**2 / 2 * np.eye(3), dt * np.eye(3)]]
        )
        j = np.linalg.inv(q + f @ np.linalg.inv(j) @ f.T) + h.T @ np.linalg.inv(flight.cov_truth[k]) @ h
        bounds.append(np.diag(np.linalg.inv(j))[:3])
    return np.array(bounds)


def errors(est: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    e = est - truth
    return {"mae": np.abs(e).mean(axis=0), "rmse": np.sqrt((e * e).mean(axis=0))}


def measure(flight: Flight, params: FilterParams, bound: np.ndarray | None) -> dict:
    no_readings = [None] * len(flight.times)
    fixes_only = TrackFilter(params).run(flight.times, flight.fixes, flight.cov, no_readings).mean[:, :3]
    track = TrackFilter(params)
    filtered, states = [], []
    started = time.perf_counter()
    for k in range(0, len(flight.times), INGEST_BATCH):  # in batches, as ingest runs it
        part = slice(k, k + INGEST_BATCH)
        run = track.run(flight.times[part], flight.fixes[part], flight.cov[part], flight.readings[part])
        filtered += run.estimates()
        states += run.states()
    per_fix = (time.perf_counter() - started) / len(flight.times)
    smoothed = smooth(states, params)
    pos = np.array([e.position for e in filtered])
    e = pos - flight.truth
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(np.array([f.cov for f in filtered])), e)
    out = {
        "raw": errors(flight.fixes, flight.truth),
        "on fixes": errors(np.array(fixes_only), flight.truth),
        "filtered": errors(pos, flight.truth),
        "smoothed": errors(np.array([s.position for s in smoothed]), flight.truth),
        "nees": float(nees.mean()),
        "resets": sum("reset" in f.flags for f in filtered[1:]),
        "gated": sum("gated" in f.flags for f in filtered),
        "mode": np.array([f.mode_probability for f in filtered]),
        "us_per_fix": per_fix * 1e6,
    }
    if bound is not None:
        out["pcrb"] = np.sqrt(bound.mean(axis=0))
        out["ratio"] = out["filtered"]["rmse"] / out["pcrb"]
        a = flight.away
        out["ratio_away"] = np.sqrt((e[a] ** 2).mean(axis=0) / bound[a].mean(axis=0))
        out["on_fixes_ratio"] = out["on fixes"]["rmse"] / out["pcrb"]
    return out


def worst(runs: list[dict]) -> dict:
    """Per figure, the worst seed: largest errors and ratios, NEES farthest from 3, most resets."""
    w: dict = {}
    for kind in KINDS:
        w[kind] = {m: np.max([r[kind][m] for r in runs], axis=0) for m in ("mae", "rmse")}
    w["nees"] = max((r["nees"] for r in runs), key=lambda n: abs(n - 3))
    w["resets"] = max(r["resets"] for r in runs)
    w["gated"] = max(r["gated"] for r in runs)
    w["us_per_fix"] = float(np.mean([r["us_per_fix"] for r in runs]))
    # the smoother's gain, per seed then worst: smoothed / filtered MAE per axis
    w["smooth_share"] = np.max([r["smoothed"]["mae"] / r["filtered"]["mae"] for r in runs], axis=0)
    if "pcrb" in runs[0]:
        w["pcrb"] = np.min([r["pcrb"] for r in runs], axis=0)  # the same for every seed (truth only)
        w["ratio"] = np.max([r["ratio"] for r in runs], axis=0)
        w["ratio_min"] = np.min([r["ratio"] for r in runs], axis=0)
        w["ratio_away"] = np.max([r["ratio_away"] for r in runs], axis=0)
        w["on_fixes_ratio"] = np.max([r["on_fixes_ratio"] for r in runs], axis=0)
    return w


KINDS = ("raw", "on fixes", "filtered", "smoothed")


def fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:.3f}" for x in v)


def report(params: FilterParams, data: dict[str, list[Flight]]) -> None:
    print(f"params: {params.model_dump()}")
    print(f"{NOISE:.0%} noise, {RATE:g} Hz, {SPEED} m/s, {len(next(iter(data.values())))} seeds: worst seed per figure")
    for name, runs in data.items():
        bound = pcrb(runs[0], params)
        w = worst([measure(f, params, bound) for f in runs])
        print(f"\n{name} ({len(runs[0].times)} fixes, {w['us_per_fix']:.0f} us per filter step)")
        print("                     MAE x y z (m)          RMSE x y z (m)")
        for kind in KINDS:
            print(f"  {kind:<10} {fmt(w[kind]['mae']):>24}   {fmt(w[kind]['rmse']):>24}")
        print(f"  smoothed / filtered MAE: {fmt(w['smooth_share'])}")
        print(f"  PCRB (quiet model Q) RMS: {fmt(w['pcrb'])}; filtered RMSE / PCRB: {fmt(w['ratio'])} ")
        print(f"     (best seed {fmt(w['ratio_min'])}; on fixes {fmt(w['on_fixes_ratio'])}; ", end="")
        print(f"more than 5 s from a corner {fmt(w['ratio_away'])})")
        print(f"  average NEES (filtered, own cov): {w['nees']:.2f}; resets: {w['resets']}; gated: {w['gated']}")


def grid(data: dict[str, list[Flight]]) -> None:
    data = {n: runs for n, runs in data.items() if n != "midplane"}  # degenerate: no bound to be near
    settings = itertools.product((0.005, 0.01, 0.02), (0.3, 1.0, 3.0), (30.0, 120.0, 300.0), (2.0, 5.0))
    bounds: dict[float, dict[str, np.ndarray]] = {}
    print(
        "q_quiet q_manoeuvre sojourns | filtered RMSE/PCRB, NEES per trajectory | spiral smoothed/filtered | "
        "survey MAE | spiral filtered"
    )
    for q, qm, quiet, man in settings:
        params = FilterParams(process_noise=q, manoeuvre_noise=qm, quiet_sojourn_s=quiet, manoeuvre_sojourn_s=man)
        if q not in bounds:
            bounds[q] = {n: pcrb(runs[0], params) for n, runs in data.items()}
        ws = {n: worst([measure(f, params, bounds[q][n]) for f in runs]) for n, runs in data.items()}
        print(
            f"{q:<7} {qm:<11} {quiet:g}/{man:g} | "
            + " ".join(f"{w['ratio_min'].min():.2f}-{w['ratio'].max():.2f},{w['nees']:.2f}" for w in ws.values())
            + f" | {fmt(ws['spiral']['smooth_share'])} | {fmt(ws['survey']['filtered']['mae'])}"
            + f" | {fmt(ws['spiral']['filtered']['mae'])}",
            flush=True,
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--grid", action="store_true", help="run the tuning grid instead of the report")
    args = parser.parse_args(argv)
    data = flights(args.seeds)
    tracking.warm(load_bundle(BUNDLE).layout)  # compiled before the per-step times are taken
    if args.grid:
        grid(data)
    else:
        report(FilterParams(), data)
