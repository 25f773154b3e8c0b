"""Drift (service/fit.py): the chi-square of readings a depth over-determines, per served version, in
/v1/models and /metrics; and the source scale a request or a setting states."""

import dataclasses
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import orjson
import pytest

from efiln import physics, trajectories
from efiln.bundle import load_bundle
from efiln.service import tracks
from efiln.service.fit import CAP, FitMonitor, chi2_quantile

pytestmark = pytest.mark.anyio
HUB = Path(__file__).parents[2] / "models" / "seabed-hub" / "1"
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()


@pytest.mark.parametrize(
    ("confidence", "dof", "exact"),
    [(0.999, 30, 59.703), (0.999, 300, 381.425), (0.999, 500, 603.446), (0.95, 100, 124.342)],
)
def test_the_quantile_is_wilson_hilferty_close_to_the_exact_one(confidence, dof, exact):
    assert chi2_quantile(confidence, dof) == pytest.approx(exact, rel=2e-3)


def test_a_quantile_needs_a_confidence_in_0_1_and_dof():
    for confidence, dof in [(0.0, 30), (1.0, 30), (0.999, 0)]:
        with pytest.raises(ValueError):
            chi2_quantile(confidence, dof)


def served(name="hub", version=1, sha="a"):
    return SimpleNamespace(name=name, version=version, bundle=SimpleNamespace(manifest=SimpleNamespace(sha256=sha)))


def test_the_window_keeps_the_newest_winsorized_and_one_wild_reading_does_not_flip_it():
    monitor = FitMonitor(window=40, min_readings=30, confidence=0.999)
    hub = served()
    monitor.observe(hub, np.full(29, np.nan))  # no depth: nothing to judge
    assert monitor.report(hub) == {
        "readings": 0,
        "chi2_per_dof": None,
        "drift": False,
        "confidence": 0.999,
        "window": 40,
        "tracks": {"updates": 0, "nis_per_dof": None, "drift": False},
    }
    monitor.observe(hub, np.r_[np.ones(29), 1e4])  # one glitch among 29 ordinary readings
    fit = monitor.report(hub)
    assert fit["readings"] == 30 and fit["chi2_per_dof"] == pytest.approx((29 + CAP) / 30) and not fit["drift"]
    monitor.observe(hub, np.full(3, 1e4))  # a few more: now it is no glitch
    assert monitor.report(hub)["drift"]
    monitor.observe(hub, np.ones(100))  # only the newest 40 are held
    assert monitor.report(hub) == {
        "readings": 40,
        "chi2_per_dof": 1.0,
        "drift": False,
        "confidence": 0.999,
        "window": 40,
        "tracks": {"updates": 0, "nis_per_dof": None, "drift": False},
    }
    # a bundle replaced on disk (another sha) starts again; a version no longer served is dropped
    assert monitor.report(served(sha="b"))["readings"] == 0
    monitor.serve([served(version=2)])
    assert monitor.report(hub)["readings"] == 0


def test_the_tracks_innovations_are_a_second_window_of_four_degrees_of_freedom_each():
    monitor = FitMonitor(window=100, min_readings=30, confidence=0.999)
    hub = served()
    monitor.observe(hub, np.ones(50))  # the readings fit
    monitor.observe_track(hub, np.full(50, 4.0))  # and so do the tracks: NIS 4 on 4 dof
    fit = monitor.report(hub)
    assert fit["tracks"] == {"updates": 50, "nis_per_dof": 1.0, "drift": False} and not fit["drift"]
    monitor.observe_track(hub, np.r_[np.full(50, 9.0), 1e5])  # the tracks' misfit alone turns drift on
    fit = monitor.report(hub)
    assert fit["tracks"]["drift"] and fit["drift"] and fit["chi2_per_dof"] == 1.0
    assert fit["tracks"]["nis_per_dof"] == pytest.approx((50 * 9 + 36 + 49 * 4) / 100 / 4)  # the newest 100


def test_too_few_readings_never_call_a_drift():
    monitor = FitMonitor(window=500, min_readings=30, confidence=0.999)
    monitor.observe(served(), np.full(29, CAP))
    assert not monitor.report(served())["drift"]


@pytest.fixture(scope="session")
def hub_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    shutil.copytree(HUB, root / "seabed-hub" / "1")
    return root


