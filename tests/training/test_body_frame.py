"""The body-frame Bayes bound (training/bayes.py) and the evaluation's body-frame section."""

import json
import shutil

import numpy as np
import pytest

from efiln import physics
from efiln.attitude import Attitude
from efiln.training import bayes
from efiln.training.body_frame import body_readings, parse_std
from efiln.training.evaluate import evaluate


@pytest.fixture
def small_grids(monkeypatch):
    """Grids small enough for a unit test (the figures' own are finer)."""
    monkeypatch.setattr(bayes, "GRID", 25)
    monkeypatch.setattr(bayes, "COARSE_GRID", 13)


def aligned_case(count: int, seed: int):
    """Layout-frame readings on the paper's layout, and the attitude whose sensor frame is the layout's."""
    layout, domain = physics.paper_layout(), physics.Domain()
    rng = np.random.default_rng(seed)
    truth = domain.sample(count, rng)
    readings = physics.add_noise(physics.field(layout, truth), 0.05, rng)
    identity = Attitude.from_degrees(np.tile([180.0, 0.0, 0.0], (count, 1)), 0.0)  # R_ln Rx(180) = I at heading 0
    return layout, domain, truth, readings, identity


def test_with_an_exact_attitude_the_likelihood_is_the_aligned_ones():
    layout, domain, truth, readings, identity = aligned_case(3, 0)
    assert np.allclose(identity.rotation(), np.eye(3), atol=1e-15)
    grid = np.stack(np.meshgrid(*[np.linspace(12.3, 37.1, 9)] * 3, indexing="ij"))
    e, _ = physics.field_stacked(layout, grid)
    for reading, one in zip(readings, range(3), strict=True):
        body = bayes._body_loglik(reading, identity.rows([one]), 0.05, 0.0, bayes.attitude_draws(8), None)(e)
        aligned = sum(
            -0.5 * ((m - comp) / (0.05 * np.abs(comp))) ** 2 - np.log(0.05 * np.abs(comp))
            for comp, m in zip(e, reading, strict=True)
        )
        assert np.allclose(body, aligned, rtol=1e-12, atol=1e-9)


def test_with_a_zero_attitude_error_the_bound_is_the_aligned_bound(small_grids):
    layout, domain, truth, readings, identity = aligned_case(4, 1)
    aligned = bayes.bayes_bound(layout, domain, truth, readings, 0.05)
    body = bayes.body_bayes_bound(layout, domain, truth, readings, identity, 0.05)
    assert np.allclose(aligned["median_estimates"], body["median_estimates"], rtol=0, atol=1e-9)


def test_the_kernel_averages_the_likelihood_over_the_draws():
    rng = np.random.default_rng(2)
    e = rng.normal(0, 1, (3, 5)) + np.array([[2.0], [1.0], [3.0]])
    m = np.array([2.1, 0.9, 3.2])
    angles = rng.normal(0, 0.05, (6, 3))
    rt = np.ascontiguousarray(np.swapaxes(Attitude(angles, 0 * angles, np.eye(3), 0.0).rotation(), 1, 2))
    logw = np.log(np.full(6, 1 / 6))
    got = bayes._marginal_loglik(e, np.ones(5, dtype=bool), m, rt, logw, 0.05, 0.01**2)
    c = np.einsum("kij,jn->kin", rt, e)
    s2 = (0.05 * c) ** 2 + 0.01**2
    per_draw = np.sum(-0.5 * (m[None, :, None] - c) ** 2 / s2 - 0.5 * np.log(s2), axis=1)
    assert np.allclose(got, np.logaddexp.reduce(per_draw, axis=0) + np.log(1 / 6), rtol=1e-12)
    masked = bayes._marginal_loglik(e, np.arange(5) % 2 == 0, m, rt, logw, 0.05, 0.01**2)
    assert np.isneginf(masked[1::2]).all() and np.allclose(masked[::2], got[::2])


