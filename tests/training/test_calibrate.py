import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from efiln import layouts, physics
from efiln.attitude import Attitude
from efiln.bundle import load_bundle
from efiln.cli import main
from efiln.physics import Electrode, Sensor, Tolerances
from efiln.training import calibrate as cal
from efiln.training import calibrated
from efiln.training.survey import SurveyError, explain, normalized_residuals, parse_survey

SEABED_HUB = Path(__file__).resolve().parents[2] / "models" / "seabed-hub" / "1"


def perturbed() -> physics.Layout:
    """The seabed hub as laid: currents off by +6/-4/+3/-2 %, electrode 2 moved 0.5 m in x, gains 1.02/0.99/1."""
    plan, _ = layouts.seabed_hub()
    electrodes = [
        Electrode(e.position, e.strength * f) for e, f in zip(plan.electrodes, (1.06, 0.96, 1.03, 0.98), strict=True)
    ]
    x, y, z = electrodes[2].position
    electrodes[2] = Electrode((x + 0.5, y, z), electrodes[2].strength)
    return replace(plan, electrodes=tuple(electrodes), sensor=Sensor((1.02, 0.99, 1.0)))


def survey_lines(layout, count=60, noise=0.01, seed=1, attitude_deg=None) -> bytes:
    """A survey file's bytes: readings of `layout` at `count` points uniform in the domain (body-frame ones with
    attitude_deg (count, 3), at heading 30 degrees)."""
    rng = np.random.default_rng(seed)
    points = physics.Domain().sample(count, rng)
    fields = physics.field(layout, points)
    if attitude_deg is not None:
        fields = np.einsum("nji,nj->ni", Attitude.from_degrees(attitude_deg, 0.0, heading_deg=30.0).rotation(), fields)
    readings = physics.add_noise(layout.sensor.measure(fields), noise, rng)
    rows = [{"position": p.tolist(), "field": m.tolist()} for p, m in zip(points, readings, strict=True)]
    if attitude_deg is not None:
        for row, a in zip(rows, attitude_deg, strict=True):
            row["attitude"] = list(a)
    return "\n".join(json.dumps(r) for r in rows).encode() + b"\n"


def test_the_fit_predicts_the_true_field_and_names_the_scale_degeneracy():
    plan, truth = layouts.seabed_hub()[0], perturbed()
    survey = parse_survey(survey_lines(truth))
    result = cal.calibrate(plan, survey)
    fresh = physics.Domain().sample(200, np.random.default_rng(2))
    true = truth.sensor.measure(physics.field(truth, fresh))

    def error(layout):
        predicted = layout.sensor.measure(physics.field(layout, fresh))
        return float(np.mean(np.linalg.norm(predicted - true, axis=1) / np.linalg.norm(true, axis=1)))

    before, after = error(plan), error(result.layout)
    assert before > 0.04 and after < 0.005 and before / after >= 10, (before, after)
    assert 0.6 < result.chi2_after / result.dof < 1.6
    assert result.chi2_before / (3 * len(survey)) > 100
    rep = cal.report(result, len(survey))
    scale = [u for u in rep["unseparated"] if "currents against the gains" in u.get("meaning", "")]
    assert len(scale) == 1 and scale[0]["eigenvalue"] < 1e-6
    assert {"current[0]", "gain[x]", "gain[y]", "gain[z]"} <= set(scale[0]["parameters"])
    hub = next(p for p in rep["parameters"] if p["name"] == "current[0]")
    assert hub["std"] < hub["prior_std"] and any(k.startswith("gain") for k in hub["correlations"])


def test_the_analytic_jacobian_matches_differences_body_frame_and_offsets():
    plan = layouts.seabed_hub()[0]
    attitude = np.random.default_rng(3).uniform(-20, 20, (8, 3))
    survey = parse_survey(survey_lines(perturbed(), 8, seed=3, attitude_deg=attitude), heading_deg=30.0)
    params = cal.Parameters.of(plan, cal.KINDS, Tolerances())
    x = np.random.default_rng(4).normal(size=len(params.names)) * 0.5
    jac = cal.data_jacobian(params, x, survey)

    def f(x):
        return normalized_residuals(params.layout_at(x), survey).ravel()

    step = 1e-6 * np.eye(len(x))
    numeric = np.stack([(f(x + s) - f(x - s)) / 2e-6 for s in step], axis=1)
    assert np.abs(jac - numeric).max() < 1e-6 * np.abs(numeric).max()


