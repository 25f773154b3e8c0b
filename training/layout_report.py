"""`efiln layout report LAYOUT`: how well a layout can localize, before training it.

The Cramer-Rao bound at the stated relative noise gives, at every point of a
grid over the domain, the smallest 1-sigma 3-D error any unbiased method can
reach from one reading (the refined answers of a trained bundle sit at this
bound; see the README). The report maps it on slices, gives the share of the
domain under 0.5 / 1 / 2 m, and finds where a coordinate is unobservable:
where the Jacobian dE/dp is singular, a direction in space changes the
reading not at all. E is the gradient of a harmonic potential, so its
Jacobian has trace 0 and its determinant changes sign only across a surface
where it is singular: a domain whose determinant takes both signs is crossed
by such a surface (the paper's pair: the midplane z = 50).

With a sensor's absolute noise floor (V/m) the bound uses sigma_i^2 =
(noise |E_i|)^2 + floor^2, and the report marks where the field itself falls
below BELOW_FLOOR_MULTIPLE floors: there the solver flags every reading
`below-noise-floor` and no fix is valid, which is where the layout stops
working.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from efiln import layouts  # noqa: E402
from efiln.kernels import BELOW_FLOOR_MULTIPLE  # noqa: E402
from efiln.physics import Domain, Layout, field_stacked  # noqa: E402
from efiln.uncertainty import fisher_covariance  # noqa: E402

THRESHOLDS = (0.5, 1.0, 2.0)
UNOBSERVABLE_SHARE_OF_SPAN = 0.25  # a 1-sigma spread beyond a quarter of the domain: no position


def grid_axes(domain: Domain, points_per_axis: int) -> list[np.ndarray]:
    return [np.linspace(lo, hi, points_per_axis) for lo, hi in zip(domain.min, domain.max, strict=False)]


def analyse(layout: Layout, domain: Domain, noise: float, points_per_axis: int = 41, noise_floor: float = 0.0) -> dict:
    """Bound maps and figures on a regular grid (points_per_axis^3 points); noise_floor in V/m."""
    axes = grid_axes(domain, points_per_axis)
    grid = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(3, -1)
    with np.errstate(all="ignore"):
        if noise_floor > 0:
            cov = fisher_covariance(layout, grid, noise, noise_floor=noise_floor)
        else:
            cov = noise * noise * fisher_covariance(layout, grid, 0.0)
        e, jac = field_stacked(layout, grid, jacobian=True)
    below = np.sqrt(np.einsum("in,in->n", e, e)) < BELOW_FLOOR_MULTIPLE * noise_floor
    error_3d = np.sqrt(np.einsum("iin->n", cov))
    eigval, eigvec = np.linalg.eigh(np.moveaxis(cov, -1, 0))
    worst_std, worst_dir = np.sqrt(np.maximum(eigval[:, -1], 0)), eigvec[:, :, -1]
    span = float(np.max(np.subtract(domain.max, domain.min)))
    unobservable = ~(worst_std <= UNOBSERVABLE_SHARE_OF_SPAN * span)
    det = np.linalg.det(np.moveaxis(jac, -1, 0))
    points = grid.T
    regions = {}
    if unobservable.any():
        bad = points[unobservable]
        # the axis the worst direction mostly points along, with how often
        along = np.bincount(np.argmax(np.abs(worst_dir[unobservable]), axis=1), minlength=3)
        regions = {
            "share": float(unobservable.mean()),
            "bounding_box": {"min": bad.min(axis=0).round(2).tolist(), "max": bad.max(axis=0).round(2).tolist()},
            "z_levels": sorted(set(np.round(bad[:, 2], 2).tolist()))[:12],
            "mostly_along": {"xyz"[a]: int(n) for a, n in enumerate(along) if n},
        }
    return {
        "axes": axes,
        "error_3d": error_3d.reshape([points_per_axis] * 3),
        "unobservable": unobservable.reshape([points_per_axis] * 3),
        "below_floor": below.reshape([points_per_axis] * 3),
        "below_floor_share": float(below.mean()),
        "percentiles": {p: float(np.percentile(error_3d, p)) for p in (50, 90, 95, 99)},
        "max": float(np.max(error_3d)),
        "shares": {t: float(np.mean(error_3d < t)) for t in THRESHOLDS},
        "regions": regions,
        "jacobian_sign_changes": bool((det > 0).any() and (det < 0).any()),
    }


def plot(result: dict, domain: Domain, layout: Layout, path: Path, title: str) -> None:
    x, y, z = result["axes"]
    n = len(z)
    levels = [int(round(f * (n - 1))) for f in (0.25, 0.5, 0.75)]
    error = np.clip(result["error_3d"], 1e-3, 1e4)
    norm = LogNorm(vmin=max(error.min(), 1e-2), vmax=max(min(error.max(), 1e3), 1.0))
    fig, panels = plt.subplots(1, 4, figsize=(18, 4.6), constrained_layout=True)
    for ax, k in zip(panels[:3], levels, strict=False):
        image = ax.pcolormesh(x, y, error[:, :, k].T, norm=norm, cmap="viridis", shading="auto")
        ax.contour(x, y, result["unobservable"][:, :, k].T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
        if result["below_floor"][:, :, k].any():
            ax.contourf(x, y, result["below_floor"][:, :, k].T.astype(float), levels=[0.5, 1.5], colors="white")
        ax.set_title(f"plan at z = {z[k]:.1f} m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    mid = n // 2
    side = panels[3]
    image = side.pcolormesh(x, z, error[:, mid, :].T, norm=norm, cmap="viridis", shading="auto")
    side.contour(x, z, result["unobservable"][:, mid, :].T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
    if result["below_floor"][:, mid, :].any():
        side.contourf(x, z, result["below_floor"][:, mid, :].T.astype(float), levels=[0.5, 1.5], colors="white")
    side.set_title(f"side at y = {y[mid]:.1f} m")
    side.set_xlabel("x (m)")
    side.set_ylabel("z (m)")
    side.set_aspect("equal")
    for e in layout.electrodes:  # electrodes outside the panels' ranges are left out
        px, py, pz = e.position
        if domain.min[0] <= px <= domain.max[0] and domain.min[2] <= pz <= domain.max[2]:
            side.plot(px, pz, "s", color="orange")
    fig.colorbar(image, ax=panels, label="Cramer-Rao 1-sigma 3-D error (m)", shrink=0.9)
    fig.suptitle(title + " (red: a coordinate unobservable; white: field below the noise floor)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(
    layout_name: str, noise: float, out: Path | str, points_per_axis: int = 41, noise_floor: float = 0.0
) -> Path:
    layout, domain, warnings = layouts.load(layout_name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = analyse(layout, domain, noise, points_per_axis, noise_floor)
    title = f"layout {layout_name}: {len(layout.electrodes)} electrodes, {layout.medium}, {noise:.0%} noise"
    if noise_floor > 0:
        title += f", floor {noise_floor:.3g} V/m"
    plot(result, domain, layout, out / "bound.png", title)
    regions = result["regions"]
    lines = [
        f"# Layout report: {layout_name}",
        "",
        f"{len(layout.electrodes)} electrodes, {layout.medium} medium, "
        f"domain {list(domain.min)} .. {list(domain.max)} m;",
        f"relative noise {noise:.1%} per component (sigma_i = noise x |E_i|); grid of {points_per_axis}^3 points.",
        *(
            [
                f"Sensor noise floor {noise_floor:.3g} V/m: sigma_i^2 = (noise x |E_i|)^2 + floor^2. "
                f"The field is below {BELOW_FLOOR_MULTIPLE:g} floors (every reading flagged `below-noise-floor`, "
                f"no valid fix) on **{100 * result['below_floor_share']:.1f} %** of the grid."
            ]
            if noise_floor > 0
            else []
        ),
        "",
        "| electrode | position (m) | strength |",
        "| --- | --- | --- |",
        *[
            f"| {i} | {list(e.position)} | {e.strength:g} {'A' if layout.medium == 'conductive' else 'C'} |"
            for i, e in enumerate(layout.electrodes)
        ],
        "",
        "Cramer-Rao 1-sigma 3-D error over the domain:",
        "",
        "| p50 | p90 | p95 | p99 | max |",
        "| --- | --- | --- | --- | --- |",
        "| "
        + " | ".join(f"{result['percentiles'][p]:.3g} m" for p in (50, 90, 95, 99))
        + f" | {result['max']:.3g} m |",
        "",
        "Share of the domain where it is under: "
        + ", ".join(f"{t} m: {100 * s:.1f} %" for t, s in result["shares"].items()),
        "",
    ]
    if regions:
        lines += [
            f"**Unobservable regions** (1-sigma beyond {UNOBSERVABLE_SHARE_OF_SPAN:.0%} of the domain's span): "
            f"{100 * regions['share']:.2f} % of the grid, "
            f"inside {regions['bounding_box']['min']} .. {regions['bounding_box']['max']}, "
            f"at z levels {regions['z_levels']}; the lost direction is mostly along {regions['mostly_along']}.",
        ]
    else:
        lines += ["**No unobservable region** on the grid."]
    lines += [
        "",
        "The Jacobian's determinant "
        + (
            "**changes sign** inside the domain: a surface where it is singular crosses it."
            if result["jacobian_sign_changes"]
            else "keeps one sign over the domain: no singular surface crosses it."
        ),
        "",
        *([f"Warnings: {'; '.join(warnings)}", ""] if warnings else []),
        "![bound maps](bound.png)",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    keys = ("percentiles", "max", "shares", "regions", "jacobian_sign_changes", "below_floor_share")
    summary = {k: result[k] for k in keys} | {"noise": noise, "noise_floor": noise_floor}
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    return out / "report.md"
