"""The vehicle's frame (efiln.attitude) and body-frame readings through the Localizer."""

from pathlib import Path

import numpy as np
import pytest

from efiln import attitude, physics
from efiln.attitude import Attitude, AttitudeError
from efiln.bundle import load_bundle
from efiln.solver import Localizer

DEFAULT_BUNDLE = Path(__file__).resolve().parents[2] / "models" / "efiln" / "3"


def angles(count, seed=0, tilt=15.0):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-tilt, tilt, count), rng.uniform(-tilt, tilt, count), rng.uniform(-180, 180, count)]
    )


def test_euler_and_quaternion_name_the_same_rotation():
    radians = np.radians(angles(200))
    r = attitude.euler_matrix(radians)
    q = attitude.euler_quaternion(radians)
    assert np.allclose(attitude.quaternion_matrix(q), r, atol=1e-14)
    assert np.allclose(attitude.quaternion_euler(q), radians, atol=1e-12)
    assert np.allclose(np.einsum("nij,nkj->nik", r, r), np.eye(3), atol=1e-14)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_zyx_order_and_the_derivatives():
    yaw_90 = attitude.euler_matrix(np.radians([[0.0, 0.0, 90.0]]))[0]
    assert np.allclose(yaw_90 @ [1, 0, 0], [0, 1, 0])  # nose east: body x is NED's east
    pitch_up = attitude.euler_matrix(np.radians([[0.0, 10.0, 0.0]]))[0]
    assert (pitch_up @ [1, 0, 0])[2] < 0  # nose up: body x points up, NED z is down
    radians, h = np.radians(angles(50, seed=1)), 1e-6
    d = attitude.euler_derivatives(radians)
    for axis in range(3):
        moved = radians.copy()
        moved[:, axis] += h
        numeric = (attitude.euler_matrix(moved) - attitude.euler_matrix(radians)) / h
        assert np.allclose(numeric, d[axis], atol=1e-5)


def test_layout_from_ned_is_the_sites_frame():
    enu = attitude.layout_from_ned(90.0)  # heading 90: x east, y north, z up
    assert np.allclose(enu @ [1, 0, 0], [0, 1, 0]) and np.allclose(enu @ [0, 1, 0], [1, 0, 0])
    assert np.allclose(enu @ [0, 0, 1], [0, 0, -1])
    assert np.isclose(np.linalg.det(attitude.layout_from_ned(30.0)), 1.0)


def test_slerp_halfway_and_beyond():
    q0 = attitude.euler_quaternion(np.radians([[0.0, 0.0, 10.0]]))
    q1 = attitude.euler_quaternion(np.radians([[0.0, 0.0, 30.0]]))
    half = attitude.quaternion_euler(attitude.slerp(q0, q1, np.array([0.5])))
    beyond = attitude.quaternion_euler(attitude.slerp(q0, q1, np.array([1.5])))
    assert np.allclose(np.degrees(half), [[0, 0, 20]]) and np.allclose(np.degrees(beyond), [[0, 0, 40]])
    wrap0 = attitude.euler_quaternion(np.radians([[0.0, 0.0, 170.0]]))
    wrap1 = attitude.euler_quaternion(np.radians([[0.0, 0.0, -170.0]]))
    across = np.degrees(attitude.quaternion_euler(attitude.slerp(wrap0, wrap1, np.array([0.5]))))
    assert np.isclose(abs(across[0, 2]), 180.0)  # the short way round


def test_what_is_not_an_attitude_is_refused():
    with pytest.raises(AttitudeError):
        attitude.quaternion_matrix([[0.0, 0.0, 0.0, 0.0]])
    with pytest.raises(AttitudeError):
        Attitude.from_degrees([[1.0, np.nan, 3.0]], 0.0)
    with pytest.raises(AttitudeError):
        Attitude.from_degrees([[1.0, 2.0, 3.0]], -1.0)


def test_the_noise_covariance_is_the_rotated_readings_spread():
    """Monte Carlo: a reading's channel noise and its attitude error, turned with the stated attitude."""
    rng = np.random.default_rng(3)
    e = physics.field(physics.paper_layout(), np.array([[70.0, 40.0, 30.0]]))[0]
    truth = np.array([4.0, -7.0, 123.0])
    std = np.array([0.5, 0.5, 3.0])
    true_turn = Attitude.from_degrees(truth[None], 0.0, heading_deg=30.0).rotation()[0]
    clean = true_turn.T @ e  # what the sensor reads, noise-free
    count = 40000
    readings = clean * (1 + 0.05 * rng.standard_normal((count, 3)))
    stated = truth + std * rng.standard_normal((count, 3))
    turned = Attitude.from_degrees(stated, std, heading_deg=30.0).to_layout(readings)
    empirical = np.cov(turned.T)
    predicted = Attitude.from_degrees(truth[None], std, heading_deg=30.0).noise_covariance(clean[None], 0.05)[0]
    assert np.allclose(turned.mean(axis=0), e, atol=0.02 * np.linalg.norm(e))
    assert np.allclose(empirical, predicted, atol=0.05 * np.abs(predicted).max())


