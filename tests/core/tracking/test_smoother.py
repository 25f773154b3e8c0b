"""The smoother: the batch least-squares solution on a linear problem, segments split at a restart."""

import numpy as np

from efiln.tracking import FilterParams, TrackFilter, TrackState, process_covariance, smooth, transition
from tests.core.tracking.runs import SINGLE, correlated_fixes, feed, straight_run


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
        states.append(f.state.to_bytes())
    got = smooth(states, SINGLE)
    mean, cov = batch_solution(t, fixes, covs, SINGLE)
    np.testing.assert_allclose([e.position for e in got], mean[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose([e.velocity for e in got], mean[:, 3:], rtol=0, atol=1e-9)
    np.testing.assert_allclose([e.cov for e in got], cov, rtol=0, atol=1e-9)
    assert [e.t for e in got] == t.tolist()
    assert smooth([TrackState.from_bytes(s) for s in states], SINGLE) == got  # states or their bytes alike


def test_the_smoother_splits_at_a_restart_and_ends_on_the_filtered_estimate():
    t, truth, fixes, std = straight_run(n=200, sigma=0.5)
    params = FilterParams(reset_after=3)
    f = TrackFilter(params)
    states, est = [], []
    fixes = fixes.copy()
    fixes[100:] += [60.0, 0, 0]
    for k in range(len(t)):
        est.extend(feed(f, t[k : k + 1], fixes[k : k + 1], std[k : k + 1]))
        states.append(f.state.to_bytes())
    restart = next(k for k in range(1, 200) if "reset" in est[k].flags)
    smoothed = smooth(states, params)
    whole = [e.position for e in smoothed]
    assert whole[restart:] == [e.position for e in smooth(states[restart:], params)]
    assert whole[:restart] == [e.position for e in smooth(states[:restart], params)]
    assert smoothed[-1] == est[-1]
    # and it is better than the filter where it has the future to look at
    pos = np.array(whole)[:90]
    filtered = np.array([e.position for e in est])[:90]
    assert np.abs(pos - truth[:90]).mean() < 0.8 * np.abs(filtered - truth[:90]).mean()
    assert smooth([], params) == []
