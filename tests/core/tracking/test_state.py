"""A filter's state: exact as packed bytes, and a filter rebuilt from it reruns to the bit."""

import numpy as np
import pytest

from efiln.tracking import FilterParams, TrackFilter, TrackState
from tests.core.tracking.runs import correlated_fixes, feed, straight_run


def test_state_round_trip_continues_identically():
    t, _, fixes, std = straight_run(n=60)
    a = TrackFilter()
    feed(a, t[:30], fixes[:30], std[:30])
    b = TrackFilter(state=TrackState.from_bytes(a.state.to_bytes()))
    rest_a = feed(a, t[30:], fixes[30:], std[30:])
    rest_b = feed(b, t[30:], fixes[30:], std[30:])
    assert [e.position for e in rest_a] == [e.position for e in rest_b]


def test_a_packed_state_is_exact_and_a_rebuilt_filter_reruns_to_the_bit():
    t, _, fixes, covs = correlated_fixes(80, seed=5)
    f = TrackFilter()
    states, estimates = [], []
    for tk, z, c in zip(t.tolist(), fixes, covs, strict=True):
        estimates.append(f.update(tk, z, c))
        states.append(f.state.to_bytes())
    for k in (0, 17, 40, 78):
        loaded = TrackState.from_bytes(states[k])
        assert loaded.to_bytes() == states[k]
        assert loaded.t == estimates[k].t and loaded.flags == estimates[k].flags
        rebuilt = TrackFilter(FilterParams(), loaded)
        again = [
            rebuilt.update(tk, z, c)
            for tk, z, c in zip(t[k + 1 :].tolist(), fixes[k + 1 :], covs[k + 1 :], strict=True)
        ]
        assert again == estimates[k + 1 :]
        assert rebuilt.state.to_bytes() == states[-1]
    # a stored state stands for the estimate the filter answered, to the bit
    mean, cov = TrackState.from_bytes(states[30]).merged()
    e = estimates[30]
    assert mean.tolist() == [*e.position, *e.velocity]
    assert cov[:3, :3].tolist() == e.cov and np.sqrt(np.diag(cov)).tolist() == [*e.std, *e.velocity_std]


def test_a_run_packs_each_fix_s_state_as_to_bytes_does():
    t, _, fixes, covs = correlated_fixes(60, seed=6)
    whole = TrackFilter().run(t, fixes, covs, [None] * len(t))
    one_by_one = TrackFilter()
    for k, (tk, z, c) in enumerate(zip(t.tolist(), fixes, covs, strict=True)):
        assert one_by_one.update(tk, z, c) == whole.estimates()[k]
        packed = whole.states()[k]
        assert packed == one_by_one.state.to_bytes()
        loaded = TrackState.from_bytes(packed)
        for name in ("means", "covs", "probabilities"):  # every float, bit for bit
            assert getattr(loaded, name).tobytes() == getattr(one_by_one.state, name).tobytes()
        assert (loaded.t, loaded.rejected, loaded.flags) == (one_by_one.state.t, one_by_one.state.rejected,
                                                              one_by_one.state.flags)  # fmt: skip
        assert TrackState.load(packed).to_bytes() == packed
        assert TrackState.load(loaded) is loaded
    k = 25
    rebuilt = TrackFilter(FilterParams(), TrackState.from_bytes(whole.states()[k]))
    rest = rebuilt.run(t[k + 1 :], fixes[k + 1 :], covs[k + 1 :], [None] * (len(t) - k - 1))
    assert rest.states() == whole.states()[k + 1 :]


def test_a_state_is_its_bytes_and_nothing_else():
    assert TrackState.from_bytes(TrackState().to_bytes()).t is None
    with pytest.raises(ValueError, match="not one"):
        TrackState.from_bytes(b"\0" * 80)
    with pytest.raises(ValueError, match="not one"):
        TrackState.from_bytes(b"")
    with pytest.raises(TypeError, match="packed bytes"):
        TrackState.load({"t": 1.0})  # type: ignore[arg-type]


def test_a_state_made_from_a_fix_with_both_models_alike_tracks_on():
    """A state built by hand (both models at one fix, as a store's upgrade makes them) packs, loads and
    tracks on from where it says the vehicle is."""
    mean = np.array([20.0, 50.0, 40.0, 1.5, 0.0, 0.0])
    cov = np.diag([0.04, 0.05, 0.01, 0.01, 0.02, 0.005])
    cov[0, 3] = cov[3, 0] = 0.01
    state = TrackState(10.0, np.repeat(mean[None], 2, axis=0), np.repeat(cov[None], 2, axis=0), np.array([0.5, 0.5]), 2)
    loaded = TrackState.from_bytes(state.to_bytes())
    merged_mean, merged_cov = loaded.merged()
    assert merged_mean.tolist() == mean.tolist() and merged_cov.tolist() == cov.tolist()
    assert loaded.rejected == 2 and loaded.t == 10.0 and loaded.flags == ()
    f = TrackFilter(state=loaded)
    est = f.update(10.1, [20.16, 50.0, 40.0], np.diag([0.04, 0.04, 0.01]))
    assert est.flags == () and abs(est.position[0] - 20.15) < 0.05
    assert f.state.rejected == 0  # an accepted fix ends the run of outliers
