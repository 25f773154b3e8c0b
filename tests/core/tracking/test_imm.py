"""One IMM step: the algebra, and the compiled step held to the readable one."""

import numpy as np
import pytest

from efiln import trajectories
from efiln.tracking import (
    FilterParams,
    Reading,
    TrackFilter,
    TrackState,
    mix_and_predict,
    process_covariance,
    reading_measurement,
    switching,
    transition,
    update_reference,
)
from tests.core.tracking.runs import reading_run


def test_the_algebra():
    assert transition(0.5) @ np.r_[1.0, 2, 3, 4, 5, 6] == pytest.approx([3, 4.5, 6, 4, 5, 6])
    assert process_covariance(2.0, 1.0)[0, 3] == pytest.approx(1.0)
    pi = switching(FilterParams(), 0.7)
    np.testing.assert_allclose(pi.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    assert pi[0, 1] == pytest.approx(-np.expm1(-0.7 / 120.0)) and pi[1, 0] == pytest.approx(-np.expm1(-0.7 / 5.0))


def test_the_compiled_step_is_the_readable_one():
    layout, t, truth, readings, z, fixes, covs = reading_run(trajectories.spiral, depth_std=0.3, count=120)
    params = FilterParams()
    for with_depth in (False, True):
        f = TrackFilter(params)
        checked = 0
        for k in range(len(t)):
            reading = Reading(layout, readings[k].tolist(), 0.05, 1e-7, z[k] if with_depth else np.nan, 0.3)
            before = TrackState.from_bytes(f.state.to_bytes())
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
