"""Runs of fixes the tracking tests feed the filter."""

import numpy as np

from efiln import trajectories
from efiln.tracking import FilterParams
from tests.conftest import ROOT

# One model twice: the IMM is then exactly one Kalman filter (the same Q in both, so the
# models never part), which the hand-written references can be held against.
SINGLE = FilterParams(process_noise=0.05, manoeuvre_noise=0.05)


def straight_run(n=600, rate=10.0, speed=1.5, sigma=2.0, seed=0):
    """A straight run: times, truth, fixes with per-axis errors of std sigma, and that std per fix."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    truth = np.stack([10 + speed * t, 50 + 0 * t, 40 + 0.2 * t], axis=1)
    return t, truth, truth + sigma * rng.standard_normal(truth.shape), np.full_like(truth, sigma)


def feed(f, t, fixes, std):
    """Each fix to the filter, with its per-axis std as a diagonal covariance."""
    return [f.update(ti, p, np.diag(np.square(s))) for ti, p, s in zip(t.tolist(), fixes.tolist(), std, strict=False)]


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
