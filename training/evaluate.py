"""`efiln evaluate BUNDLE`: accuracy on fresh points, trajectories, a report.

Fresh points are drawn uniformly at random, so they fall off any training
grid. Figures, network alone and refined side by side: per-axis MAE and RMSE
(m) and percentiles of the 3-D error at 0 %, 5 % and 10 % relative noise (the
paper's Table III), the calibration of the reported std, the Bayes bound on
the same readings, the noise-free refined tail on 100,000 points, and
spiral / circle / random-point trajectories plotted real against predicted
(the paper's Fig. 4). With `noise_floor` (V/m) every noisy reading also
carries the sensor's absolute floor, sigma_i^2 = (level |E_i|)^2 + floor^2,
and the solver and the bound are told so. A depth-aided section gives the
solver each reading's true z plus depth noise of z_std, against the
depth-aided Bayes bound on the same readings. A bundle with an amortized
posterior head gets both posterior paths side by side at each noise level:
the head (with the chi-square gate's fallback to the sampler, what the
service answers) and the sampler alone, each against the Bayes bound on the
same readings, with its 1- and 2-sigma coverage, the share of rows that took
each path, and readings/s on the evaluation's batch beside the network's.
Results are merged into the manifest and written as report.md with PNGs
beside the bundle.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from efiln import physics, trajectories
from efiln.bundle import Bundle, load_bundle, update_metrics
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


def trajectory_plot(bundle: Bundle, estimate: Estimator, noise: float, rng, path: Path) -> dict:
    """Real vs predicted for the paper's three paths; returns per-path metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.linspace(0, 1, 400)
    paths = {
        "spiral": trajectories.spiral(bundle.domain, t),
        "circle": trajectories.circle(bundle.domain, t),
        "random points": bundle.domain.sample(60, rng),
    }
    fig = plt.figure(figsize=(15, 5))
    results = {}
    for i, (label, truth) in enumerate(paths.items()):
        readings = physics.add_noise(physics.field(bundle.layout, truth), noise, rng)
        predicted = estimate(readings)
        results[label] = error_metrics(truth, predicted)
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        style = {"lw": 1.5} if label != "random points" else {"ls": "", "marker": "o", "ms": 4}
        ax.plot(*truth.T, color="tab:blue", label="real", **style)
        style_pred = {"lw": 1, "ls": "--"} if label != "random points" else {"ls": "", "marker": "x", "ms": 5}
        ax.plot(*predicted.T, color="tab:red", label="predicted", **style_pred)
        mae = results[label]["mae"]
        ax.set_title(f"{label}: MAE {mae[0]:.3f} / {mae[1]:.3f} / {mae[2]:.3f} m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(loc="upper left")
    fig.suptitle(f"real vs predicted, noise {noise:.0%}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return results


def fmt_row(label: str, m: dict) -> str:
    mae, rmse, e = m["mae"], m["rmse"], m["error_3d"]
    return (
        f"| {label} | {mae[0]:.4f} / {mae[1]:.4f} / {mae[2]:.4f} | "
        f"{rmse[0]:.4f} / {rmse[1]:.4f} / {rmse[2]:.4f} | "
        f"{e['p50']:.4f} | {e['p95']:.4f} | {e['p99']:.4f} | {e['max']:.4f} |"
    )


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


def depth_aided(localizer: Localizer, layout, domain, count: int, noise: float, noise_floor: float, rng) -> dict:
    """Fresh readings with z given at its true value plus N(0, Z_STD^2): solver with and without it, and the bound."""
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


def evaluate(
    path: Path | str,
    points: int = 20000,
    seed: int = 12345,
    tail_points: int = 100_000,
    bayes_points: int = 1000,
    noise_floor: float = 0.0,
) -> dict:
    """Evaluate a bundle, write report.md and PNGs beside it, update its manifest.

    noise_floor: the sensor's absolute noise floor in V/m, added to every noisy reading and stated to the solver.
    """
    path = Path(path)
    bundle = load_bundle(path)
    localizer = Localizer.from_bundle(bundle)
    layout, domain = bundle.layout, bundle.domain
    rng = np.random.default_rng(seed)
    network = bundle.predictor.predict
    table, batches = {}, {}
    for noise in NOISE_LEVELS:
        truth, readings = fresh_readings(layout, domain, points, noise, rng, noise_floor)
        fixes = localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor)
        row = {
            "network": error_metrics(truth, network(readings)),
            "refined": error_metrics(truth, fixes.positions),
        }
        if noise > 0 or noise_floor > 0:
            row["refined"]["calibration"] = calibration(truth, fixes)
        table[f"{noise:g}"] = row
        batches[noise] = readings

    # The noise-free tail: float64 should reach ~1e-9 m everywhere but z = 50 itself.
    truth = domain.sample(tail_points, rng)
    fixes = localizer.localize(physics.field(layout, truth), refine=True, noise=0.0)
    tail = error_metrics(truth, fixes.positions)
    tail["not_converged"] = int(sum("not-converged" in f for f in fixes.flags))

    # The Bayes bound, on the very readings every estimator sees (a paired comparison).
    bayes, by_path = {}, {}
    for noise in NOISE_LEVELS[1:]:
        truth, readings = fresh_readings(layout, domain, bayes_points, noise, rng, noise_floor)
        bound = bayes_bound(layout, domain, truth, readings, noise, noise_floor)
        if bundle.amortized is not None:
            by_path[f"{noise:g}"] = posterior_paths(
                localizer, truth, readings, noise, noise_floor, bound, batches[noise]
            )
        root = localizer.localize(readings, refine=True, noise=0.0).positions
        bayes[f"{noise:g}"] = {
            "points": bayes_points,
            "bayes": {"mae": bound["mae"], "rmse": bound["rmse"]},
            "network": error_metrics(truth, network(readings)),
            "root (maximum likelihood)": error_metrics(truth, root),
            "root clipped to domain": error_metrics(truth, np.clip(root, domain.min, domain.max)),
            "refined (default)": error_metrics(
                truth, localizer.localize(readings, refine=True, noise=noise, noise_floor=noise_floor).positions
            ),
        }
    depth = {
        f"{noise:g}": depth_aided(localizer, layout, domain, bayes_points, noise, noise_floor, rng)
        for noise in NOISE_LEVELS[1:]
    }

    # Readings from outside the domain must not come back as confident in-domain answers.
    outside = domain.sample(2000, rng) + rng.choice([-1, 1], (2000, 3)) * rng.uniform(15, 40, (2000, 3))
    outside = outside[~domain.contains(outside)]
    out_fixes = localizer.localize(physics.field(layout, outside), refine=True, noise=0.0)
    out_of_domain = {"points": int(len(outside)), "flagged_out": float(np.mean(~out_fixes.in_domain))}

    paths = trajectory_plot(bundle, network, 0.0, rng, path / "trajectories.png")
    metrics = {
        "evaluation": {
            "seed": seed,
            "points": points,
            "noise_floor": noise_floor,
            "by_noise": table,
            "noise_free_tail": tail,
            "bayes": bayes,
            **({"posterior_paths": by_path} if by_path else {}),
            "depth_aided": depth,
            "out_of_domain": out_of_domain,
            "trajectories": paths,
        }
    }
    update_metrics(path, metrics)
    write_report(bundle, metrics["evaluation"], path / "report.md")
    return metrics


def depth_report(sections: dict) -> list[str]:
    """The report's depth-aided section."""
    if not sections:
        return []
    first = next(iter(sections.values()))
    lines = [
        "",
        "## Depth-aided (z given: its true value plus depth noise)",
        "",
        f"{first['points']} fresh readings a noise level; z measured with std {first['z_std']} m. The bound is the "
        "depth-aided posterior median on a fine grid (training/bayes.py), on the same readings and depths.",
        "",
        "| noise | estimator | MAE x / y / z (m) | vs bound | 2-sigma coverage x / y / z |",
        "|---|---|---|---|---|",
    ]
    for noise, rows in sections.items():
        bound = np.array(rows["bayes"]["mae"])
        lines.append(
            f"| {float(noise):.0%} | depth-aided Bayes bound | {bound[0]:.3f} / {bound[1]:.3f} / {bound[2]:.3f} "
            "| 1.00 | |"
        )
        for label in ("refined with depth", "refined without depth"):
            mae = np.array(rows[label]["mae"])
            ratio = " / ".join(f"{r:.3f}" for r in mae / bound)
            cal = rows[label].get("calibration")
            cover = " / ".join(f"{c:.1%}" for c in cal["within_2sigma_per_axis"]) if cal else ""
            lines.append(
                f"| {float(noise):.0%} | {label} | {mae[0]:.3f} / {mae[1]:.3f} / {mae[2]:.3f} | {ratio} | {cover} |"
            )
    return lines


def paths_report(bundle: Bundle, sections: dict) -> list[str]:
    """The report's section on the two posterior paths, side by side."""
    if not sections or bundle.amortized is None:
        return []
    lo, hi = bundle.amortized.noise_levels
    lines = [
        "",
        "## Posterior paths: the amortized head and the sampler",
        "",
        f"The bundle's amortized head was trained for relative noise {lo:g} to {hi:g}. `amortized`: its answer "
        "with the Cramer-Rao std at it, rows whose answer does not explain the reading (chi-square gate) "
        "sampled instead; `sampled`: the importance sampler alone. Same readings as the bound above; "
        "readings/s on the test batch above, the network alone's beside it.",
        "",
        "| noise | path | MAE x / y / z (m) | vs bound | within 1 sigma x / y / z | within 2 sigma x / y / z "
        "| rows by path | readings/s | x network |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for noise, rows in sections.items():
        network = rows["network_readings_per_s"]
        for label in ("amortized", "sampled"):
            r = rows[label]
            mae, c = r["mae"], r["calibration"]
            shares = ", ".join(f"{name} {share:.1%}" for name, share in r["paths"].items())
            lines.append(
                f"| {float(noise):.0%} | {label} | {mae[0]:.3f} / {mae[1]:.3f} / {mae[2]:.3f} | "
                + " / ".join(f"{v:.3f}" for v in r["vs_bound"])
                + " | "
                + " / ".join(f"{v:.1%}" for v in c["within_1sigma_per_axis"])
                + " | "
                + " / ".join(f"{v:.1%}" for v in c["within_2sigma_per_axis"])
                + f" | {shares} | {r['readings_per_s']:,.0f} | {r['readings_per_s'] / network:.2f} |"
            )
    return lines


def write_report(bundle: Bundle, ev: dict, out: Path) -> None:
    m = bundle.manifest
    header = "| estimator | MAE x / y / z (m) | RMSE x / y / z (m) | 3-D p50 | p95 | p99 | max |"
    rule = "|---|---|---|---|---|---|---|"
    lines = [
        f"# {m.name} v{m.version}: evaluation",
        "",
        f"Preset `{m.training.get('preset')}`, trained {m.created.isoformat()} in "
        f"{m.training.get('train_seconds')} s on {m.training.get('device')}, "
        f"{m.training.get('train_points')} training points, noise {m.training.get('noise')}.",
        f"Fresh uniform random points: {ev['points']} per noise level (seed {ev['seed']}).",
        *(
            [f"Every reading also carries the sensor's absolute noise floor, {ev['noise_floor']:g} V/m per component."]
            if ev.get("noise_floor")
            else []
        ),
        "",
    ]
    for noise, rows in ev["by_noise"].items():
        lines += [f"## Test noise {float(noise):.0%}", "", header, rule]
        lines += [fmt_row(label, metrics) for label, metrics in rows.items()]
        if "calibration" in rows["refined"]:
            c = rows["refined"]["calibration"]
            lines += [
                "",
                f"Reported std: {c['within_1sigma']:.1%} of per-axis errors within 1 sigma, "
                f"{c['within_2sigma']:.1%} within 2 sigma (Gaussian: 68.3 %, 95.4 %).",
            ]
        lines.append("")
    t = ev["noise_free_tail"]
    lines += [
        f"## Noise-free refined tail ({t['points']} points)",
        "",
        f"3-D error: p50 {t['error_3d']['p50']:.2e} m, p99 {t['error_3d']['p99']:.2e} m, "
        f"p99.9 {t['error_3d']['p99.9']:.2e} m, max {t['error_3d']['max']:.2e} m; "
        f"{t['not_converged']} rows not converged.",
        "",
        "## The Bayes bound (same readings for every row)",
        "",
        "Per-axis MAE of the posterior median under a uniform prior on the domain, summed on a fine grid "
        "(training/bayes.py): no estimator can do better from one reading on average.",
        "",
        "| noise | estimator | MAE x / y / z (m) | vs bound |",
        "|---|---|---|---|",
    ]
    for noise, rows in ev["bayes"].items():
        bound = np.array(rows["bayes"]["mae"])
        lines.append(f"| {float(noise):.0%} | Bayes bound | {bound[0]:.3f} / {bound[1]:.3f} / {bound[2]:.3f} | 1.00 |")
        for label, metrics in rows.items():
            if label in ("bayes", "points"):
                continue
            mae = np.array(metrics["mae"])
            ratio = " / ".join(f"{r:.3f}" for r in mae / bound)
            lines.append(f"| {float(noise):.0%} | {label} | {mae[0]:.3f} / {mae[1]:.3f} / {mae[2]:.3f} | {ratio} |")
    lines += paths_report(bundle, ev.get("posterior_paths", {}))
    lines += depth_report(ev.get("depth_aided", {}))
    o = ev["out_of_domain"]
    lines += [
        "",
        f"Readings from {o['points']} points 15-40 m outside the domain: "
        f"{o['flagged_out']:.1%} answered `in_domain: false`.",
        "",
    ]
    lines += ["## Trajectories (noise-free, network)", "", header, rule]
    lines += [fmt_row(label, metrics) for label, metrics in ev["trajectories"].items()]
    lines += ["", "![trajectories](trajectories.png)", "", "## Training loss", "", "![loss](loss.png)", ""]
    out.write_text("\n".join(lines))