@pytest.fixture
async def hub(make_client, hub_models):
    return await make_client(models_dir=hub_models, default_model="seabed-hub")


def drifted(layout: physics.Layout) -> physics.Layout:
    """The field as laid: currents off by +6 / -4 / +3 / -2 %, the third electrode 0.5 m east of its plan."""
    moved = [
        physics.Electrode(e.position, e.strength * k)
        for e, k in zip(layout.electrodes, (1.06, 0.96, 1.03, 0.98), strict=True)
    ]
    x, y, z = moved[2].position
    moved[2] = physics.Electrode((x + 0.5, y, z), moved[2].strength)
    return dataclasses.replace(layout, electrodes=tuple(moved))


def survey(layout, n=300, seed=0, sensor=None):
    """n readings at 1 % noise from uniform points of the hub's domain, each with its depth (z, std 0.05)."""
    bundle = load_bundle(HUB)
    rng = np.random.default_rng(seed)
    truth = rng.uniform(bundle.domain.min, bundle.domain.max, (n, 3))
    fields = physics.field(layout, truth)
    fields = physics.add_noise(fields if sensor is None else sensor.measure(fields), 0.01, rng)
    return fields, truth[:, 2] + rng.normal(0, 0.05, n)


def timed(fields, z, t0: float) -> list[dict]:
    """A survey's readings for ingest, 0.1 s apart from t0, each with its depth."""
    return [
        {"t": t0 + 0.1 * i, "field": f, "z": zi, "z_std": 0.05}
        for i, (f, zi) in enumerate(zip(fields.tolist(), z.tolist(), strict=True))
    ]


async def fit_of(client, name="seabed-hub", version="1"):
    listed = (await client.get("/v1/models")).json()["models"]
    one = next(m for m in listed if (m["name"], m["version"]) == (name, version))
    versions = (await client.get(f"/v1/models/{name}")).json()["versions"]
    assert next(v for v in versions if v["version"] == version)["fit"] == one["fit"]
    return one["fit"]


def gauges(text: str, model="seabed-hub", version="1") -> dict[str, float]:
    labels = f'{{model="{model}",version="{version}"}}'
    return {
        line.split("{")[0]: float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if line.startswith("efiln_fit_") and labels in line
    }


async def test_readings_from_the_planned_field_leave_drift_false(hub):
    assert (await fit_of(hub))["readings"] == 0
    fields, z = survey(load_bundle(HUB).layout)
    r = await hub.post("/v1/localize", json={"fields": fields.tolist(), "noise": 0.01, "z": z.tolist(), "z_std": 0.05})
    assert r.status_code == 200
    fit = await fit_of(hub)
    assert fit["readings"] == 300 and 0.7 < fit["chi2_per_dof"] < 1.3 and fit["drift"] is False, fit
    assert fit["window"] == 500 and fit["confidence"] == 0.999
    metrics = gauges((await hub.get("/metrics")).text)
    assert math.isnan(metrics.pop("efiln_fit_track_nis_per_dof"))  # localize has no track
    assert metrics == {
        "efiln_fit_readings": 300,
        "efiln_fit_chi2_per_dof": pytest.approx(fit["chi2_per_dof"]),
        "efiln_fit_drift": 0,
    }


async def test_readings_from_a_drifted_field_turn_drift_true_through_ingest(hub):
    fields, z = survey(drifted(load_bundle(HUB).layout), seed=1, sensor=physics.Sensor(gain=(1.02, 0.99, 1.0)))
    readings = timed(fields, z, 1000.0)
    r = await hub.post("/v1/targets/auv-1/fixes", json={"readings": readings, "noise": 0.01})
    assert r.status_code == 201, r.text
    assert sum(f["valid"] for f in r.json()["fixes"]) < 0.5 * len(readings)  # flagged, as the issue measured
    fit = await fit_of(hub)
    assert fit["readings"] == 300 and fit["chi2_per_dof"] > 5 and fit["drift"] is True, fit
    metrics = gauges((await hub.get("/metrics")).text)
    assert metrics["efiln_fit_drift"] == 1 and metrics["efiln_fit_readings"] == 300