def test_a_body_frame_survey_is_explained_only_at_its_heading():
    truth = perturbed()
    attitude = np.random.default_rng(5).uniform([-10, -10, -180], [10, 10, 180], (60, 3))
    content = survey_lines(truth, seed=5, attitude_deg=attitude)
    at_heading = explain(truth, parse_survey(content, heading_deg=30.0))
    assert at_heading["body_frame"] == 60 and 0.6 < at_heading["chi2_per_dof"] < 1.6
    assert at_heading["verdict"].startswith("the layout explains")
    assert explain(truth, parse_survey(content, heading_deg=35.0))["verdict"].startswith("calibration due")
    with pytest.raises(SurveyError, match="line 1 states an attitude.*--site-heading"):
        parse_survey(content)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"position": [1, 2, 3], "field": [1, 2, 3]}\n\n{"position": [1, 2]', "line 3: not valid JSON"),
        (b'{"position": [1, 2, 3]}', "line 1: field: Field required"),
        (b'{"position": [1, 2, 3], "field": [1, 2, 3], "depth": 4}', "line 1: depth: Extra inputs"),
        (b'{"position": [1, 2, 3], "field": [1, NaN, 3]}', "line 1: field.1: .*finite"),
        (b'{"position": [1, 2, 3], "field": [1, 2, 3], "noise": 0}', "line 1: .*noise level or a noise floor"),
        (b'{"position": [1, 2, 3], "field": [1, 2, 3], "noise": -1}', "line 1: noise: .*greater than or equal"),
        (b"\n\n", "no readings"),
    ],
)
def test_survey_errors_name_the_line(content, message):
    with pytest.raises(SurveyError, match=message):
        parse_survey(content)


@pytest.fixture
def models(tmp_path):
    shutil.copytree(SEABED_HUB, tmp_path / "models" / "seabed-hub" / "1")
    (tmp_path / "survey.jsonl").write_bytes(survey_lines(perturbed()))
    return tmp_path


def test_the_calibrated_bundle_keeps_the_weights_and_records_the_fit(models):
    survey = models / "survey.jsonl"
    dry = calibrated.run("seabed-hub", str(survey), str(models / "models"), dry_run=True)
    assert dry["written"] is None and not (models / "models" / "seabed-hub" / "2").exists()
    rep = calibrated.run("seabed-hub", str(survey), str(models / "models"), gain_std=0.03)
    parent, bundle = load_bundle(SEABED_HUB), load_bundle(rep["written"])
    assert bundle.version == 2 and bundle.manifest.sha256 == parent.manifest.sha256
    assert bundle.manifest.metrics == {} and bundle.manifest.architecture == parent.manifest.architecture
    c = bundle.manifest.calibration
    assert c is not None and c.based_on == 1 and c.survey_readings == 60 and c.fit == list(cal.DEFAULT_FIT)
    assert c.survey_sha256 == rep["survey_sha256"] and c.chi2_after < c.chi2_before / 100
    assert rep["tolerances"]["gain"] == 0.03
    hub = next(p for p in c.parameters if p.name == "current[0]")
    assert hub.fitted == bundle.layout.electrodes[0].strength != hub.planned == 20.0
    assert bundle.layout.sensor.gain != (1.0, 1.0, 1.0)
    layout, domain, _ = layouts.load(Path(rep["written"]) / "layout.json")
    assert layout == bundle.layout and domain == bundle.domain
    assert "currents against the gains" in calibrated.format_report(rep)
    again = calibrated.run("seabed-hub", str(survey), str(models / "models"))  # the newest: version 2
    assert load_bundle(again["written"]).manifest.calibration.based_on == 2
    assert again["chi2_before"] == pytest.approx(rep["chi2_after"], rel=1e-6)
    assert again["chi2_after"] > 0.95 * again["chi2_before"]  # the survey has little left to explain


def test_the_cli_calibrates_and_evaluates_a_survey(models, capsys):
    root, survey = str(models / "models"), str(models / "survey.jsonl")
    main(["evaluate", f"{root}/seabed-hub/1", "--survey", survey])
    assert "calibration due" in capsys.readouterr().out
    main(["calibrate", "--model", "seabed-hub", "--survey", survey, "--models-dir", root, "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rep["written"].endswith("seabed-hub/2") and rep["chi2_after"] < rep["dof"] * 1.6
    main(["evaluate", f"{root}/seabed-hub/2", "--survey", survey, "--json"])
    explained = json.loads(capsys.readouterr().out)
    assert explained["verdict"].startswith("the layout explains") and explained["chi2"] == pytest.approx(
        rep["chi2_after"]
    )
    assert explained["fitted_to_it"] and explained["dof"] == pytest.approx(rep["dof"])
    (models / "bad.jsonl").write_text('{"position": [1, 2, 3], "field": [1, 2, 3]}\n{"position": "x"}\n')
    bad = str(models / "bad.jsonl")
    expected = {
        ("calibrate", "--model", "seabed-hub", "--survey", bad, "--models-dir", root): "bad.jsonl: line 2: position",
        ("calibrate", "--model", "nowhere", "--survey", survey, "--models-dir", root): "no bundle named 'nowhere'",
        ("calibrate", "--model", "seabed-hub", "--survey", survey, "--models-dir", root, "--fit", "currents,tilt"): (
            "unknown ['tilt']"
        ),
        ("evaluate", f"{root}/seabed-hub/1", "--survey", bad): "bad.jsonl: line 2: position",
    }
    for argv, message in expected.items():
        with pytest.raises(SystemExit) as exit_:
            main(list(argv))
        assert isinstance(exit_.value.code, str) and exit_.value.code.startswith(f"efiln {argv[0]}: ")
        assert message in exit_.value.code, exit_.value.code
    assert not (models / "models" / "seabed-hub" / "3").exists()
