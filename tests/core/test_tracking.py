import numpy as np
import pytest

from efiln.tracking import ConstantVelocityFilter, FilterParams, TrackState


def straight_run(n=600, rate=10.0, speed=1.5, sigma=2.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    truth = np.stack([10 + speed * t, 50 + 0 * t, 40 + 0.2 * t], axis=1)
    return t, truth, truth + sigma * rng.standard_normal(truth.shape), np.full_like(truth, sigma)


def run(f, t, fixes, std):
    return [f.update(ti, p, s) for ti, p, s in zip(t.tolist(), fixes.tolist(), std.tolist(), strict=False)]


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


def test_state_round_trip_continues_identically():
    t, _, fixes, std = straight_run(n=60)
    a = ConstantVelocityFilter()
    run(a, t[:30], fixes[:30], std[:30])
    b = ConstantVelocityFilter(state=TrackState.from_dict(a.state.to_dict()))
    rest_a = run(a, t[30:], fixes[30:], std[30:])
    rest_b = run(b, t[30:], fixes[30:], std[30:])
    assert [e.position for e in rest_a] == [e.position for e in rest_b]
