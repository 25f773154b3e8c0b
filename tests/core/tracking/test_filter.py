import json

import numpy as np
import pytest

from efiln import trajectories
from efiln.physics import Domain
from efiln.tracking import (
    ConstantVelocityFilter,
    FilterParams,
    TrackFilter,
    TrackState,
    estimate_of,
    process_covariance,
    smooth,
    transition,
)
from tests.conftest import ROOT

# One model twice: the IMM is then exactly one Kalman filter (the same Q in both, so the
# models never part), which the hand-written references below can be held against.
SINGLE = FilterParams(process_noise=0.05, manoeuvre_noise=0.05)


def straight_run(n=600, rate=10.0, speed=1.5, sigma=2.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    truth = np.stack([10 + speed * t, 50 + 0 * t, 40 + 0.2 * t], axis=1)
    return t, truth, truth + sigma * rng.standard_normal(truth.shape), np.full_like(truth, sigma)


def run(f, t, fixes, std):
    return [f.update(ti, p, s) for ti, p, s in zip(t.tolist(), fixes.tolist(), std.tolist(), strict=False)]


def correlated_fixes(n, seed=0, dt=0.1):
    """A gently curving track, irregular steps, fixes with random correlated 3x3 covariances."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.r_[0.0, dt * rng.uniform(0.5, 1.5, n - 1)])
    truth = np.stack([20 + 1.2 * t, 30 + 0.8 * t + 0.05 * t * t, 40 - 0.3 * t], axis=1)
    covs, fixes = [], []
    for k in range(n):
        a = rng.standard_normal((3, 3))
        c = a @ a.T + 0.2 * np.eye(3)
        covs.append(c)
        fixes.append(truth[k] + np.linalg.cholesky(c) @ rng.standard_normal(3))
    return t, truth, np.array(fixes), np.array(covs)


# --- The former API, through the wrapper: the behaviour the service relies on -------------


def test_filter_beats_single_fixes_and_learns_velocity():
    t, truth, fixes, std = straight_run()
    est = run(ConstantVelocityFilter(), t, fixes, std)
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
    f = ConstantVelocityFilter()
    run(f, t[:150], fixes[:150], std[:150])
    before = f.state.position.copy()
    outlier = f.update(t[150], (truth[150] + [40.0, 0, 0]).tolist(), std[150].tolist())
    assert outlier.flags == ("gated",)
    assert abs(outlier.position[0] - before[0]) < 1.0  # coasted on the prediction
    assert run(f, t[151:152], fixes[151:152], std[151:152])[0].flags == ()


def test_consecutive_outliers_restart_the_filter_where_the_vehicle_is():
    t, truth, fixes, std = straight_run(n=100, sigma=0.5)
    f = ConstantVelocityFilter(FilterParams(reset_after=3))
    run(f, t[:50], fixes[:50], std[:50])
    moved = fixes[50:53] + [60.0, 0, 0]
    flags = [e.flags for e in run(f, t[50:53], moved, std[50:53])]
    assert flags == [("gated",), ("gated",), ("reset",)]
    np.testing.assert_allclose(f.state.position, moved[-1])


def test_a_long_gap_restarts_and_an_older_fix_is_refused():
    f = ConstantVelocityFilter(FilterParams(max_gap_s=5.0))
    assert f.update(0.0, [1, 2, 3], [1, 1, 1]).flags == ("reset",)
    assert f.update(1.0, [1, 2, 3], [1, 1, 1]).flags == ()
    assert f.update(7.0, [9, 9, 9], [1, 1, 1]).flags == ("reset",)
    with pytest.raises(ValueError, match="older"):
        f.update(6.0, [9, 9, 9], [1, 1, 1])
    with pytest.raises(ValueError, match="finite"):
        f.update(8.0, [float("nan"), 9, 9], [1, 1, 1])
    with pytest.raises(ValueError, match="finite"):
        f.update(8.0, [9, 9, 9], [1, float("inf"), 1])
    with pytest.raises(ValueError, match="finite"):
        TrackFilter().update(8.0, [9, 9, 9], np.full((3, 3), np.nan))


def test_state_round_trip_continues_identically():
    t, _, fixes, std = straight_run(n=60)
    a = ConstantVelocityFilter()
    run(a, t[:30], fixes[:30], std[:30])
    b = ConstantVelocityFilter(state=TrackState.from_dict(a.state.to_dict()))
    rest_a = run(a, t[30:], fixes[30:], std[30:])
    rest_b = run(b, t[30:], fixes[30:], std[30:])
    assert [e.position for e in rest_a] == [e.position for e in rest_b]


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
    assert transition(0.5) @ np.r_[1.0, 2, 3, 4, 5, 6] == pytest.approx([3, 4.5, 6, 4, 5, 6])
    assert process_covariance(2.0, 1.0)[0, 3] == pytest.approx(1.0)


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


# --- Manoeuvres -----------------------------------------------------------------------------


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


# --- Stored states: exact, rebuildable, former ones converted --------------------------------


def test_a_state_survives_json_exactly_and_a_rebuilt_filter_reruns_to_the_bit():
    t, _, fixes, covs = correlated_fixes(80, seed=5)
    f = TrackFilter()
    states, estimates = [], []
    for tk, z, c in zip(t.tolist(), fixes, covs, strict=True):
        estimates.append(f.update(tk, z, c))
        states.append(json.loads(json.dumps(f.state.to_dict())))
    for k in (0, 17, 40, 78):
        assert TrackState.from_dict(states[k]).to_dict() == states[k]
        rebuilt = TrackFilter(FilterParams(), TrackState.from_dict(states[k]))
        again = [
            rebuilt.update(tk, z, c)
            for tk, z, c in zip(t[k + 1 :].tolist(), fixes[k + 1 :], covs[k + 1 :], strict=True)
        ]
        assert again == estimates[k + 1 :]
        assert rebuilt.state.to_dict() == states[-1]
    assert estimate_of(TrackState.from_dict(states[30])) == estimates[30]


def test_a_packed_state_is_exact_and_a_run_packs_each_fix_s_state_as_to_bytes_does():
    t, _, fixes, covs = correlated_fixes(60, seed=6)
    whole = TrackFilter().run(t, fixes, covs, [None] * len(t))
    one_by_one = TrackFilter()
    for k, (tk, z, c) in enumerate(zip(t.tolist(), fixes, covs, strict=True)):
        assert one_by_one.update(tk, z, c) == whole.estimates()[k]
        packed = whole.states()[k]
        assert packed == one_by_one.state.to_bytes()
        loaded = TrackState.from_bytes(packed)
        assert loaded.to_dict() == one_by_one.state.to_dict()  # every float, bit for bit
        assert TrackState.load(packed).to_bytes() == packed
    k = 25
    rebuilt = TrackFilter(FilterParams(), TrackState.from_bytes(whole.states()[k]))
    rest = rebuilt.run(t[k + 1 :], fixes[k + 1 :], covs[k + 1 :], [None] * (len(t) - k - 1))
    assert rest.states() == whole.states()[k + 1 :]
    assert TrackState.from_bytes(TrackState().to_bytes()).t is None
    with pytest.raises(ValueError, match="not one"):
        TrackState.from_bytes(b"\0" * 80)


def test_a_state_stored_by_the_former_filter_loads_and_tracks_on():
    former = {
        "t": 10.0,
        "position": [20.0, 50.0, 40.0],
        "velocity": [1.5, 0.0, 0.0],
        "covariance": [[0.04, 0.01, 0.01], [0.05, 0.0, 0.02], [0.01, 0.001, 0.005]],
        "rejected": 2,
    }
    state = TrackState.from_dict(former)
    mean, cov = state.merged()
    assert mean.tolist() == [20.0, 50.0, 40.0, 1.5, 0.0, 0.0]
    assert cov[0, 0] == 0.04 and cov[0, 3] == cov[3, 0] == 0.01 and cov[4, 4] == 0.02 and cov[0, 1] == 0.0
    assert state.rejected == 2 and state.t == 10.0
    est = ConstantVelocityFilter(state=state).update(10.1, [20.16, 50.0, 40.0], [0.2, 0.2, 0.1])
    assert est.flags == () and abs(est.position[0] - 20.15) < 0.05
    assert TrackState.from_dict(state.to_dict()).to_dict() == state.to_dict()
    with pytest.raises(ValueError, match="format"):
        TrackState.from_dict({**state.to_dict(), "format": 99})


# --- The smoother -----------------------------------------------------------------------------


def batch_solution(t, fixes, covs, params):
    """The smoothed means and position covariances as one least-squares problem over all states:
    flat prior on the first position, N(0, v0^2) on its velocity, process and fix terms."""
    n = len(t)
    info = np.zeros((6 * n, 6 * n))
    vector = np.zeros(6 * n)
    info[3:6, 3:6] += np.eye(3) / params.initial_speed_std**2
    for k in range(n):
        rk = np.linalg.inv(covs[k])
        info[6 * k : 6 * k + 3, 6 * k : 6 * k + 3] += rk
        vector[6 * k : 6 * k + 3] += rk @ fixes[k]
    for k in range(n - 1):
        dt = t[k + 1] - t[k]
        a = np.hstack([-transition(dt), np.eye(6)])  # x_{k+1} - F x_k
        block = slice(6 * k, 6 * k + 12)
        info[block, block] += a.T @ np.linalg.inv(process_covariance(params.process_noise, dt)) @ a
    mean = np.linalg.solve(info, vector).reshape(n, 6)
    cov = np.linalg.inv(info)
    return mean, np.array([cov[6 * k : 6 * k + 3, 6 * k : 6 * k + 3] for k in range(n)])


def test_the_smoother_is_the_batch_least_squares_solution_on_a_linear_problem():
    t, _, fixes, covs = correlated_fixes(40, seed=2, dt=1.0)  # steps of ~1 s: a well-conditioned batch
    f = TrackFilter(SINGLE)
    states = []
    for tk, z, c in zip(t.tolist(), fixes, covs, strict=True):
        f.update(tk, z, c)
        states.append(f.state.to_dict())
    got = smooth(states, SINGLE)
    mean, cov = batch_solution(t, fixes, covs, SINGLE)
    np.testing.assert_allclose([e.position for e in got], mean[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose([e.velocity for e in got], mean[:, 3:], rtol=0, atol=1e-9)
    np.testing.assert_allclose([e.cov for e in got], cov, rtol=0, atol=1e-9)
    assert [e.t for e in got] == t.tolist()


def test_the_smoother_splits_at_a_restart_and_ends_on_the_filtered_estimate():
    t, truth, fixes, std = straight_run(n=200, sigma=0.5)
    f = ConstantVelocityFilter(FilterParams(reset_after=3))
    states, est = [], []
    fixes = fixes.copy()
    fixes[100:] += [60.0, 0, 0]
    for tk, z, s in zip(t.tolist(), fixes.tolist(), std.tolist(), strict=True):
        est.append(f.update(tk, z, s))
        states.append(f.state.to_dict())
    restart = next(k for k in range(1, 200) if "reset" in est[k].flags)
    smoothed = smooth(states, f.params)
    whole = [e.position for e in smoothed]
    assert whole[restart:] == [e.position for e in smooth(states[restart:], f.params)]
    assert whole[:restart] == [e.position for e in smooth(states[:restart], f.params)]
    assert smoothed[-1] == est[-1]
    # and it is better than the filter where it has the future to look at
    pos = np.array(whole)[:90]
    filtered = np.array([e.position for e in est])[:90]
    assert np.abs(pos - truth[:90]).mean() < 0.8 * np.abs(filtered - truth[:90]).mean()
    assert smooth([], f.params) == []


# --- Updating on the reading itself --------------------------------------------------------


def reading_run(path, seed=0, noise=0.05, depth_std=None, count=400):
    """A flight of the paper's layout along `path` at 1.5 m/s and 10 Hz: times, truth, noisy readings,
    the solver's fixes and their Cramer-Rao covariance (as ingest feeds them)."""
    from efiln import physics
    from efiln.bundle import load_bundle
    from efiln.solver import Localizer
    from efiln.uncertainty import fisher_covariance

    bundle = load_bundle(ROOT / "models" / "efiln" / "2")
    t, truth = trajectories.fly(path, bundle.domain, 1.5, 10.0)
    t, truth = t[:count], truth[:count]
    rng = np.random.default_rng(seed)
    readings = physics.add_noise(physics.field(bundle.layout, truth), noise, rng)
    z = None if depth_std is None else truth[:, 2] + depth_std * rng.standard_normal(len(t))
    fixes = Localizer.from_bundle(bundle).localize(readings, True, noise)
    cov = np.moveaxis(fisher_covariance(bundle.layout, fixes.positions.T.copy(), noise), -1, 0)
    return bundle.layout, t, truth, readings, z, fixes.positions, cov


def test_the_compiled_step_is_the_readable_one():
    from efiln.tracking import (
        Reading,
        mix_and_predict,
        reading_measurement,
        switching,
        update_reference,
    )

    layout, t, truth, readings, z, fixes, covs = reading_run(trajectories.spiral, depth_std=0.3, count=120)
    params = FilterParams()
    for with_depth in (False, True):
        f = TrackFilter(params)
        checked = 0
        for k in range(len(t)):
            reading = Reading(layout, readings[k].tolist(), 0.05, 1e-7, z[k] if with_depth else np.nan, 0.3)
            before = TrackState.from_dict(f.state.to_dict())
            e = f.update(t[k], fixes[k], covs[k], reading)
            if before.t is None or "gated" in e.flags:
                continue
            m, p, predicted = mix_and_predict(
                before.means,
                before.covs,
                before.probabilities,
                switching(params, t[k] - before.t),
                params.noises,
                t[k] - before.t,
            )
            parts = [reading_measurement(m[j, :3], reading) for j in range(2)]
            h, nu, r = (np.array([part[i] for part in parts]) for i in range(3))
            assert h.shape[1] == (4 if with_depth else 3)
            means, covs_ref, probabilities, _, _ = update_reference(m, p, predicted, h, nu, r)
            np.testing.assert_allclose(f.state.means, means, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(f.state.covs, covs_ref, rtol=1e-7, atol=1e-12)
            np.testing.assert_allclose(f.state.probabilities, probabilities, rtol=1e-9, atol=1e-12)
            checked += 1
        assert checked > 100


def test_the_reading_update_beats_the_fix_update_and_its_covariance_is_honest():
    """The fix's error is not white along the track (the posterior median's bias moves slowly with the
    position); the reading's likelihood is, so a filter of readings does better, and its NEES is ~3."""
    from efiln.tracking import Reading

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
    import functools

    from efiln.tracking import Reading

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
    from efiln.tracking import _symmetric, measurement_covariances

    rng = np.random.default_rng(7)
    a = rng.normal(size=(3000, 3, 3))
    covs = a @ np.swapaxes(a, 1, 2) * rng.choice([1e-8, 1e-6, 1e-2, 1.0, 1e2, 1e4], size=(3000, 1, 1))
    covs[:100] = np.eye(3) * 0.001**2  # exactly at the floor
    covs[100:200] = np.eye(3) * 50.0**2  # exactly at the ceiling
    covs[200:300, 2, :] = covs[200:300, 0, :] = covs[200:300, 0, :] + 1e-9  # rank-deficient, nearly
    covs[200:300, :, 2] = covs[200:300, :, 0]
    for min_std, max_std in ((0.001, 50.0), (0.01, float("inf")), (1.0, 10.0)):
        r = _symmetric(covs.copy())
        w, v = np.linalg.eigh(r)
        floor, ceiling = min_std**2, max_std**2
        clamp = (w.min(axis=1) < floor) | (w.max(axis=1) > ceiling)
        r[clamp] = _symmetric((v[clamp] * np.clip(w[clamp], floor, ceiling)[:, None, :]) @ np.swapaxes(v[clamp], 1, 2))
        assert clamp.any() and not clamp.all()
        np.testing.assert_array_equal(measurement_covariances(covs.tolist(), min_std, max_std), r)


def test_readings_as_arrays_filter_as_reading_by_reading():
    """`Readings` (what ingest passes for a batch that is all new) against a `Reading` a fix, the same
    run to the bit: some rows with no noise stated (updated on the fix), some with a depth."""
    from efiln.tracking import Reading, Readings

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