async def test_a_batch_sent_again_is_shown_to_the_monitor_once(hub):
    """A client that lost a 201 sends its batch again: the readings stored before are skipped, and the drift
    monitor counts only the new ones (it sees a batch once stored, not as it is solved)."""
    fields, z = survey(load_bundle(HUB).layout, n=60, seed=3)
    readings = timed(fields, z, 2000.0)
    first = await hub.post("/v1/targets/auv-2/fixes", json={"readings": readings[:40], "noise": 0.01})
    assert first.status_code == 201 and (await fit_of(hub))["readings"] == 40
    again = await hub.post("/v1/targets/auv-2/fixes", json={"readings": readings, "noise": 0.01})
    assert again.status_code == 201 and len(again.json()["skipped"]) == 40 and len(again.json()["fixes"]) == 20
    assert (await fit_of(hub))["readings"] == 60


async def test_a_batch_refused_after_its_solve_shows_the_monitor_nothing(hub, monkeypatch):
    fields, z = survey(load_bundle(HUB).layout, n=30, seed=4)
    readings = timed(fields, z, 3000.0)

    def unanswerable(*args, **kwargs):
        raise tracks.Unanswerable(0, "filtered residual")

    with monkeypatch.context() as patched:
        patched.setattr(tracks, "plan", unanswerable)  # solved, then refused by its plan
        refused = await hub.post("/v1/targets/auv-3/fixes", json={"readings": readings, "noise": 0.01})
    assert refused.status_code == 422 and (await fit_of(hub))["readings"] == 0
    stored = await hub.post("/v1/targets/auv-3/fixes", json={"readings": readings, "noise": 0.01})
    assert stored.status_code == 201 and (await fit_of(hub))["readings"] == 30


async def test_readings_without_a_depth_show_nothing(hub):
    fields, _ = survey(drifted(load_bundle(HUB).layout), n=50)
    assert (await hub.post("/v1/localize", json={"fields": fields.tolist(), "noise": 0.01})).status_code == 200
    assert (await fit_of(hub))["readings"] == 0


