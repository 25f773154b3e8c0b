"""The evaluation's figures: errors, calibration and the bound, each section computed apart from its rendering.

Every function here takes the random generator it draws from and returns plain
dicts of numbers (what the manifest stores); training/report.py renders them.
The sections draw in the order evaluate() calls them, so a seed gives one answer.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from efiln import physics, trajectories
from efiln.bundle import Bundle
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound

NOISE_LEVELS = (0.0, 0.05, 0.10)
Z_STD = 0.05  # m: the depth sensor's std in the depth-aided section
Estimator = Callable[[np.ndarray], np.ndarray]


def error_metrics(truth: np.ndarray, estimate: np.ndarray) -> dict:
    err = estimate - truth
    dist = np.linalg.norm(err, axis=-1)
    p50, p95, p99, p999 = np.percentile(dist, [50, 95, 99, 99.9])
    return {
        "points": int(len(truth)),
        "mae": np.abs(err).mean(0).tolist(),
        "rmse": np.sqrt((err**2).mean(0)).tolist(),
        "error_3d": {"p50": p50, "p95": p95, "p99": p99, "p99.9": p999, "max": float(dist.max())},
    }


def fresh_readings(layout, domain, count: int, noise: float, rng: np.random.Generator, noise_floor: float = 0.0):
    """`count` uniform random points of the domain and their readings at `noise` (and `noise_floor`, V/m)."""
    truth = domain.sample(count, rng)
    return truth, physics.add_noise(physics.field(layout, truth), noise, rng, noise_floor)


def accuracy(
    estimate: Estimator,
    layout: physics.Layout,
    domain: physics.Domain,
    count: int,
    noise: float,
    rng: np.random.Generator,
) -> dict:
    """Error metrics of `estimate` on `count` fresh random points at `noise`."""
    truth, readings = fresh_readings(layout, domain, count, noise, rng)
    return error_metrics(truth, estimate(readings))


def calibration(truth: np.ndarray, fixes) -> dict:
    """Share of per-axis errors inside 1 and 2 reported sigmas (Gaussian: 68 %, 95 %), overall and per axis."""
    ratio = np.abs(fixes.positions - truth) / fixes.std
    return {
        "within_1sigma": float(np.mean(ratio <= 1)),
        "within_2sigma": float(np.mean(ratio <= 2)),
        "within_2sigma_per_axis": np.mean(ratio <= 2, axis=0).tolist(),
    }


def timed(run: Callable[[], object], repeats: int = 3) -> tuple[object, float]:
    """The result of run() and its best time in seconds of `repeats` runs."""
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - start)
    return result, best


def by_noise(
    localizer: Localizer, network: Estimator, count: int, noise_floor: float, rng: np.random.Generator
) -> tuple[dict, dict]:
    """The network and the refined answer on `count` fresh points at each noise level, with the refined
    std's calibration where there is noise; also each level's readings, the test batch of the timings."""
    table, batches = {}, {}
    for noise in NOISE_LEVELS:
        truth, readings = fresh_readings(localizer.layout, localizer.domain, count, noise, rng, noise_floor)
        fixes = localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor)
        row = {
            "network": error_metrics(truth, network(readings)),
            "refined": error_metrics(truth, fixes.positions),
        }
        if noise > 0 or noise_floor > 0:
            row["refined"]["calibration"] = calibration(truth, fixes)
        table[f"{noise:g}"] = row
        batches[noise] = readings
    return table, batches


def noise_free_tail(localizer: Localizer, count: int, rng: np.random.Generator) -> dict:
    """The refined answer's error on `count` noise-free readings: the root to float64's precision, but where
    the layout leaves a direction unobservable."""
    truth = localizer.domain.sample(count, rng)
    fixes = localizer.localize(physics.field(localizer.layout, truth), refine=True, noise=0.0)
    tail = error_metrics(truth, fixes.positions)
    tail["not_converged"] = int(sum("not-converged" in f for f in fixes.flags))
    return tail


def posterior_paths(localizer: Localizer, truth, readings, noise: float, noise_floor: float, bound, batch) -> dict:
    """The amortized and the sampling path on the same readings: MAE against the bound, coverage, path
    shares; readings/s of each on `batch` (readings at the same noise) beside the network alone's."""
    _, network_seconds = timed(lambda: localizer.localize(batch, refine=False, noise=0.0))
    result: dict = {"network_readings_per_s": len(batch) / network_seconds}
    for label, amortized in (("amortized", True), ("sampled", False)):

        def run(rows: np.ndarray, amortized: bool = amortized):
            return localizer.localize(rows, refine=True, noise=noise, noise_floor=noise_floor, amortized=amortized)

        fixes = run(readings)
        _, seconds = timed(lambda: run(batch))
        metrics = error_metrics(truth, fixes.positions)
        paths = np.array(fixes.posterior)
        result[label] = {
            **metrics,
            "vs_bound": (np.array(metrics["mae"]) / np.array(bound["mae"])).tolist(),
            "calibration": {
                **calibration(truth, fixes),
                "within_1sigma_per_axis": np.mean(np.abs(fixes.positions - truth) <= fixes.std, axis=0).tolist(),
            },
            "paths": {name: float(np.mean(paths == name)) for name in sorted(set(fixes.posterior))},
            "readings_per_s": len(batch) / seconds,
        }
    return result


