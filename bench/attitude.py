"""Body-frame readings with a stated attitude error: MAE against the Bayes bound, coverage, readings/s, a spiral.

    python -m bench attitude [--bundle models/efiln/3] [--points 1000] [--sanity-points 100] [--batch 10000]
                             [--draws-check 0] [--seed 2030] [--http] [--spiral SEEDS] [--rounds 3] [--duration 8]
                             [--bound-cache FILE.npz] [--skip-accuracy]

Readings as a vehicle's sensor sees them (training/body_frame.py): true points
uniform in the domain, roll and pitch within +-15 degrees, any yaw, site
heading 30 degrees, m_s = R^T E with 5 % relative noise per sensor channel;
the stated attitude is the true one plus N(0, std^2), std 0.5 / 0.5 / 3 degrees.

1. Accuracy (in process, the same readings for every row): the Bayes bound
   that integrates the attitude error (training/bayes.py body_bayes_bound:
   per grid point the likelihood averaged over K attitude draws around the
   stated attitude), the solver with the attitude's std stated and with it
   ignored (std 0): per-axis MAE and its ratio to the bound, 2-sigma coverage.
   Sanity (--sanity-points): the body-frame bound with an exact attitude
   against the layout-frame bound (training/bayes.py bayes_bound) on readings
   whose sensor frame is the layout's; the bound with an exact attitude and
   with a 3-degree heading error alone. --draws-check N: the bound on the
   first N readings at K = 32, 64, 128.
2. Readings/s in process, batch --batch, cases interleaved: the network
   alone (refine off) on the body-frame readings and on layout-frame ones,
   refined with the attitude's std stated and ignored, and refined
   layout-frame readings at 5 % noise (no attitude). Run with
   OPENBLAS_NUM_THREADS=1 (the network's products are not spread over busy cores).
3. --http: `efiln serve` with the site heading, wrk posting /v1/localize batch
   --batch with attitude and attitude_std at 5 % noise, beside two network-alone
   baselines (refine off): layout-frame fields, and the same body-frame body;
   round after round.
4. --spiral: the paper's spiral at 1.5 m/s, 10 Hz, flown with body-frame
   readings (yaw along the track, roll and pitch swaying within +-15
   degrees): each batch of 100 posts its aiding samples {t, attitude,
   attitude_std} (the true attitude plus an independent error per sample, at
   the readings' times) to /v1/targets/{id}/aiding, then the readings with
   only t, field and "frame": "body" to /fixes; per-axis MAE of the raw and
   the filtered fixes, their ratio, and the filtered fixes' average NEES
   with their own cov, per seed.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np

from bench.loadgen import post_script, serve, wrk
from bench.timing import interleaved
from efiln import physics, trajectories
from efiln.attitude import Attitude, layout_from_ned
from efiln.bundle import load_bundle
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound, body_bayes_bound
from efiln.training.body_frame import TILT_DEG, BodyReadings, accuracy, body_readings, ignoring_error

ROOT = Path(__file__).resolve().parents[1]
NOISE, HEADING = 0.05, 30.0
STD = (0.5, 0.5, 3.0)


def axes(values, spec: str = ".3f") -> str:
    return " / ".join(f"{v:{spec}}" for v in values)


def cached_bound(localizer: Localizer, r: BodyReadings, cache: str | None) -> dict:
    """The bound on `r`, from `cache` (an .npz this bench wrote) when it holds these very readings."""
    if cache and Path(cache).is_file():
        saved = np.load(cache)
        if saved["truth"].shape == r.truth.shape and np.array_equal(saved["readings"], r.readings):
            return {key: saved[key].tolist() for key in ("mae", "rmse")} | {
                "draws": int(saved["draws"]),
                "grid": int(saved["grid"]),
            }
    bound = body_bayes_bound(
        localizer.layout, localizer.domain, r.truth, r.readings, r.stated, NOISE, tilt_limit_deg=TILT_DEG
    )
    if cache:
        keep = {key: bound[key] for key in ("mae", "rmse", "draws", "grid", "median_estimates")}
        np.savez(cache, truth=r.truth, readings=r.readings, **keep)
    return bound


def section_accuracy(localizer: Localizer, r: BodyReadings, cache: str | None) -> None:
    started = time.perf_counter()
    result = accuracy(localizer, r, NOISE, bound=cached_bound(localizer, r, cache))
    bound = result["bayes"]
    print(
        f"1. {len(r.truth):,} body-frame readings, 5 % noise, attitude error {axes(STD, 'g')} deg, heading "
        f"{HEADING:g} (bound: K = {bound['draws']} draws, grid {bound['grid']}^3; "
        f"{time.perf_counter() - started:.0f} s)"
    )
    print(f"   {'Bayes bound MAE x / y / z':34s} {axes(bound['mae'])} m")
    for label in ("attitude std stated", "attitude error ignored"):
        m = result[label]
        print(
            f"   {label + ' MAE':34s} {axes(m['mae'])} m  ({axes(m['vs_bound'])} x bound); 2-sigma coverage "
            f"{axes(m['within_2sigma_per_axis'], '.1%')}; valid {m['valid']:.1%}"
        )


def section_sanity(localizer: Localizer, count: int, rng) -> None:
    layout, domain = localizer.layout, localizer.domain
    truth = domain.sample(count, rng)
    aligned = physics.add_noise(physics.field(layout, truth), NOISE, rng)
    identity = Attitude.from_degrees(np.tile([180.0, 0.0, 0.0], (count, 1)), 0.0)  # R = R_ln Rx(180) = I
    plain = bayes_bound(layout, domain, truth, aligned, NOISE)
    body = body_bayes_bound(layout, domain, truth, aligned, identity, NOISE)
    gap = np.abs(plain["median_estimates"] - body["median_estimates"]).max(axis=0)
    print(f"   sanity, {count} readings whose sensor frame is the layout's, exact attitude:")
    print(f"     layout-frame bound {axes(plain['mae'])} m, body-frame bound {axes(body['mae'])} m")
    print(f"     max |difference of the posterior medians| {axes(gap, '.1e')} m")
    r = body_readings(layout, domain, count, NOISE, STD, HEADING, rng)
    exact = body_bayes_bound(layout, domain, r.truth, r.readings, r.exact, NOISE)
    fixes = localizer.localize(r.readings, refine=True, noise=NOISE, attitude=r.exact)
    print(
        f"     body-frame readings, exact attitude: bound {axes(exact['mae'])} m; solver "
        f"{axes(np.abs(fixes.positions - r.truth).mean(axis=0))} m"
    )
    yaw = Attitude.from_degrees(
        np.degrees(r.exact.radians) + np.array([0.0, 0.0, 3.0]) * rng.standard_normal((count, 1)),
        (0.0, 0.0, 3.0),
        heading_deg=HEADING,
    )
    yawed = body_bayes_bound(layout, domain, r.truth, r.readings, yaw, NOISE, tilt_limit_deg=TILT_DEG)
    fixes = localizer.localize(r.readings, refine=True, noise=NOISE, attitude=yaw)
    print(
        f"     heading error 3 deg alone: bound {axes(yawed['mae'])} m; solver "
        f"{axes(np.abs(fixes.positions - r.truth).mean(axis=0))} m"
    )


def section_draws(localizer: Localizer, r: BodyReadings, count: int) -> None:
    rows = slice(0, count)
    print(f"   the bound on the first {count} readings by draws K:")
    for draws in (32, 64, 128):
        started = time.perf_counter()
        bound = body_bayes_bound(
            localizer.layout,
            localizer.domain,
            r.truth[rows],
            r.readings[rows],
            r.stated.rows(rows),
            NOISE,
            draws=draws,
            tilt_limit_deg=TILT_DEG,
        )
        seconds = (time.perf_counter() - started) / count
        print(f"     K = {draws:3d}: MAE {axes(bound['mae'])} m ({seconds:.2f} s a reading)")


def section_speed(localizer: Localizer, batch: int, rng, repeats: int = 5) -> None:
    r = body_readings(localizer.layout, localizer.domain, batch, NOISE, STD, HEADING, rng)
    layout_frame = physics.add_noise(physics.field(localizer.layout, r.truth), NOISE, rng)
    cases: dict[str, Callable[[], object]] = {
        "network alone (refine off)": lambda: localizer.localize(r.readings, refine=False, attitude=r.stated),
        "network alone, layout frame": lambda: localizer.localize(layout_frame, refine=False),
        "refined, attitude stated": lambda: localizer.localize(r.readings, refine=True, noise=NOISE, attitude=r.stated),
        "refined, attitude error ignored": lambda: localizer.localize(
            r.readings, refine=True, noise=NOISE, attitude=ignoring_error(r.stated)
        ),
        "refined, layout frame (no attitude)": lambda: localizer.localize(layout_frame, refine=True, noise=NOISE),
    }
    seconds = interleaved(cases, repeats)
    network = np.median(seconds["network alone (refine off)"])
    print(f"2. in process, batch {batch:,}, 5 % noise, median of {repeats} interleaved rounds:")
    for name, times in seconds.items():
        s = float(np.median(times))
        print(f"   {name:38s} {batch / s:12,.0f} readings/s  ({network / s:.2f} x the network alone)")


def site_env(tmp: Path) -> dict[str, str]:
    return {
        "EFILN_MODELS_DIR": str(ROOT / "models"),
        "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3",
        "EFILN_SITE_ORIGIN": "59.9,10.7,0",
        "EFILN_SITE_HEADING_DEG": str(HEADING),
    }


def section_http(url: str, localizer: Localizer, batch: int, args, tmp: Path, rng) -> None:
    r = body_readings(localizer.layout, localizer.domain, batch, NOISE, STD, HEADING, rng)
    body = {"fields": r.readings, "noise": NOISE, "attitude": np.degrees(r.stated.radians), "attitude_std": list(STD)}
    answer = httpx.post(f"{url}/v1/localize", json=_plain(body), timeout=120).raise_for_status().json()
    mae = np.abs(np.array(answer["positions"]) - r.truth).mean(axis=0)
    layout_frame = physics.field(localizer.layout, r.truth)
    scripts = {
        "refine off, layout frame": post_script(tmp, "plain", {"fields": layout_frame, "refine": False}),
        "refine off, attitude stated": post_script(tmp, "off", {**body, "refine": False}),
        "attitude stated, 5 % noise": post_script(tmp, "body", body),
    }
    runs: dict[str, list[float]] = {name: [] for name in scripts}
    for _ in range(args.rounds):
        for name, script in scripts.items():
            runs[name].append(wrk(f"{url}/v1/localize", args.duration, args.connections, script)["rps"] * batch)
    print(
        f"3. HTTP /v1/localize batch {batch:,}, one uvicorn worker (wrk -t2 -c{args.connections} -d{args.duration}s x "
        f"{args.rounds} rounds; the answers' MAE {axes(mae)} m)"
    )
    for name, values in runs.items():
        print(f"   {name:34s} readings/s per round: " + ", ".join(f"{v:,.0f}" for v in values))
    stated = runs["attitude stated, 5 % noise"]
    for base in ("refine off, layout frame", "refine off, attitude stated"):
        ratios = [a / b for a, b in zip(stated, runs[base], strict=True)]
        print(
            f"   attitude stated, 5 % noise / {base}, per round: "
            + ", ".join(f"{v:.2f}" for v in ratios)
            + f"; median {np.median(ratios):.2f}"
        )


def _plain(body: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in body.items()}


def vehicle_attitude(times: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] degrees of a vehicle along `truth`: yaw and pitch along its velocity, swaying."""
    velocity = np.einsum("ij,nj->ni", layout_from_ned(HEADING).T, np.gradient(truth, times, axis=0))  # NED
    yaw = np.degrees(np.arctan2(velocity[:, 1], velocity[:, 0]))
    climb = np.degrees(np.arctan2(-velocity[:, 2], np.hypot(velocity[:, 0], velocity[:, 1])))
    roll = 8.0 * np.sin(2 * np.pi * times / 20.0)
    pitch = np.clip(climb + 4.0 * np.sin(2 * np.pi * times / 13.0), -TILT_DEG, TILT_DEG)
    return np.column_stack([roll, pitch, yaw])


