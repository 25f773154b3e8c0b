"""TrackFilter: fixes (and readings) in, estimates out; against a hand-written Kalman filter, outliers,
restarts, manoeuvres and the reading update."""

import functools
import math

import numpy as np
import pytest

from efiln import trajectories
from efiln.physics import Domain
from efiln.tracking import FilterParams, Reading, Readings, TrackFilter, measurement_covariances
from efiln.tracking.imm import symmetric
from tests.core.tracking.runs import SINGLE, correlated_fixes, feed, reading_run, straight_run

# --- Fixes with per-axis std (a diagonal covariance): the behaviour the service relies on ---------


def test_filter_beats_single_fixes_and_learns_velocity():
    t, truth, fixes, std = straight_run()
    est = feed(TrackFilter(), t, fixes, std)
    pos = np.array([e.position for e in est])
    raw_mae = np.abs(fixes - truth)[100:].mean()
    filtered_mae = np.abs(pos - truth)[100:].mean()
    assert filtered_mae < 0.35 * raw_mae
    np.testing.assert_allclose(est[-1].velocity, [1.5, 0.0, 0.2], atol=0.3)
    # the filter's own std is honest: about 95 % of errors within 2 std
    err, sd = np.abs(pos - truth)[100:], np.array([e.std for e in est])[100:]
    assert 0.85 < (err < 2 * sd).mean() <= 1.0


def test_outlier_is_gated_and_does_not_move_the_track():
    t, truth, fixes, std = straight_run(n=200, sigma=0.5)
    f = TrackFilter()
    feed(f, t[:150], fixes[:150], std[:150])
    before = f.state.merged()[0][:3]
    outlier = f.update(t[150], (truth[150] + [40.0, 0, 0]).tolist(), np.diag(np.square(std[150])))
    assert outlier.flags == ("gated",)
    assert abs(outlier.position[0] - before[0]) < 1.0  # coasted on the prediction
    assert feed(f, t[151:152], fixes[151:152], std[151:152])[0].flags == ()


def test_consecutive_outliers_restart_the_filter_where_the_vehicle_is():
    t, truth, fixes, std = straight_run(n=100, sigma=0.5)
    f = TrackFilter(FilterParams(reset_after=3))
    feed(f, t[:50], fixes[:50], std[:50])
    moved = fixes[50:53] + [60.0, 0, 0]
    flags = [e.flags for e in feed(f, t[50:53], moved, std[50:53])]
    assert flags == [("gated",), ("gated",), ("reset",)]
    np.testing.assert_allclose(f.state.merged()[0][:3], moved[-1])


def test_a_long_gap_restarts_and_an_older_or_unfinite_fix_is_refused():
    f = TrackFilter(FilterParams(max_gap_s=5.0))
    assert f.update(0.0, [1, 2, 3], np.eye(3)).flags == ("reset",)
    assert f.update(1.0, [1, 2, 3], np.eye(3)).flags == ()
    assert f.update(7.0, [9, 9, 9], np.eye(3)).flags == ("reset",)
    with pytest.raises(ValueError, match="older"):
        f.update(6.0, [9, 9, 9], np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        f.update(8.0, [float("nan"), 9, 9], np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        f.update(8.0, [9, 9, 9], np.diag([1.0, float("inf"), 1.0]))
    with pytest.raises(ValueError, match="finite"):
        f.update(8.0, [9, 9, 9], np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="finite"):
        f.update(float("inf"), [9, 9, 9], np.eye(3))
    assert f.state.t == 7.0  # a refused fix leaves the state as it was


# --- The filter against a hand-written Kalman filter ---------------------------------------


def test_the_filter_is_the_kalman_filter_on_one_model():
    t, _, fixes, covs = correlated_fixes(25)
    f = TrackFilter(SINGLE)
    got = [f.update(tk, z, c) for tk, z, c in zip(t.tolist(), fixes, covs, strict=True)]
    # the reference, written out: start at the first fix, velocity prior, then predict/update
    x = np.r_[fixes[0], 0.0, 0.0, 0.0]
    p = np.zeros((6, 6))
    p[:3, :3], p[3:, 3:] = covs[0], np.eye(3) * SINGLE.initial_speed_std**2
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        a = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        q = SINGLE.process_noise * np.kron([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]], np.eye(3))
        x, p = a @ x, a @ p @ a.T + q
        gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + covs[k])
        x, p = x + gain @ (fixes[k] - h @ x), (np.eye(6) - gain @ h) @ p
        np.testing.assert_allclose(got[k].position, x[:3], rtol=0, atol=1e-10)
        np.testing.assert_allclose(got[k].velocity, x[3:], rtol=0, atol=1e-10)
        np.testing.assert_allclose(got[k].cov, p[:3, :3], rtol=0, atol=1e-10)
        np.testing.assert_allclose(got[k].std, np.sqrt(np.diag(p)[:3]), rtol=0, atol=1e-10)
        np.testing.assert_allclose(got[k].velocity_std, np.sqrt(np.diag(p)[3:]), rtol=0, atol=1e-10)