@pytest.fixture(scope="module")
def localizer():
    return Localizer.from_bundle(load_bundle(DEFAULT_BUNDLE))


def sensor_readings(localizer, count, seed, heading=30.0):
    rng = np.random.default_rng(seed)
    truth = localizer.domain.sample(count, rng)
    att = angles(count, seed)
    turn = Attitude.from_degrees(att, 0.0, heading_deg=heading).rotation()
    return truth, att, np.einsum("nji,nj->ni", turn, physics.field(localizer.layout, truth))


def test_noise_free_body_frame_readings_with_an_exact_attitude_are_exact(localizer):
    truth, att, readings = sensor_readings(localizer, 2000, seed=4)
    euler = Attitude.from_degrees(att, 0.0, heading_deg=30.0)
    q = np.degrees(attitude.quaternion_euler(attitude.euler_quaternion(np.radians(att))))
    quaternion = Attitude.from_degrees(q, 0.0, heading_deg=30.0)
    a = localizer.localize(readings, noise=0.0, attitude=euler)
    b = localizer.localize(readings, noise=0.0, attitude=quaternion)
    err = np.linalg.norm(a.positions - truth, axis=1)
    assert np.quantile(err, 0.999) <= 1e-6 and a.valid.all()
    assert np.abs(a.positions - b.positions).max() <= 1e-9


def test_a_mounted_sensor(localizer):
    truth, att, _ = sensor_readings(localizer, 50, seed=5)
    mount = (0.0, 0.0, 90.0)  # the sensor's x along the body's starboard
    turn = Attitude.from_degrees(att, 0.0, mount, heading_deg=30.0).rotation()
    readings = np.einsum("nji,nj->ni", turn, physics.field(localizer.layout, truth))
    fixes = localizer.localize(readings, attitude=Attitude.from_degrees(att, 0.0, mount, heading_deg=30.0))
    assert np.abs(fixes.positions - truth).max() < 1e-6


def test_rows_without_attitude_answer_as_without_one(localizer):
    truth, att, readings = sensor_readings(localizer, 40, seed=6)
    layout_frame = physics.field(localizer.layout, truth[20:]) * (
        1 + 0.05 * np.random.default_rng(6).standard_normal((20, 3))
    )
    mixed = np.vstack([readings[:20], layout_frame])
    att[20:] = np.nan
    fixes = localizer.localize(mixed, noise=0.05, attitude=Attitude.from_degrees(att, 0.0, heading_deg=30.0))
    alone = localizer.localize(layout_frame, noise=0.05)
    assert np.array_equal(fixes.positions[20:], alone.positions) and fixes.flags[20:] == alone.flags
    assert np.isfinite(fixes.crb_shape[:20]).all()  # the body rows' full covariance, for the filter
    assert (np.abs(fixes.positions[:20] - truth[:20]) <= 4 * fixes.std[:20]).all()  # within their error bars


def test_the_error_bar_counts_the_attitude_error(localizer):
    """5 % channel noise and a 0.5 / 0.5 / 3 degree attitude error: the std stated with it covers the error,
    the one without it does not; and the answer is no worse for knowing it."""
    truth, att, readings = sensor_readings(localizer, 600, seed=7)
    rng = np.random.default_rng(7)
    noisy = readings * (1 + 0.05 * rng.standard_normal(readings.shape))
    std = np.array([0.5, 0.5, 3.0])
    stated = att + std * rng.standard_normal(att.shape)
    counted = localizer.localize(noisy, noise=0.05, attitude=Attitude.from_degrees(stated, std, heading_deg=30.0))
    ignored = localizer.localize(noisy, noise=0.05, attitude=Attitude.from_degrees(stated, 0.0, heading_deg=30.0))
    cover = lambda f: (np.abs(f.positions - truth) <= 2 * f.std).mean(axis=0)  # noqa: E731
    assert (cover(counted)[:2] >= 0.9).all() and (cover(ignored)[:2] < 0.8).all()
    mae = lambda f: np.abs(f.positions - truth).mean(axis=0)  # noqa: E731
    assert (mae(counted) <= 1.02 * mae(ignored)).all()


def test_a_batch_with_some_depths_flags_none_of_the_others(localizer):
    rng = np.random.default_rng(8)
    truth = localizer.domain.sample(6, rng)
    readings = physics.add_noise(physics.field(localizer.layout, truth), 0.05, rng)
    z = truth[:, 2].copy()
    z[1::2] = np.nan
    fixes = localizer.localize(readings, noise=0.05, z=z, z_std=0.05)
    assert all("inconsistent-reading" not in f for f in fixes.flags[1::2])


def test_an_attitude_error_alone_has_an_answer(localizer):
    """Noise-free readings with an uncertain attitude (the bridge's default): every row answered, the error
    bar the attitude's."""
    truth, att, readings = sensor_readings(localizer, 500, seed=9)
    fixes = localizer.localize(
        readings, noise=0.0, attitude=Attitude.from_degrees(att, [0.5, 0.5, 2.0], heading_deg=30.0)
    )
    assert fixes.answerable.all() and np.isfinite(fixes.std).all()
    assert ((np.abs(fixes.positions - truth) <= 3 * fixes.std).mean(axis=0) > 0.95).all()