def test_the_draws_are_symmetric_and_come_in_pairs():
    draws = bayes.attitude_draws(16)
    assert draws.shape == (16, 3) and np.allclose(draws.mean(axis=0), 0)
    assert np.allclose(np.sort(draws[:, 2]), -np.sort(draws[:, 2])[::-1])
    with pytest.raises(ValueError, match="pairs"):
        bayes.attitude_draws(7)


def test_a_heading_error_makes_the_bound_larger(small_grids):
    layout, domain = physics.paper_layout(), physics.Domain()
    r = body_readings(layout, domain, 6, 0.05, (0.0, 0.0, 5.0), 30.0, np.random.default_rng(3))
    exact = bayes.body_bayes_bound(layout, domain, r.truth, r.readings, r.exact, 0.05)
    yawed = bayes.body_bayes_bound(layout, domain, r.truth, r.readings, r.stated, 0.05, draws=32, tilt_limit_deg=15)
    assert yawed["draws"] == 32
    # A heading error is an azimuth error: the horizontal axes pay for it, z hardly.
    assert yawed["mae"][0] + yawed["mae"][1] > 1.5 * (exact["mae"][0] + exact["mae"][1])


def test_body_readings_are_the_true_field_in_the_sensor_frame():
    layout, domain = physics.paper_layout(), physics.Domain()
    r = body_readings(layout, domain, 50, 0.0, (0.5, 0.5, 3.0), 30.0, np.random.default_rng(4))
    assert np.allclose(r.exact.to_layout(r.readings), physics.field(layout, r.truth), rtol=1e-12)
    tilt = np.degrees(np.abs(r.exact.radians[:, :2]))
    assert tilt.max() <= 15 and np.allclose(np.degrees(r.stated.std), [0.5, 0.5, 3.0])
    assert r.stated.heading_deg == 30.0


def test_parse_std():
    assert parse_std("0.5,0.5,3") == (0.5, 0.5, 3.0) and parse_std("2") == (2.0, 2.0, 2.0)
    assert parse_std([1, 2, 3]) == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="roll,pitch,yaw"):
        parse_std("1,2")


def test_evaluate_with_an_attitude_std_reports_the_body_frame_section(tiny_bundle, tmp_path, small_grids):
    path = tmp_path / "efiln" / "1"
    shutil.copytree(tiny_bundle, path)
    evaluate(path, points=300, tail_points=500, bayes_points=3, attitude_std="0.5,0.5,3", site_heading=30)
    body = json.loads((path / "manifest.json").read_text())["metrics"]["evaluation"]["body_frame"]
    assert body["attitude_std_deg"] == pytest.approx([0.5, 0.5, 3.0]) and body["site_heading_deg"] == 30
    assert len(body["bayes"]["mae"]) == 3 and body["readings_per_s"]["batch"] == 300
    for label in ("attitude std stated", "attitude error ignored"):
        assert len(body[label]["within_2sigma_per_axis"]) == 3 and len(body[label]["vs_bound"]) == 3
    assert "Body-frame readings with an attitude error" in (path / "report.md").read_text()


def test_the_bound_has_an_answer_for_a_tilt_stated_past_its_limit():
    """A stated roll so far beyond the true tilt's limit that every attitude draw lies past it: the limit
    is dropped for that reading, not the reading's posterior (which would be empty, its median NaN)."""
    from efiln.physics import Domain, field, paper_layout

    layout, domain = paper_layout(), Domain()
    truth = np.array([[60.0, 40.0, 70.0]])
    true_turn = Attitude.from_degrees([[14.9, 0.0, 30.0]], 0.0, heading_deg=30.0).rotation()
    reading = np.einsum("nji,nj->ni", true_turn, field(layout, truth))
    stated = Attitude.from_degrees([[16.8, 0.0, 30.0]], [0.5, 0.5, 3.0], heading_deg=30.0)
    bound = bayes.body_bayes_bound(layout, domain, truth, reading, stated, 0.05, tilt_limit_deg=15.0)
    assert np.isfinite(bound["mae"]).all()
