"""The evaluation's report: report.md and trajectories.png from the figures training/metrics.py computes.

Rendering only: every number it writes is already in the manifest's `evaluation` section.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from efiln.bundle import Bundle

HEADER = "| estimator | MAE x / y / z (m) | RMSE x / y / z (m) | 3-D p50 | p95 | p99 | max |"
RULE = "|---|---|---|---|---|---|---|"
DEPTH_ROWS = ("refined with depth", "refined without depth")


def fmt_row(label: str, m: dict) -> str:
    mae, rmse, e = m["mae"], m["rmse"], m["error_3d"]
    return (
        f"| {label} | {mae[0]:.4f} / {mae[1]:.4f} / {mae[2]:.4f} | "
        f"{rmse[0]:.4f} / {rmse[1]:.4f} / {rmse[2]:.4f} | "
        f"{e['p50']:.4f} | {e['p95']:.4f} | {e['p99']:.4f} | {e['max']:.4f} |"
    )


def _triple(values, spec: str = ".3f") -> str:
    return " / ".join(f"{v:{spec}}" for v in values)


def plot_trajectories(flown: dict, results: dict, noise: float, path: Path) -> None:
    """Real against predicted for each flown path (the paper's Fig. 4), one 3-D panel a path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 5))
    for i, (label, (truth, predicted)) in enumerate(flown.items()):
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


def header_report(bundle: Bundle, ev: dict) -> list[str]:
    """The report's title and what was evaluated: the bundle's training record, the points, the floor."""
    m = bundle.manifest
    lines = [
        f"# {m.name} v{m.version}: evaluation",
        "",
        f"Preset `{m.training.get('preset')}`, trained {m.created.isoformat()} in "
        f"{m.training.get('train_seconds')} s on {m.training.get('device')}, "
        f"{m.training.get('train_points')} training points, noise {m.training.get('noise')}.",
        f"Fresh uniform random points: {ev['points']} per noise level (seed {ev['seed']}).",
    ]
    if ev.get("noise_floor"):
        lines.append(
            f"Every reading also carries the sensor's absolute noise floor, {ev['noise_floor']:g} V/m per component."
        )
    return [*lines, ""]


def noise_report(by_noise: dict) -> list[str]:
    """A table a test noise level, with the reported std's calibration where it was measured."""
    lines = []
    for noise, rows in by_noise.items():
        lines += [f"## Test noise {float(noise):.0%}", "", HEADER, RULE]
        lines += [fmt_row(label, metrics) for label, metrics in rows.items()]
        if "calibration" in rows["refined"]:
            c = rows["refined"]["calibration"]
            lines += [
                "",
                f"Reported std: {c['within_1sigma']:.1%} of per-axis errors within 1 sigma, "
                f"{c['within_2sigma']:.1%} within 2 sigma (Gaussian: 68.3 %, 95.4 %).",
            ]
        lines.append("")
    return lines


def tail_report(t: dict) -> list[str]:
    """The noise-free refined tail's percentiles."""
    e = t["error_3d"]
    return [
        f"## Noise-free refined tail ({t['points']} points)",
        "",
        f"3-D error: p50 {e['p50']:.2e} m, p99 {e['p99']:.2e} m, p99.9 {e['p99.9']:.2e} m, max {e['max']:.2e} m; "
        f"{t['not_converged']} rows not converged.",
        "",
    ]


def vs_bound_rows(noise: str, rows: dict, bound_label: str, labels, extra=None) -> list[str]:
    """A noise level's rows in a table against the bound: the bound's own, then each estimator's MAE and its
    ratio to the bound's, with `extra(metrics)` as one more cell where given."""
    bound = np.array(rows["bayes"]["mae"])
    lines = [f"| {float(noise):.0%} | {bound_label} | {_triple(bound)} | 1.00 |" + (" |" if extra else "")]
    for label in labels:
        mae = np.array(rows[label]["mae"])
        cell = f" {extra(rows[label])} |" if extra else ""
        lines.append(f"| {float(noise):.0%} | {label} | {_triple(mae)} | {_triple(mae / bound)} |{cell}")
    return lines


def coverage(metrics: dict) -> str:
    """The 2-sigma coverage per axis, where the calibration was measured."""
    cal = metrics.get("calibration")
    return _triple(cal["within_2sigma_per_axis"], ".1%") if cal else ""


def bayes_report(sections: dict) -> list[str]:
    """Each estimator's MAE against the Bayes bound's on the same readings."""
    lines = [
        "## The Bayes bound (same readings for every row)",
        "",
        "Per-axis MAE of the posterior median under a uniform prior on the domain, summed on a fine grid "
        "(training/bayes.py): no estimator can do better from one reading on average.",
        "",
        "| noise | estimator | MAE x / y / z (m) | vs bound |",
        "|---|---|---|---|",
    ]
    for noise, rows in sections.items():
        estimators = [label for label in rows if label not in ("bayes", "points")]
        lines += vs_bound_rows(noise, rows, "Bayes bound", estimators)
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
            c = r["calibration"]
            shares = ", ".join(f"{name} {share:.1%}" for name, share in r["paths"].items())
            lines.append(
                f"| {float(noise):.0%} | {label} | {_triple(r['mae'])} | {_triple(r['vs_bound'])} | "
                f"{_triple(c['within_1sigma_per_axis'], '.1%')} | {_triple(c['within_2sigma_per_axis'], '.1%')} "
                f"| {shares} | {r['readings_per_s']:,.0f} | {r['readings_per_s'] / network:.2f} |"
            )
    return lines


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
        lines += vs_bound_rows(noise, rows, "depth-aided Bayes bound", DEPTH_ROWS, coverage)
    return lines


def body_frame_report(section: dict | None) -> list[str]:
    """The report's body-frame section: the solver with the attitude's std stated and ignored, against the bound."""
    if not section:
        return []
    bound, speed = section["bayes"], section["readings_per_s"]
    lines = [
        "",
        "## Body-frame readings with an attitude error",
        "",
        f"{section['points']} readings as a vehicle's sensor sees them (roll and pitch within +-15 degrees, any yaw, "
        f"site heading {section['site_heading_deg']:g} degrees), {section['noise']:.0%} noise per sensor channel, "
        f"the stated attitude's error std {_triple(section['attitude_std_deg'], 'g')} degrees. The bound integrates "
        f"the attitude error: per grid point the likelihood averaged over {bound['draws']} attitude draws "
        f"(training/bayes.py, grid {bound['grid']}^3). Readings/s on {speed['batch']} readings.",
        "",
        "| estimator | MAE x / y / z (m) | vs bound | 2-sigma coverage x / y / z | valid |",
        "|---|---|---|---|---|",
        f"| Bayes bound (attitude error integrated) | {_triple(bound['mae'])} | 1.00 | | |",
    ]
    for label in ("attitude std stated", "attitude error ignored"):
        r = section[label]
        lines.append(
            f"| {label} | {_triple(r['mae'])} | {_triple(r['vs_bound'])} | "
            f"{_triple(r['within_2sigma_per_axis'], '.1%')} | {r['valid']:.1%} |"
        )
    lines += [
        "",
        f"Readings/s: refined with the attitude stated {speed['refined']:,.0f}, the network alone (refine off) "
        f"{speed['network']:,.0f} ({speed['refined'] / speed['network']:.2f} x).",
    ]
    return lines


def write_report(bundle: Bundle, ev: dict, out: Path) -> None:
    """report.md: every section of the evaluation `ev` (the manifest's), in reading order."""
    o = ev["out_of_domain"]
    lines = [
        *header_report(bundle, ev),
        *noise_report(ev["by_noise"]),
        *tail_report(ev["noise_free_tail"]),
        *bayes_report(ev["bayes"]),
        *paths_report(bundle, ev.get("posterior_paths", {})),
        *depth_report(ev.get("depth_aided", {})),
        *body_frame_report(ev.get("body_frame")),
        "",
        f"Readings from {o['points']} points 15-40 m outside the domain: "
        f"{o['flagged_out']:.1%} answered `in_domain: false`.",
        "",
        "## Trajectories (noise-free, network)",
        "",
        HEADER,
        RULE,
        *(fmt_row(label, metrics) for label, metrics in ev["trajectories"].items()),
        "",
        "![trajectories](trajectories.png)",
        "",
        "## Training loss",
        "",
        "![loss](loss.png)",
        "",
    ]
    out.write_text("\n".join(lines))