def fly_spiral(client: httpx.Client, localizer: Localizer, target: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    times, truth = trajectories.fly(trajectories.spiral, localizer.domain, 1.5, 10.0)
    true_deg = vehicle_attitude(times, truth)
    exact = Attitude.from_degrees(true_deg, 0.0, heading_deg=HEADING)
    clean = np.einsum("nji,nj->ni", exact.rotation(), physics.field(localizer.layout, truth))
    readings = physics.add_noise(clean, NOISE, rng)
    stated = true_deg + rng.standard_normal(true_deg.shape) * np.array(STD)
    t0 = time.time() - times[-1]
    raw: dict[float, dict] = {}
    filtered: dict[float, dict] = {}
    for first in range(0, len(times), 100):
        part = slice(first, first + 100)
        samples = [
            {"t": t0 + t, "attitude": a, "attitude_std": list(STD)}
            for t, a in zip(times[part].tolist(), stated[part].tolist(), strict=True)
        ]
        client.post(f"/v1/targets/{target}/aiding", json={"samples": samples}).raise_for_status()
        items = [
            {"t": t0 + t, "field": f, "frame": "body"}
            for t, f in zip(times[part].tolist(), readings[part].tolist(), strict=True)
        ]
        answer = client.post(f"/v1/targets/{target}/fixes", json={"readings": items, "noise": NOISE})
        answer.raise_for_status()
        raw.update((f["t"], f) for f in answer.json()["fixes"])
        filtered.update((f["t"], f) for f in answer.json()["filtered"])
    stamps = (t0 + times).tolist()
    out = {}
    for name, fixes in (("raw", raw), ("filtered", filtered)):
        got = np.array([fixes[t]["position"] for t in stamps])
        out[name] = np.abs(got - truth).mean(axis=0)
    for name, fixes in (("raw", raw), ("filtered", filtered)):
        e = np.array([fixes[t]["position"] for t in stamps]) - truth
        cov = np.array([fixes[t]["cov"] for t in stamps])
        out[f"{name}_nees"] = float(np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e).mean())
    out["fixes"] = len(stamps)
    return out


