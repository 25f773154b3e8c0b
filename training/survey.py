"""A survey: readings at known positions, read from a file, and how well a layout explains them.

The file is JSON Lines, one reading a line:

    {"position": [x, y, z], "field": [ex, ey, ez], "attitude": [roll, pitch, yaw], "noise": 0.01,
     "noise_floor": 0.0}

`position` in m in the layout frame; `field` what the sensor read, V/m; with
`attitude` (degrees, efiln.attitude's conventions, taken as exact) the field is
a body-frame reading in the sensor's frame, else it is in the layout frame;
`noise` its relative noise level and `noise_floor` its absolute floor (V/m),
both defaulting to the command line's. A sensor reads m = gain * F + offset of
the field F in its own frame, so under a layout the reading predicted at p is
sensor.measure(R^T E(p)) with R the reading's sensor-to-layout rotation
(identity for a layout-frame reading). Each residual is normalized by the
noise of the measured reading, sigma_i^2 = (noise max(|m_i|, guard |m|))^2 +
floor^2 (efiln.uncertainty's model), which does not depend on the layout, so
a fit's Jacobian is the prediction's divided by it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy import stats

from efiln import physics
from efiln.attitude import Attitude, AttitudeError
from efiln.uncertainty import RELATIVE_GUARD

DEFAULT_NOISE = 0.01
DUE_P = 0.001  # a survey less likely than this under the layout says a calibration is due (the project's p)
WORST = 5  # the readings the report lists


class SurveyError(ValueError):
    """A survey file that cannot be used, with the line and what is wrong."""


class _Reading(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    position: tuple[float, float, float]
    field: tuple[float, float, float]
    attitude: tuple[float, float, float] | None = None
    noise: float | None = Field(None, ge=0)
    noise_floor: float | None = Field(None, ge=0)


@dataclass(frozen=True)
class Survey:
    """A survey's N readings: positions, readings (N, 3); rotations (N, 3, 3) sensor-to-layout (identity for
    layout-frame rows); sigma (N, 3) each component's noise std; lines (N,) their line numbers in the file."""

    positions: np.ndarray
    readings: np.ndarray
    rotations: np.ndarray
    sigma: np.ndarray
    lines: np.ndarray
    sha256: str

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def body_frame(self) -> int:
        """How many readings are body-frame ones."""
        return int(np.sum(np.any(self.rotations != np.eye(3), axis=(1, 2))))


def parse_line(number: int, text: str) -> _Reading:
    try:
        return _Reading.model_validate(json.loads(text))
    except json.JSONDecodeError as exc:
        raise SurveyError(f"line {number}: not valid JSON ({exc.msg})") from None
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'reading'}: {e['msg']}" for e in exc.errors())
        raise SurveyError(f"line {number}: {problems}") from None


