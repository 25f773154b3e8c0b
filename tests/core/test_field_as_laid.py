"""A field as it is laid: the layout's sensor, a source that reports its current, and the drift evidence."""

import dataclasses
import json

import numpy as np
import pytest

from efiln import layouts, physics
from efiln.bundle import load_bundle
from efiln.solver import Localizer, ReadingsError

HUB = "models/seabed-hub/1"


@pytest.fixture(scope="module")
def hub():
    return Localizer.from_bundle(load_bundle(HUB))


def perturbed(layout: physics.Layout) -> physics.Layout:
    """The hub as laid: currents off by a few per cent, one return electrode 0.5 m from its plan."""
    factors = (1.06, 0.96, 1.03, 0.98)
    moved = [
        physics.Electrode((e.position[0] + (0.5 if i == 2 else 0.0), *e.position[1:]), e.strength * factors[i])
        for i, e in enumerate(layout.electrodes)
    ]
    return physics.Layout(tuple(moved), layout.medium, layout.constant)


def test_the_sensor_reads_gain_times_field_plus_offset_and_corrects_it_back():
    sensor = physics.Sensor((1.02, 0.99, 1.0), (1e-6, -2e-6, 0.0))
    e = np.array([[1e-4, -2e-4, 3e-4], [5e-5, 0.0, -1e-5]])
    np.testing.assert_allclose(sensor.measure(e), e * [1.02, 0.99, 1.0] + [1e-6, -2e-6, 0.0])
    np.testing.assert_allclose(sensor.correct(sensor.measure(e)), e, rtol=1e-12, atol=1e-20)
    assert physics.Sensor().identity and not sensor.identity


def test_a_layout_keeps_its_sensor_and_tolerances_and_omits_them_when_unstated():
    layout, _ = layouts.seabed_hub()
    assert set(layout.to_dict()) == {"medium", "electrodes"}  # planned bundles' manifests are unchanged
    laid = physics.Layout(
        layout.electrodes, layout.medium, layout.constant, physics.Sensor((1.02, 0.99, 1.0)), physics.Tolerances(0.5)
    )
    again = physics.Layout.from_dict(json.loads(json.dumps(laid.to_dict())))
    assert again == laid
    with pytest.raises(ValueError, match="non-zero"):
        physics.Layout.from_dict({**laid.to_dict(), "sensor": {"gain": [1.0, 0.0, 1.0]}})


def test_a_layout_file_states_its_sensor_and_tolerances(tmp_path):
    layout, domain = layouts.seabed_hub()
    data = {
        **layouts.to_file_dict(layout, domain),
        "sensor": {"gain": [1.02, 0.99, 1.0]},
        "tolerances": {"position": 0.2, "current": 0.02},
    }
    path = tmp_path / "laid.json"
    path.write_text(json.dumps(data))
    loaded, _, _ = layouts.load(path)
    assert loaded.sensor.gain == (1.02, 0.99, 1.0) and loaded.sensor.offset == (0.0, 0.0, 0.0)
    assert loaded.tolerances == physics.Tolerances(position=0.2, current=0.02)
    path.write_text(json.dumps({**data, "tolerances": {"position": -1}}))
    with pytest.raises(layouts.LayoutError, match="tolerances.position"):
        layouts.load(path)
    path.write_text(json.dumps({**data, "sensor": {"gain": [0, 1, 1]}}))
    with pytest.raises(layouts.LayoutError, match="non-zero"):
        layouts.load(path)


def test_the_solver_answers_a_calibrated_sensors_readings_exactly(hub):
    sensor = physics.Sensor((1.02, 0.99, 1.0), (2e-7, 0.0, -1e-7))
    calibrated = Localizer(hub.predictor, dataclasses.replace(hub.layout, sensor=sensor), hub.domain)
    points = hub.domain.sample(200, np.random.default_rng(3))
    readings = sensor.measure(physics.field(hub.layout, points))
    assert np.abs(calibrated.localize(readings).positions - points).max() < 1e-6
    assert np.abs(hub.localize(readings).positions - points).max() > 0.05  # the uncorrected sensor misleads
    np.testing.assert_allclose(calibrated.misfit(points, readings), 0.0, atol=1e-9)


def test_a_source_below_nominal_localizes_as_exactly_as_at_nominal(hub):
    rng = np.random.default_rng(4)
    points = hub.domain.sample(200, rng)
    nominal = physics.field(hub.layout, points)
    at_nominal = hub.localize(nominal)
    at_scale = hub.localize(0.9 * nominal, source_scale=0.9)
    np.testing.assert_allclose(at_scale.positions, at_nominal.positions, atol=1e-9)
    assert np.abs(at_scale.positions - points).max() < 1e-6
    assert np.abs(hub.localize(0.9 * nominal).positions - points).max() > 1.0  # unstated, it misleads
    # noisy, per reading, with a floor: each row's scale divides its floor too, and nothing else changes
    noisy = physics.add_noise(nominal, 0.01, rng)
    scales = np.where(np.arange(200) % 2 == 0, 0.9, 1.1)
    ref = hub.localize(noisy, noise=0.01)
    scaled = hub.localize(noisy * scales[:, None], noise=0.01, noise_floor=1e-9, source_scale=scales)
    assert np.median(np.abs(scaled.positions - ref.positions)) < 1e-3
    np.testing.assert_allclose(scaled.std, ref.std, rtol=0.05)


@pytest.mark.parametrize(
    ("scale", "message"),
    [(0.0, "row 0"), (np.nan, "row 0"), ([1.0, -1.0, 1.0], "row 1"), ([1.0, 1.0], "one per reading")],
)
def test_a_bad_source_scale_is_refused_naming_it(hub, scale, message):
    readings = physics.field(hub.layout, hub.domain.sample(3, np.random.default_rng(5)))
    with pytest.raises(ReadingsError, match=message):
        hub.localize(readings, source_scale=scale)


def test_a_depth_shows_a_drifted_field_that_the_field_alone_hides(hub):
    rng = np.random.default_rng(6)
    points = hub.domain.sample(300, rng)
    z = points[:, 2] + 0.05 * rng.standard_normal(300)
    for layout, sensor, expected in (
        (hub.layout, physics.Sensor(), (0.8, 1.2)),
        (perturbed(hub.layout), physics.Sensor((1.02, 0.99, 1.0)), (10.0, np.inf)),
    ):
        readings = physics.add_noise(sensor.measure(physics.field(layout, points)), 0.01, rng)
        alone = hub.localize(readings, noise=0.01)
        assert alone.fit_chi2 is None  # three components, three coordinates: nothing left over
        fixes = hub.localize(readings, noise=0.01, z=z, z_std=0.05)
        assert fixes.fit_chi2 is not None and np.isfinite(fixes.fit_chi2).all()
        lo, hi = expected
        assert lo < fixes.fit_chi2.mean() < hi


def test_rows_without_a_depth_or_noise_carry_no_fit(hub):
    points = hub.domain.sample(4, np.random.default_rng(7))
    readings = physics.field(hub.layout, points)
    z = np.array([points[0, 2], np.nan, points[2, 2], np.nan])
    fixes = hub.localize(readings, noise=0.01, z=z)
    assert np.isfinite(fixes.fit_chi2[[0, 2]]).all() and np.isnan(fixes.fit_chi2[[1, 3]]).all()
    assert hub.localize(readings, z=z).fit_chi2 is None  # noise-free: no scale to judge a misfit by
    assert len(fixes.rows(1, 3).fit_chi2) == 2