def test_a_fix_covariance_is_used_whole():
    """Errors correlated along one direction: the full covariance filter beats the diagonal one
    (on a track that follows the filter's model, so that the full one is the optimal filter)."""
    rng = np.random.default_rng(3)
    t = np.arange(400) / 10.0
    velocity = np.cumsum(np.sqrt(SINGLE.process_noise * 0.1) * rng.standard_normal((400, 3)), axis=0) + [1.5, 0, 0]
    truth = np.array([20.0, 50.0, 40.0]) + np.cumsum(velocity * 0.1, axis=0)
    u = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    cov = 9.0 * np.outer(u, u) + 0.01 * np.eye(3)  # 3 m along the diagonal, 0.1 m across
    fixes = truth + rng.standard_normal((len(t), 3)) @ np.linalg.cholesky(cov).T
    full = TrackFilter(SINGLE)
    diag = TrackFilter(SINGLE)
    e_full = np.array([full.update(tk, z, cov).position for tk, z in zip(t.tolist(), fixes, strict=True)])
    e_diag = np.array(
        [diag.update(tk, z, np.diag(np.diag(cov))).position for tk, z in zip(t.tolist(), fixes, strict=True)]
    )
    across = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)  # the fixes' well-observed direction
    assert np.abs((e_full - truth) @ across)[50:].mean() < 0.5 * np.abs((e_diag - truth) @ across)[50:].mean()


def test_a_direction_a_fix_does_not_observe_cannot_run_off():
    """~1e3 m along y (an azimuth on the midplane): the ceiling keeps the track near its fixes."""
    t, truth, fixes, _ = straight_run(n=300, sigma=0.0)
    rng = np.random.default_rng(1)
    fixes = fixes + np.c_[0.1 * rng.standard_normal(300), 10 * rng.standard_normal(300), np.zeros(300)]
    cov = np.diag([0.01, 1e6, 0.01])
    f = TrackFilter()
    est = np.array([f.update(tk, z, cov).position for tk, z in zip(t.tolist(), fixes, strict=True)])
    assert np.abs(est - truth)[:, 1].max() < 30.0


def test_the_manoeuvre_model_takes_over_in_a_turn_and_the_track_holds():
    domain = Domain((10.0, 10.0, 10.0), (110.0, 110.0, 110.0))
    times, truth = trajectories.fly(trajectories.survey, domain, 1.5, 10.0)
    rng = np.random.default_rng(0)
    cov = np.diag([0.25, 0.25, 0.04])
    fixes = truth + rng.standard_normal(truth.shape) * np.sqrt(np.diag(cov))
    f = TrackFilter()
    est = [f.update(tk, z, cov) for tk, z in zip(times.tolist(), fixes, strict=True)]
    mode = np.array([e.mode_probability for e in est])
    turn = int(np.argmax(times >= 60.0 / 1.5))  # the first 90-degree turn, at the end of the first leg
    quiet = mode[turn - 150 : turn].mean()
    assert quiet < 0.1
    assert mode[turn : turn + 30].max() > 0.5  # within 3 s of the turn
    assert mode[turn + 150 : turn + 200].mean() < 0.2  # and quiet again on the next leg
    assert not any("reset" in e.flags for e in est[1:])
    err = np.abs(np.array([e.position for e in est]) - truth)
    assert err[turn : turn + 50].max() < 2.0


# --- Updating on the reading itself --------------------------------------------------------


def test_the_reading_update_beats_the_fix_update_and_its_covariance_is_honest():
    """The fix's error is not white along the track (the posterior median's bias moves slowly with the
    position); the reading's likelihood is, so a filter of readings does better, and its NEES is ~3."""
    layout, t, truth, readings, _, fixes, covs = reading_run(trajectories.circle, count=900)
    on_fix, on_reading = TrackFilter(), TrackFilter()
    a, b = [], []
    for k in range(len(t)):
        a.append(on_fix.update(t[k], fixes[k], covs[k]))
        b.append(on_reading.update(t[k], fixes[k], covs[k], Reading(layout, readings[k].tolist(), 0.05)))
    skip = 100  # the start: both converge from the first fix
    err_fix = np.array([e.position for e in a])[skip:] - truth[skip:]
    err = np.array([e.position for e in b])[skip:] - truth[skip:]
    assert (np.abs(err).mean(axis=0) < np.abs(err_fix).mean(axis=0)).all()
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(np.array([e.cov for e in b])[skip:]), err).mean()
    assert 2.0 < nees < 4.5
    assert not any("reset" in e.flags for e in b[1:])


