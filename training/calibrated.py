"""`efiln calibrate`, end to end: a bundle and a survey in, the report out, the calibrated version written.

The new version keeps its parent's weights byte for byte (network and any
amortized head), normalization, architecture and training section: the
refinement runs on the layout's physics, so its answers follow the
calibrated field without retraining. Its layout is the calibrated one (the
tolerances kept as the plan stated them), its metrics are empty (the
parent's described the planned field), and its manifest's `calibration`
section records the survey's sha256 and the fit. The calibrated layout is
also written as layout.json beside it, for `efiln train --layout` when a
retrained network is wanted.
"""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from safetensors.numpy import load as load_safetensors

from efiln import layouts
from efiln.bundle import WEIGHTS, Bundle, BundleError, existing_versions, load_bundle, save_bundle
from efiln.calibration import CalibratedParameter, CalibrationModel
from efiln.network import AMORTIZED_PREFIX, Architecture, MinMax
from efiln.physics import Tolerances
from efiln.training.calibrate import DEFAULT_FIT, Fit, calibrate, report
from efiln.training.survey import DEFAULT_NOISE, Survey, read_survey

LAYOUT_FILE = "layout.json"
RELATIVE = {"currents", "gains"}  # kinds whose change reads as a percentage


def bundle_path(models_dir: Path | str, name: str, version: int | None = None) -> Path:
    """models_dir/name/version, the newest version when none is given (ValueError naming what is missing)."""
    versions = existing_versions(Path(models_dir) / name)
    if not versions:
        raise ValueError(f"no bundle named {name!r} under {models_dir}")
    if version is not None and version not in versions:
        raise ValueError(f"{name} has no version {version} (it has {', '.join(map(str, versions))})")
    return Path(models_dir) / name / str(version or versions[-1])


def tolerances_for(bundle: Bundle, **stds: float | None) -> Tolerances:
    """The layout's stated tolerances (the defaults where it states none), any given std replacing its own."""
    base = bundle.layout.tolerances or Tolerances()
    given = {k: float(v) for k, v in stds.items() if v is not None}
    bad = [k for k, v in given.items() if not v > 0]
    if bad:
        raise ValueError(f"the {', '.join(bad)} std must be > 0")
    return replace(base, **given)


def write(bundle: Bundle, result: Fit, survey: Survey, rep: dict) -> Path:
    """The calibrated version of `bundle`, beside it; returns its path."""
    tensors = load_safetensors((bundle.path / WEIGHTS).read_bytes())
    head = {k[len(AMORTIZED_PREFIX) :]: v for k, v in tensors.items() if k.startswith(AMORTIZED_PREFIX)}
    network = {k: v for k, v in tensors.items() if not k.startswith(AMORTIZED_PREFIX)}
    manifest = bundle.manifest
    layout = replace(result.layout, tolerances=bundle.layout.tolerances)
    calibration = CalibrationModel(
        based_on=manifest.version,
        survey_sha256=survey.sha256,
        survey_readings=len(survey),
        fit=list(result.params.fit),
        parameters=[
            CalibratedParameter(**{k: p[k] for k in ("name", "planned", "fitted", "std")}) for p in rep["parameters"]
        ],
        chi2_before=result.chi2_before,
        chi2_after=result.chi2_after,
        dof=result.dof,
        unseparated=rep["unseparated"],
        created=datetime.now(UTC).replace(microsecond=0),
    )
    layout_file = json.dumps(layouts.to_file_dict(layout, bundle.domain), indent=2) + "\n"
    return save_bundle(
        bundle.path.parent.parent,
        manifest.name,
        network,
        Architecture(**manifest.architecture.model_dump()),
        MinMax.from_dict(manifest.normalization.features.model_dump()),
        MinMax.from_dict(manifest.normalization.positions.model_dump()),
        layout,
        bundle.domain,
        manifest.training,
        metrics={},
        extra_files={LAYOUT_FILE: layout_file.encode()},
        amortized=manifest.amortized,
        amortized_tensors=head if manifest.amortized is not None else None,
        calibration=calibration,
    )


