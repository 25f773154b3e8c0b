"""`efiln calibrate`: the layout as it is laid, fitted to a survey, written as a new version of the bundle.

What is fitted (`fit`): each electrode's current, each electrode's x, y, z,
the sensor's three gains and three offsets. Each parameter is the plan plus
its tolerance times x (relative ones times |plan|), and the fit solves for x:
the prior, the layout's stated tolerances (efiln.physics.Tolerances, its
defaults where the layout states none), is then one residual x per parameter
beside the survey's normalized residuals, and x's covariance is
(J^T J)^-1 of the whole stack. scipy's least_squares solves it with the
analytic Jacobian: a source's field is linear in its current, and moving a
source by d moves its field by -dE/dp d.

What the survey could not separate (`unseparated`) is named three ways: a
parameter whose posterior std is over PRIOR_SHARE of its prior's (the prior
set it), a pair correlated beyond CORRELATED, and the directions of the
survey's information alone (J_d^T J_d, tolerance units) under 1, i.e. where
the survey knows less than the plan did, by their largest components. One is
exact: every current times k and every gain over k read the same.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from efiln import physics
from efiln.physics import Electrode, Layout, Sensor, Tolerances
from efiln.training.survey import Survey, chi_square_p, normalized_residuals, predict, sensor_frame

KINDS = ("currents", "positions", "gains", "offsets")
DEFAULT_FIT = ("currents", "positions", "gains")
PRIOR_SHARE = 0.7  # posterior std over prior std above which the prior, not the survey, set a parameter
CORRELATED = 0.9  # |correlation| above which a pair is not separated
NULL_EIGENVALUE = 1.0  # survey information (tolerance units) below which a direction is the prior's
COMPONENT_SHARE = 0.3  # a null direction is named by its components at least this share of its largest
AXES = "xyz"
SCALE_MEANING = "the common scale of all currents against the gains (currents x k, gains / k read the same)"


def parse_fit(text: str | tuple[str, ...]) -> tuple[str, ...]:
    """The kinds to fit from 'currents,positions,...' (ValueError naming an unknown one)."""
    kinds = tuple(k.strip() for k in text.split(",")) if isinstance(text, str) else tuple(text)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise ValueError(f"--fit: unknown {unknown or 'nothing'}; choose from {', '.join(KINDS)}")
    return tuple(k for k in KINDS if k in kinds)


@dataclass(frozen=True)
class Parameters:
    """The fitted parameters: value = planned + scale * x, scale = tolerance (times |plan| for relative ones)."""

    layout: Layout
    fit: tuple[str, ...]
    tolerances: Tolerances
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    planned: np.ndarray
    scale: np.ndarray

    @classmethod
    def of(cls, layout: Layout, fit: tuple[str, ...], tolerances: Tolerances) -> Parameters:
        """Relative parameters scale with their plan's sign, so x > 0 is always a stronger current or gain; an
        electrode of zero strength has no current to fit (it adds nothing)."""
        rows: list[tuple[str, str, float, float]] = []  # name, kind, planned, scale
        if "currents" in fit:
            rows += [(f"current[{i}]", "currents", e.strength, e.strength * tolerances.current)
                     for i, e in enumerate(layout.electrodes) if e.strength != 0]  # fmt: skip
        if "positions" in fit:
            rows += [(f"{a}[{i}]", "positions", e.position[k], tolerances.position)
                     for i, e in enumerate(layout.electrodes) for k, a in enumerate(AXES)]  # fmt: skip
        if "gains" in fit:
            rows += [
                (f"gain[{a}]", "gains", g, g * tolerances.gain) for a, g in zip(AXES, layout.sensor.gain, strict=True)
            ]
        if "offsets" in fit:
            rows += [
                (f"offset[{a}]", "offsets", o, tolerances.offset)
                for a, o in zip(AXES, layout.sensor.offset, strict=True)
            ]
        names, kinds, planned, scale = zip(*rows, strict=True)
        return cls(layout, fit, tolerances, names, kinds, np.array(planned), np.array(scale))

    def values(self, x: np.ndarray) -> np.ndarray:
        return self.planned + self.scale * x

    def layout_at(self, x: np.ndarray) -> Layout:
        """The plan with the parameters at x."""
        plan, value = self.layout, dict(zip(self.names, self.values(x), strict=True))
        electrodes = tuple(
            Electrode(
                tuple(value.get(f"{a}[{i}]", e.position[k]) for k, a in enumerate(AXES)),
                value.get(f"current[{i}]", e.strength),
            )
            for i, e in enumerate(plan.electrodes)
        )
        sensor = Sensor(
            physics.vector3(value.get(f"gain[{a}]", g) for a, g in zip(AXES, plan.sensor.gain, strict=True)),
            physics.vector3(value.get(f"offset[{a}]", o) for a, o in zip(AXES, plan.sensor.offset, strict=True)),
        )
        return replace(plan, electrodes=electrodes, sensor=sensor)

    def scale_direction(self) -> np.ndarray | None:
        """The exact degeneracy in x units, unit length: every current x (1 + eps), every gain x (1 - eps)
        (None unless both are fitted)."""
        if "currents" not in self.fit or "gains" not in self.fit:
            return None
        kinds = np.array(self.kinds)
        tol = self.tolerances
        direction = np.where(kinds == "currents", 1 / tol.current, 0.0) - np.where(kinds == "gains", 1 / tol.gain, 0.0)
        return direction / np.linalg.norm(direction)


def data_jacobian(params: Parameters, x: np.ndarray, survey: Survey) -> np.ndarray:
    """d(normalized residuals)/dx (3N, P), analytic."""
    layout = params.layout_at(x)
    gain = np.asarray(layout.sensor.gain)
    n = len(survey)
    columns: dict[str, np.ndarray] = {}  # each (N, 3): the reading's derivative by the parameter's value
    for i, e in enumerate(layout.electrodes):
        unit = Layout((Electrode(e.position, 1.0),), layout.medium, layout.constant)  # the field is linear in I
        fields, jac = physics.field_and_jacobian(unit, survey.positions)
        columns[f"current[{i}]"] = gain * sensor_frame(survey, fields)
        moved = gain[None, :, None] * sensor_frame(survey, -e.strength * jac)  # (N, 3 components, 3 axes)
        for k, a in enumerate(AXES):
            columns[f"{a}[{i}]"] = moved[:, :, k]
    seen = sensor_frame(survey, physics.field(layout, survey.positions))
    for k, a in enumerate(AXES):
        columns[f"gain[{a}]"] = np.zeros((n, 3))
        columns[f"gain[{a}]"][:, k] = seen[:, k]
        columns[f"offset[{a}]"] = np.zeros((n, 3))
        columns[f"offset[{a}]"][:, k] = 1.0
    jac = np.stack([columns[name] / survey.sigma for name in params.names], axis=-1)  # (N, 3, P)
    return jac.reshape(3 * n, -1) * params.scale


@dataclass(frozen=True)
class Fit:
    params: Parameters
    x: np.ndarray
    covariance: np.ndarray  # of x (tolerance units), survey and prior
    information: np.ndarray  # J_d^T J_d, the survey's alone
    chi2_before: float
    chi2_after: float
    dof: float  # 3N less the parameters' effective number (the share of each the survey, not the prior, set)
    layout: Layout


def calibrate(layout: Layout, survey: Survey, fit=DEFAULT_FIT, tolerances: Tolerances | None = None) -> Fit:
    """The layout fitted to the survey under the priors (`tolerances`, else the layout's, else the defaults)."""
    tolerances = tolerances or layout.tolerances or Tolerances()
    params = Parameters.of(layout, parse_fit(fit), tolerances)

    def residuals(x: np.ndarray) -> np.ndarray:
        return np.concatenate([normalized_residuals(params.layout_at(x), survey).ravel(), x])

    def jacobian(x: np.ndarray) -> np.ndarray:
        return np.vstack([data_jacobian(params, x, survey), np.eye(len(x))])

    start = np.zeros(len(params.names))
    predict(layout, survey)  # a survey point on an electrode is named before the solver sees infinities
    chi2_before = float(np.sum(normalized_residuals(layout, survey) ** 2))
    result = least_squares(residuals, start, jac=jacobian, method="trf", x_scale=1.0, xtol=1e-10, ftol=1e-12)
    jd = data_jacobian(params, result.x, survey)
    information = jd.T @ jd
    covariance = np.linalg.inv(information + np.eye(len(start)))
    fitted = params.layout_at(result.x)
    effective = float(np.trace(information @ covariance))  # sum of lambda / (lambda + 1) over the survey's directions
    return Fit(
        params=params,
        x=result.x,
        covariance=covariance,
        information=information,
        chi2_before=chi2_before,
        chi2_after=float(np.sum(normalized_residuals(fitted, survey) ** 2)),
        dof=3 * len(survey) - effective,
        layout=fitted,
    )


def unseparated(result: Fit) -> list[dict]:
    """What the survey could not separate: the prior's parameters, correlated pairs, null directions."""
    names, cov = result.params.names, result.covariance
    std = np.sqrt(np.diag(cov))
    out: list[dict] = [
        {"kind": "prior", "parameters": [names[i]], "std_over_prior": float(std[i])}
        for i in np.flatnonzero(std > PRIOR_SHARE)
    ]
    corr = cov / np.outer(std, std)
    for i, j in zip(*np.triu_indices(len(names), 1), strict=True):
        if abs(corr[i, j]) > CORRELATED:
            out.append({"kind": "correlated", "parameters": [names[i], names[j]], "correlation": float(corr[i, j])})
    values, vectors = np.linalg.eigh(result.information)
    scale = result.params.scale_direction()
    for value, v in zip(values, vectors.T, strict=True):
        if value >= NULL_EIGENVALUE:
            continue
        v = v * np.sign(v[np.argmax(np.abs(v))])
        keep = np.flatnonzero(np.abs(v) >= COMPONENT_SHARE * np.max(np.abs(v)))
        keep = keep[np.argsort(-np.abs(v[keep]))]
        entry = {
            "kind": "null-direction",
            "eigenvalue": float(value),
            "parameters": [names[i] for i in keep],
            "components": {names[i]: round(float(v[i]), 3) for i in keep},
        }
        if scale is not None and abs(float(v @ scale)) > CORRELATED:
            entry["meaning"] = SCALE_MEANING
        out.append(entry)
    return out


def parameter_rows(result: Fit) -> list[dict]:
    """Each parameter: planned, fitted, change, std (its units), std over prior, strongest correlations."""
    p, cov = result.params, result.covariance
    std = np.sqrt(np.diag(cov))
    corr = cov / np.outer(std, std)
    rows = []
    for i, name in enumerate(p.names):
        others = [j for j in np.argsort(-np.abs(corr[i])) if j != i][:2]
        rows.append(
            {
                "name": name,
                "kind": p.kinds[i],
                "planned": float(p.planned[i]),
                "fitted": float(p.values(result.x)[i]),
                "change": float(p.scale[i] * result.x[i]),
                "std": float(abs(p.scale[i]) * std[i]),
                "prior_std": float(abs(p.scale[i])),
                "correlations": {p.names[j]: round(float(corr[i, j]), 3) for j in others if abs(corr[i, j]) >= 0.3},
            }
        )
    return rows


def report(result: Fit, readings: int) -> dict:
    """The fit as a dict (the CLI prints it, the manifest keeps most of it)."""
    dof_before = 3 * readings
    return {
        "readings": readings,
        "fit": list(result.params.fit),
        "tolerances": result.params.tolerances.to_dict(),
        "parameters": parameter_rows(result),
        "chi2_before": result.chi2_before,
        "dof_before": dof_before,
        "p_before": chi_square_p(result.chi2_before, dof_before),
        "chi2_after": result.chi2_after,
        "dof": result.dof,
        "p_after": chi_square_p(result.chi2_after, result.dof),
        "prior_chi2": float(result.x @ result.x),
        "unseparated": unseparated(result),
    }