async def test_the_window_is_a_setting_and_a_new_version_starts_empty(make_client, hub_models, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(hub_models, root)
    client = await make_client(
        models_dir=root, default_model="seabed-hub", fit_window=100, fit_min_readings=10, admin_keys="k"
    )
    fields, z = survey(drifted(load_bundle(HUB).layout), n=120, seed=2)
    await client.post("/v1/localize", json={"fields": fields.tolist(), "noise": 0.01, "z": z.tolist()})
    fit = await fit_of(client)
    assert fit["readings"] == 100 and fit["window"] == 100 and fit["drift"]
    shutil.copytree(HUB, root / "seabed-hub" / "2")  # a new version (a calibration's, say)
    manifest = root / "seabed-hub" / "2" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"version": 1', '"version": 2'))
    assert (await client.post("/v1/models/reload", headers={"X-API-Key": "k"})).json()["loaded"] == ["seabed-hub@2"]
    assert (await fit_of(client))["readings"] == 100  # the same bundle: its window goes on
    assert (await fit_of(client, version="2"))["readings"] == 0
    await client.post("/v1/localize", json={"fields": fields[:40].tolist(), "noise": 0.01, "z": z[:40].tolist()})
    assert (await fit_of(client, version="2"))["readings"] == 40  # the default now: what it answers
    assert gauges((await client.get("/metrics")).text, version="2")["efiln_fit_readings"] == 40


async def test_a_calibrated_version_is_served_after_a_reload_with_its_calibration_and_fits(
    make_client, hub_models, tmp_path
):
    """The issue's loop: the drifted field flags version 1; `efiln calibrate` on 60 surveyed readings writes
    version 2, served on reload with its calibration in /v1/models, and the same field fits it."""
    pytest.importorskip("scipy")  # the calibration's solver: the train extra
    from efiln.training.calibrated import run

    root = tmp_path / "models"
    shutil.copytree(hub_models, root)
    client = await make_client(models_dir=root, default_model="seabed-hub", admin_keys="k")
    truth, sensor = drifted(load_bundle(HUB).layout), physics.Sensor(gain=(1.02, 0.99, 1.0))
    rng = np.random.default_rng(7)
    points = rng.uniform(*load_bundle(HUB).domain.to_dict().values(), (60, 3))
    fields = physics.add_noise(sensor.measure(physics.field(truth, points)), 0.01, rng)
    lines = [
        orjson.dumps({"position": p, "field": f, "noise": 0.01})
        for p, f in zip(points.tolist(), fields.tolist(), strict=True)
    ]
    (tmp_path / "survey.jsonl").write_bytes(b"\n".join(lines) + b"\n")
    assert run("seabed-hub", str(tmp_path / "survey.jsonl"), models_dir=str(root))["written"] == str(
        root / "seabed-hub" / "2"
    )
    assert (await client.post("/v1/models/reload", headers={"X-API-Key": "k"})).json()["loaded"] == ["seabed-hub@2"]
    versions = {v["version"]: v for v in (await client.get("/v1/models/seabed-hub")).json()["versions"]}
    assert "calibration" not in versions["1"] and "sensor" not in versions["1"]["layout"]
    calibration = versions["2"]["calibration"]
    assert (
        calibration["based_on"] == 1
        and calibration["survey_readings"] == 60
        and calibration["chi2_after"] < calibration["chi2_before"]
    )
    assert versions["2"]["layout"]["sensor"]["gain"][0] == pytest.approx(1.02, abs=0.01)
    fields, z = survey(truth, seed=3, sensor=sensor)
    body = {"fields": fields.tolist(), "noise": 0.01, "z": z.tolist(), "z_std": 0.05}
    for version in ("1", "2"):
        assert (await client.post("/v1/localize", json={**body, "model": f"seabed-hub@{version}"})).status_code == 200
    assert (await fit_of(client, version="1"))["drift"] is True
    fit = await fit_of(client, version="2")
    assert fit["readings"] == 300 and fit["drift"] is False and fit["chi2_per_dof"] < 1.2, fit
    # ingest on the calibrated version: the raw and the filtered fixes' residuals read the reading once
    # through the calibrated sensor (noise-free along a line at 1 m/s: the field's own positions, residuals ~0)
    line = np.array([30.0, 40.0, 50.0]) + np.outer(np.arange(20), [0.8, 0.6, 0.0])
    readings = sensor.measure(physics.field(truth, line))
    pairs = enumerate(zip(readings.tolist(), line.tolist(), strict=True))
    items = [{"t": 100.0 + i, "field": f, "z": p[2]} for i, (f, p) in pairs]
    answer = await client.post("/v1/targets/cal/fixes", json={"readings": items, "model": "seabed-hub@2", "noise": 0})
    assert answer.status_code == 201, answer.text
    for kind in ("fixes", "filtered"):
        assert max(f["residual"] for f in answer.json()[kind]) < 2e-3, kind


async def test_a_tracks_innovations_with_a_depth_show_a_drifted_field_too(make_client, hub_models):
    """Ingest along a spiral at 1.5 m/s with the depth: the filter's updates on the reading and its depth
    average 1 per degree of freedom on the planned field, and far more on the drifted one."""
    bundle = load_bundle(HUB)
    t, truth = trajectories.fly(trajectories.spiral, bundle.domain, 1.5, 2.0)
    t, truth = t[:300], truth[:300]
    rng = np.random.default_rng(11)
    sensor = physics.Sensor(gain=(1.02, 0.99, 1.0))
    for name, layout, drift in (("planned", bundle.layout, False), ("drifted", drifted(bundle.layout), True)):
        client = await make_client(models_dir=hub_models, default_model="seabed-hub")
        fields = physics.field(layout, truth)
        fields = physics.add_noise(fields if not drift else sensor.measure(fields), 0.01, rng)
        z = truth[:, 2] + rng.normal(0, 0.05, len(t))
        readings = [
            {"t": ti, "field": f, "z": zi, "z_std": 0.05}
            for ti, f, zi in zip(t.tolist(), fields.tolist(), z.tolist(), strict=True)
        ]
        for start in range(0, len(readings), 100):
            body = {"readings": readings[start : start + 100], "noise": 0.01}
            assert (await client.post(f"/v1/targets/{name}/fixes", json=body)).status_code == 201
        tracks = (await fit_of(client))["tracks"]
        assert tracks["updates"] > 250 and tracks["drift"] is drift, tracks
        assert (0.7 < tracks["nis_per_dof"] < 1.4) if not drift else tracks["nis_per_dof"] > 3, tracks