def bayes_comparison(
    bundle: Bundle, localizer: Localizer, count: int, noise_floor: float, batches: dict, rng: np.random.Generator
) -> tuple[dict, dict]:
    """Each estimator against the Bayes bound on the very readings the bound is summed for (a paired
    comparison), at each noisy level; with an amortized head, also both posterior paths (`posterior_paths`)."""
    layout, domain, network = localizer.layout, localizer.domain, bundle.predictor.predict
    bayes, by_path = {}, {}
    for noise in NOISE_LEVELS[1:]:
        truth, readings = fresh_readings(layout, domain, count, noise, rng, noise_floor)
        bound = bayes_bound(layout, domain, truth, readings, noise, noise_floor)
        if bundle.amortized is not None:
            by_path[f"{noise:g}"] = posterior_paths(
                localizer, truth, readings, noise, noise_floor, bound, batches[noise]
            )
        root = localizer.localize(readings, refine=True, noise=0.0).positions
        bayes[f"{noise:g}"] = {
            "points": count,
            "bayes": {"mae": bound["mae"], "rmse": bound["rmse"]},
            "network": error_metrics(truth, network(readings)),
            "root (maximum likelihood)": error_metrics(truth, root),
            "root clipped to domain": error_metrics(truth, np.clip(root, domain.min, domain.max)),
            "refined (default)": error_metrics(
                truth, localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor).positions
            ),
        }
    return bayes, by_path


def depth_aided(localizer: Localizer, count: int, noise: float, noise_floor: float, rng) -> dict:
    """Fresh readings with z given at its true value plus N(0, Z_STD^2): solver with and without it, and the bound."""
    layout, domain = localizer.layout, localizer.domain
    truth, readings = fresh_readings(layout, domain, count, noise, rng, noise_floor)
    z = truth[:, 2] + Z_STD * rng.standard_normal(count)
    bound = bayes_bound(layout, domain, truth, readings, noise, noise_floor, z=z, z_std=Z_STD)
    aided = localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor, z=z, z_std=Z_STD)
    alone = localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor)
    refined = error_metrics(truth, aided.positions)
    refined["calibration"] = calibration(truth, aided)
    return {
        "points": count,
        "z_std": Z_STD,
        "bayes": {"mae": bound["mae"], "rmse": bound["rmse"]},
        "refined with depth": refined,
        "refined without depth": error_metrics(truth, alone.positions),
    }


def out_of_domain(localizer: Localizer, rng: np.random.Generator, count: int = 2000) -> dict:
    """The share of readings from points 15-40 m outside the domain answered as out of it: they must not come
    back as confident in-domain answers."""
    domain = localizer.domain
    outside = domain.sample(count, rng) + rng.choice([-1, 1], (count, 3)) * rng.uniform(15, 40, (count, 3))
    outside = outside[~domain.contains(outside)]
    fixes = localizer.localize(physics.field(localizer.layout, outside), refine=True, noise=0.0)
    return {"points": int(len(outside)), "flagged_out": float(np.mean(~fixes.in_domain))}


def flights(bundle: Bundle, estimate: Estimator, noise: float, rng) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The paper's three paths (spiral, circle, random points), each as (truth, estimated), read at `noise`."""
    t = np.linspace(0, 1, 400)
    paths = {
        "spiral": trajectories.spiral(bundle.domain, t),
        "circle": trajectories.circle(bundle.domain, t),
        "random points": bundle.domain.sample(60, rng),
    }
    flown = {}
    for label, truth in paths.items():
        readings = physics.add_noise(physics.field(bundle.layout, truth), noise, rng)
        flown[label] = truth, estimate(readings)
    return flown