def run(
    model: str,
    survey: str,
    models_dir: str = "models",
    version: int | None = None,
    fit: str = ",".join(DEFAULT_FIT),
    noise: float = DEFAULT_NOISE,
    noise_floor: float = 0.0,
    position_std: float | None = None,
    current_std: float | None = None,
    gain_std: float | None = None,
    offset_std: float | None = None,
    site_heading: float | None = None,
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0),
    dry_run: bool = False,
) -> dict:
    """Fit the bundle's layout to the survey file; write the calibrated version unless `dry_run`. The report."""
    try:
        bundle = load_bundle(bundle_path(models_dir, model, version))
    except BundleError as exc:
        raise ValueError(str(exc)) from None
    data = read_survey(survey, noise=noise, noise_floor=noise_floor, heading_deg=site_heading, mount_deg=mount)
    tolerances = tolerances_for(bundle, position=position_std, current=current_std, gain=gain_std, offset=offset_std)
    result = calibrate(bundle.layout, data, fit, tolerances)
    warnings = layouts.check(result.layout, bundle.domain)  # LayoutError if the fit broke it (into the domain)
    rep = {
        "bundle": str(bundle.path),
        "survey": str(survey),
        "survey_sha256": data.sha256,
        "body_frame": data.body_frame,
        **report(result, len(data)),
        "warnings": warnings,
    }
    rep["written"] = None if dry_run else str(write(bundle, result, data, rep))
    return rep


def _value(row: dict, key: str) -> str:
    return f"{row[key]:.6g}"


def parameter_table(rep: dict) -> list[str]:
    out = [f"{'parameter':<12}{'planned':>13}{'fitted':>13}{'change':>21}{'std':>10}{'std/prior':>10}  correlations"]
    for p in rep["parameters"]:
        change = f"{p['change']:+.4g}"
        if p["kind"] in RELATIVE and p["planned"] != 0:
            change += f" ({100 * p['change'] / p['planned']:+.2f} %)"
        corr = ", ".join(f"{k} {v:+.2f}" for k, v in p["correlations"].items())
        line = (
            f"{p['name']:<12} {_value(p, 'planned'):>12} {_value(p, 'fitted'):>12} {change:>20}"
            f" {p['std']:>9.3g}{p['std'] / p['prior_std']:>10.2f}  {corr}"
        )
        out.append(line.rstrip())
    return out


def unseparated_lines(rep: dict) -> list[str]:
    groups = {kind: [u for u in rep["unseparated"] if u["kind"] == kind] for kind in ("prior", "correlated")}
    nulls = [u for u in rep["unseparated"] if u["kind"] == "null-direction"]
    if not rep["unseparated"]:
        return ["the survey separated every fitted parameter"]
    out = ["not separated by the survey:"]
    if groups["prior"]:
        named = ", ".join(f"{u['parameters'][0]} {u['std_over_prior']:.2f}" for u in groups["prior"])
        out.append(f"  set by the prior (posterior std over prior std > 0.7): {named}")
    if groups["correlated"]:
        named = ", ".join(
            f"{a}~{b} {u['correlation']:+.3f}" for u in groups["correlated"] for a, b in [u["parameters"]]
        )
        out.append(f"  correlated beyond 0.9: {named}")
    if nulls:
        out.append("  directions the survey knows less than the plan (its information < 1, tolerance units):")
    for u in nulls:
        parts = " ".join(f"{v:+.2f} {k}" for k, v in u["components"].items())
        meaning = f" -- {u['meaning']}" if "meaning" in u else ""
        out.append(f"    eigenvalue {max(u['eigenvalue'], 0.0):.3g}: {parts}{meaning}")
    return out


def format_report(rep: dict) -> str:
    """The report of `run` as text."""
    tol = rep["tolerances"]
    out = [
        f"calibration of {rep['bundle']} on {rep['survey']} ({rep['readings']} readings, "
        f"{rep['body_frame']} body-frame; sha256 {rep['survey_sha256'][:12]})",
        f"fitted: {', '.join(rep['fit'])} ({len(rep['parameters'])} parameters); priors: position "
        f"{tol['position']:g} m, current {100 * tol['current']:g} %, gain {100 * tol['gain']:g} %, "
        f"offset {tol['offset']:g} V/m",
        f"chi2 before: {rep['chi2_before']:.1f} over {rep['dof_before']} dof "
        f"(chi2/dof {rep['chi2_before'] / rep['dof_before']:.3g}, p = {rep['p_before']:.3g})",
        f"chi2 after:  {rep['chi2_after']:.1f} over {rep['dof']:.1f} dof "
        f"(chi2/dof {rep['chi2_after'] / rep['dof']:.3g}, p = {rep['p_after']:.3g}); "
        f"prior term {rep['prior_chi2']:.2f}",
        "",
        *parameter_table(rep),
        "",
        *unseparated_lines(rep),
        "",
        *(f"warning: {w}" for w in rep["warnings"]),
        f"written: {rep['written']}" if rep["written"] else "dry run: nothing written",
    ]
    return "\n".join(out)