def parse_survey(
    content: bytes,
    noise: float = DEFAULT_NOISE,
    noise_floor: float = 0.0,
    heading_deg: float | None = None,
    mount_deg=(0.0, 0.0, 0.0),
) -> Survey:
    """A survey from a JSON Lines file's bytes; blank lines are skipped but counted. SurveyError naming the line."""
    try:
        text = content.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SurveyError(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    rows = [(n, parse_line(n, line)) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
    if not rows:
        raise SurveyError("the survey has no readings")
    lines = np.array([n for n, _ in rows])
    levels = np.array([noise if r.noise is None else r.noise for _, r in rows], dtype=np.float64)
    floors = np.array([noise_floor if r.noise_floor is None else r.noise_floor for _, r in rows], dtype=np.float64)
    readings = np.array([r.field for _, r in rows], dtype=np.float64)
    silent = (levels == 0) & (floors == 0)
    if silent.any():
        raise SurveyError(f"line {lines[np.argmax(silent)]}: a reading needs a noise level or a noise floor above 0")
    if not np.all(np.any(readings != 0, axis=1) | (floors > 0)):
        raise SurveyError(f"line {lines[np.argmax(~np.any(readings != 0, axis=1))]}: a zero field with no noise floor")
    attitude = np.array([(np.nan,) * 3 if r.attitude is None else r.attitude for _, r in rows], dtype=np.float64)
    return Survey(
        positions=np.array([r.position for _, r in rows], dtype=np.float64),
        readings=readings,
        rotations=rotations(attitude, lines, heading_deg, mount_deg),
        sigma=noise_sigma(readings, levels, floors),
        lines=lines,
        sha256=hashlib.sha256(content).hexdigest(),
    )


def read_survey(path: Path | str, **kwargs) -> Survey:
    """parse_survey of a file (SurveyError naming the file and line)."""
    try:
        content = Path(path).read_bytes()
    except OSError as exc:
        raise SurveyError(f"{path}: cannot read it ({exc.strerror})") from None
    try:
        return parse_survey(content, **kwargs)
    except SurveyError as exc:
        raise SurveyError(f"{path}: {exc}") from None


def rotations(attitude_deg: np.ndarray, lines: np.ndarray, heading_deg: float | None, mount_deg) -> np.ndarray:
    """Sensor-to-layout rotations (N, 3, 3): the attitude's for rows that state one, identity otherwise."""
    out = np.broadcast_to(np.eye(3), (len(attitude_deg), 3, 3)).copy()
    stated = ~np.isnan(attitude_deg).any(axis=1)
    if not stated.any():
        return out
    if heading_deg is None:
        raise SurveyError(
            f"line {lines[np.argmax(stated)]} states an attitude (a body-frame reading): the site heading is needed "
            "to turn it into the layout frame (--site-heading DEG)"
        )
    try:
        attitude = Attitude.from_degrees(attitude_deg[stated], 0.0, mount_deg, heading_deg)
    except AttitudeError as exc:
        raise SurveyError(str(exc)) from None
    out[stated] = attitude.rotation()
    return out


def noise_sigma(readings: np.ndarray, levels: np.ndarray, floors: np.ndarray) -> np.ndarray:
    """sigma_i = sqrt((level max(|m_i|, guard |m|))^2 + floor^2) per row (N, 3): efiln.uncertainty.sigma's
    model with a level and a floor per reading."""
    guard = RELATIVE_GUARD * np.linalg.norm(readings, axis=1, keepdims=True)
    relative = levels[:, None] * np.maximum(np.abs(readings), guard)
    return np.sqrt(relative * relative + floors[:, None] ** 2)


def sensor_frame(survey: Survey, fields: np.ndarray) -> np.ndarray:
    """Layout-frame vectors (N, 3, ...) turned into each reading's sensor frame, R^T v."""
    return np.einsum("nji,nj...->ni...", survey.rotations, fields)


def predict(layout: physics.Layout, survey: Survey) -> np.ndarray:
    """What the sensor would read (N, 3) at the survey's positions under `layout` (its sensor included)."""
    fields = physics.field(layout, survey.positions)
    if not np.isfinite(fields).all():
        bad = int(np.argmax(~np.isfinite(fields).all(axis=1)))
        raise SurveyError(f"line {survey.lines[bad]}: the position is on an electrode (the field is infinite there)")
    return layout.sensor.measure(sensor_frame(survey, fields))


def normalized_residuals(layout: physics.Layout, survey: Survey) -> np.ndarray:
    """(predicted - measured) / sigma (N, 3)."""
    return (predict(layout, survey) - survey.readings) / survey.sigma


def chi_square_p(chi2: float, dof: float) -> float:
    """The probability of a chi-square this large or larger at `dof` degrees of freedom."""
    return float(stats.chi2.sf(chi2, dof)) if dof > 0 else float("nan")


def verdict(chi2: float, dof: float) -> str:
    p = chi_square_p(chi2, dof)
    if p >= DUE_P:
        return f"the layout explains the survey (chi2/dof = {chi2 / dof:.3g}, p = {p:.3g})"
    return f"calibration due: chi2/dof = {chi2 / dof:.3g}, p = {p:.3g}"


def explain(layout: physics.Layout, survey: Survey, fitted_dof: float | None = None) -> dict:
    """How well `layout` explains `survey`: chi-square, dof, p, the worst rows. dof is every component's
    unless the layout was fitted to this very survey: then its fit's (`fitted_dof`, fewer)."""
    residuals = normalized_residuals(layout, survey)
    per_row = np.sum(residuals * residuals, axis=1)
    chi2, dof = float(per_row.sum()), 3 * len(survey) if fitted_dof is None else fitted_dof
    worst = np.argsort(per_row)[::-1][:WORST]
    return {
        "readings": len(survey),
        "body_frame": survey.body_frame,
        "survey_sha256": survey.sha256,
        "chi2": chi2,
        "dof": dof,
        "fitted_to_it": fitted_dof is not None,
        "chi2_per_dof": chi2 / dof,
        "p": chi_square_p(chi2, dof),
        "worst": [
            {"line": int(survey.lines[i]), "position": survey.positions[i].tolist(), "chi2": float(per_row[i])}
            for i in worst
        ],
        "verdict": verdict(chi2, dof),
    }


def format_explain(report: dict, name: str = "") -> str:
    """The report of `explain` as text."""
    out = [
        f"survey of {report['readings']} readings ({report['body_frame']} body-frame) against {name or 'the layout'}",
        f"chi2 = {report['chi2']:.1f} over {report['dof']:.4g} dof: chi2/dof = {report['chi2_per_dof']:.3f}, "
        f"p = {report['p']:.3g}"
        + (" (this survey calibrated the layout: dof are its fit's)" if report["fitted_to_it"] else ""),
        "worst readings (chi2 of 3 components, expected ~3):",
    ]
    out += [
        f"  line {w['line']:>5}  at ({', '.join(f'{c:.1f}' for c in w['position'])})  chi2 {w['chi2']:.1f}"
        for w in report["worst"]
    ]
    return "\n".join([*out, report["verdict"]])