def test_where_a_reading_does_not_observe_a_direction_the_filter_takes_the_fix():
    """On the midplane the azimuth is unobserved (the Cramer-Rao std there is ~1e3 m): linearized, the
    reading would pull the track anywhere; the fix, which knows the domain, holds it."""
    path = functools.partial(trajectories.straight, z0=50.0, z1=50.0)
    layout, t, truth, readings, _, fixes, covs = reading_run(path, count=300)
    with_reading, without = TrackFilter(), TrackFilter()
    for k in range(len(t)):
        e = with_reading.update(t[k], fixes[k], covs[k], Reading(layout, readings[k].tolist(), 0.05))
        f = without.update(t[k], fixes[k], covs[k])
        assert e == f
    # and a noise-free reading has no likelihood: the fix again
    assert not Reading(layout, readings[0].tolist(), 0.0).usable


def test_measurement_covariances_clamp_exactly_the_rows_an_eigendecomposition_would():
    """Rows are decomposed only where the minors test cannot rule a clamp out; the result is the same as
    decomposing every row, over six decades of scale, near-singular rows and rows right at the bounds."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(3000, 3, 3))
    covs = a @ np.swapaxes(a, 1, 2) * rng.choice([1e-8, 1e-6, 1e-2, 1.0, 1e2, 1e4], size=(3000, 1, 1))
    covs[:100] = np.eye(3) * 0.001**2  # exactly at the floor
    covs[100:200] = np.eye(3) * 50.0**2  # exactly at the ceiling
    covs[200:300, 2, :] = covs[200:300, 0, :] = covs[200:300, 0, :] + 1e-9  # rank-deficient, nearly
    covs[200:300, :, 2] = covs[200:300, :, 0]
    for min_std, max_std in ((0.001, 50.0), (0.01, float("inf")), (1.0, 10.0)):
        r = symmetric(covs.copy())
        w, v = np.linalg.eigh(r)
        floor, ceiling = min_std**2, max_std**2
        clamp = (w.min(axis=1) < floor) | (w.max(axis=1) > ceiling)
        r[clamp] = symmetric((v[clamp] * np.clip(w[clamp], floor, ceiling)[:, None, :]) @ np.swapaxes(v[clamp], 1, 2))
        assert clamp.any() and not clamp.all()
        np.testing.assert_array_equal(measurement_covariances(covs.tolist(), min_std, max_std), r)


def test_readings_as_arrays_filter_as_reading_by_reading():
    """`Readings` (what ingest passes for a batch that is all new) against a `Reading` a fix, the same
    run to the bit: some rows with no noise stated (updated on the fix), some with a depth."""
    layout, t, _, readings, z, fixes, covs = reading_run(trajectories.spiral, depth_std=0.3, count=150)
    n = len(t)
    level = np.where(np.arange(n) % 7 == 3, 0.0, 0.05)
    floor = np.zeros(n)
    depth = np.where(np.arange(n) % 3 == 0, z, np.nan)
    depth_std = np.where(np.isfinite(depth), 0.3, np.nan)
    one_by_one = [
        Reading(layout, readings[i].tolist(), level[i], floor[i], depth[i], depth_std[i], 1e-3) for i in range(n)
    ]
    as_arrays = Readings(layout, readings, level, floor, depth, depth_std, 1e-3)
    a = TrackFilter(FilterParams()).run(t.tolist(), fixes.tolist(), covs.tolist(), one_by_one)
    b = TrackFilter(FilterParams()).run(t, fixes, covs, as_arrays)
    for name in ("t", "mean", "cov", "mode_probability", "flags", "packed"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_the_innovations_average_their_dof_on_the_right_field_and_show_a_wrong_one_with_a_depth():
    """Each update's normalized innovation squared averages its dimension where the readings come from
    the filter's own layout (1 % noise). From a field 10 % stronger, three components alone still fit (the
    track shifts); with a depth beside them the misfit shows, well above the dimension."""
    layout, t, truth, readings, z, fixes, covs = reading_run(trajectories.circle, 0, 0.01, 0.05, count=600)
    for scale, depth, dof, lo, hi in ((1.0, False, 3, 2.4, 3.5), (1.1, False, 3, 2.4, 3.5), (1.0, True, 4, 3.3, 4.6),
                                      (1.1, True, 4, 7.0, np.inf)):  # fmt: skip
        rows = [
            Reading(layout, (scale * r).tolist(), 0.01, z=zi if depth else math.nan, z_std=0.05)
            for r, zi in zip(readings, z, strict=True)
        ]
        run = TrackFilter().run(t, fixes, covs, rows)
        assert np.isnan(run.nis[0]) and run.nis_dof[0] == 0  # the start updates on nothing
        assert set(run.nis_dof[1:].tolist()) == {dof}
        assert lo < run.nis[100:].mean() < hi, (scale, depth, run.nis[100:].mean())
    both = type(run).concatenate([run, run])
    assert len(both.nis) == len(both.nis_dof) == 2 * len(t)