def section_spiral(url: str, localizer: Localizer, seeds: int) -> None:
    print("4. spiral, 1.5 m/s, 10 Hz, body-frame readings at 5 % noise, aiding samples with attitude_std")
    print(f"   {'seed':>4s}  {'raw MAE x / y / z (m)':22s}  {'filtered MAE':22s}  filtered / raw      ", end="")
    print("NEES filtered (raw)")
    with httpx.Client(base_url=url, timeout=120) as client:
        for seed in range(seeds):
            r = fly_spiral(client, localizer, f"attitude-spiral-{seed}", seed)
            print(
                f"   {seed:4d}  {axes(r['raw']):22s}  {axes(r['filtered']):22s}  "
                f"{axes(r['filtered'] / r['raw'], '.2f')}  {r['filtered_nees']:.2f} ({r['raw_nees']:.2f}); "
                f"{r['fixes']} fixes"
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=str(ROOT / "models/efiln/3"))
    parser.add_argument("--points", type=int, default=1000, help="readings of the accuracy section")
    parser.add_argument("--sanity-points", type=int, default=100, help="readings of each sanity check (0: none)")
    parser.add_argument("--draws-check", type=int, default=0, help="readings of the bound's draws check (0: none)")
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=2030)
    parser.add_argument("--http", action="store_true", help="also the HTTP batch (section 3)")
    parser.add_argument("--spiral", type=int, default=0, metavar="SEEDS", help="also the spiral, this many seeds")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=int, default=8, help="seconds per wrk case per round")
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--skip-accuracy", action="store_true", help="sections 2-4 only")
    parser.add_argument(
        "--bound-cache",
        help="an .npz: the accuracy section's bound read from it when it holds the same readings, "
        "else written to it (the bound takes most of the time; the solver's rows are always computed)",
    )
    args = parser.parse_args(argv)
    print("command: " + " ".join(sys.argv[:1] + (argv if argv is not None else sys.argv[1:])))
    rng = np.random.default_rng(args.seed)
    bundle = load_bundle(args.bundle)
    localizer = Localizer.from_bundle(bundle)
    print(f"bundle {args.bundle}, seed {args.seed}")
    if not args.skip_accuracy:
        r = body_readings(localizer.layout, localizer.domain, args.points, NOISE, STD, HEADING, rng)
        section_accuracy(localizer, r, args.bound_cache)
        if args.draws_check:
            section_draws(localizer, r, args.draws_check)
        if args.sanity_points:
            section_sanity(localizer, args.sanity_points, rng)
    section_speed(localizer, args.batch, rng)
    if args.http or args.spiral:
        tmp = Path(tempfile.mkdtemp(prefix="efiln-attitude-"))
        with serve(site_env(tmp)) as server:
            if args.http:
                section_http(server.url, localizer, args.batch, args, tmp, rng)
            if args.spiral:
                section_spiral(server.url, localizer, args.spiral)
        shutil.rmtree(tmp, ignore_errors=True)
