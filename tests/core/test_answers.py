"""The plain path's compiled passes against the numpy steps they stand for: the answers at the roots
(efiln.kernels.answers), the readings check, and the rows the root search retries."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from efiln import kernels, layouts, physics
from efiln.bundle import load_bundle
from efiln.kernels.answers import root_answers
from efiln.solver import Localizer, ReadingsError, check_readings, relative_miss
from efiln.solver.fixes import FLAG_SETS, ROOT, valid
from efiln.solver.localizer import IN_DOMAIN_TOLERANCE
from efiln.solver.search import RETRY_MISFIT, RETRY_OUTSIDE_SHARE, RootSearch, _unfinished
from efiln.uncertainty import INFORMATION_GUARD, RELATIVE_GUARD, covariance_from_jacobian, sigma

DEFAULT_BUNDLE = Path(__file__).resolve().parents[2] / "models" / "efiln" / "3"
LAYOUTS = {"paper": (physics.paper_layout(), physics.Domain())} | {
    name: make() for name, make in layouts.PRESETS.items()
}


def roots_like(layout, domain, count, seed):
    """Positions in, near and far outside the domain (some at the paper's midplane, some not finite),
    the field and Jacobian there, readings near that field, and a converged mask."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    p = rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), (count, 3)).T
    p[2, : count // 5] = 50.0
    p[:, 1 : count // 4 : 7] = np.clip(p[:, 1 : count // 4 : 7], lo[:, None], hi[:, None])  # on the faces
    e, jac = physics.field_stacked(layout, p, jacobian=True)
    m = e * (1 + 10.0 ** rng.uniform(-14, -1, count) * rng.standard_normal((3, count)))
    p[:, -3], jac[:, :, -2], e[:, -1] = np.nan, 0.0, np.inf  # not finite, singular, a field past float64
    return m, p, e, jac, rng.random(count) < 0.9


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("noise", [0.0, 0.03])
def test_root_answers_match_the_numpy_steps(name, noise):
    layout, domain = LAYOUTS[name]
    m, p, e, jac, converged = roots_like(layout, domain, 400, seed=len(name))
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    span = float(np.max(hi - lo))
    faces = (lo - IN_DOMAIN_TOLERANCE, hi + IN_DOMAIN_TOLERANCE)
    p[0, 5], p[1, 6] = faces[0][0], faces[1][1]  # on a face as widened: inside
    with np.errstate(all="ignore"):
        cov, std, residual, in_domain, answerable, codes, chi2 = root_answers(
            m, p, e, jac, converged, noise, RELATIVE_GUARD, INFORMATION_GUARD, faces, span
        )
        want_cov = covariance_from_jacobian(e, jac, 0.0, RELATIVE_GUARD)
        want_std = noise * np.sqrt(kernels.diagonal(want_cov))
        want_residual = relative_miss(e, m)
    want_in = domain.contains(p.T, tolerance=IN_DOMAIN_TOLERANCE)
    np.testing.assert_allclose(cov, want_cov, rtol=1e-12, atol=0, equal_nan=True)
    np.testing.assert_allclose(std, want_std, rtol=1e-12, atol=0, equal_nan=True)
    np.testing.assert_allclose(residual, want_residual, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(in_domain, want_in)
    if noise > 0:  # the amortized head's gate reads it
        with np.errstate(all="ignore"):
            want_chi2 = np.sum(((e - m) / sigma(e, noise, RELATIVE_GUARD)) ** 2, axis=0)
        np.testing.assert_allclose(chi2, want_chi2, rtol=1e-12, atol=0, equal_nan=True)
    want_codes = kernels.flag_codes(p, want_cov, converged, want_residual, want_in, noise, span)
    np.testing.assert_array_equal(codes, want_codes)
    finite = np.isfinite(p).all(axis=0) & np.isfinite(want_std).all(axis=0) & np.isfinite(want_residual)
    np.testing.assert_array_equal(answerable, finite)
    assert in_domain.any() and not in_domain.all() and not answerable.all()
    assert len(set(codes.tolist())) >= 4  # the inputs reach several flag combinations


@pytest.fixture(scope="module")
def localizer():
    return Localizer.from_bundle(load_bundle(DEFAULT_BUNDLE))


@pytest.mark.parametrize("refine", [True, False])
def test_plain_answers_are_the_general_steps(localizer, refine):
    """The compiled answers (Localizer._at_roots) as the steps _fixes composes would give them."""
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(localizer.domain.min), np.asarray(localizer.domain.max)
    truth = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), (300, 3))
    readings = physics.field(localizer.layout, truth) * (1 + 1e-3 * rng.standard_normal((300, 3)))
    fixes = localizer.localize(readings, refine=refine)
    m = np.ascontiguousarray(readings.T)
    with np.errstate(all="ignore"):
        guess = np.ascontiguousarray(localizer.predictor.predict(readings).T)
        p, converged, e, jac = localizer._roots(m, guess, refine, 0.0, 0.0, None)
        cov = covariance_from_jacobian(e, jac, 0.0, localizer.floor)
        want = localizer._fixes(p, 0.0 * np.sqrt(kernels.diagonal(cov)), relative_miss(e, m), cov, converged, m,
                                0.0, 0.0, None, [ROOT] * 300)  # fmt: skip
    np.testing.assert_array_equal(fixes.positions, want.positions)
    np.testing.assert_allclose(fixes.residual, want.residual, rtol=1e-12)
    np.testing.assert_array_equal(fixes.std, want.std)
    for name in ("in_domain", "answerable", "valid"):
        np.testing.assert_array_equal(getattr(fixes, name), getattr(want, name))
    assert fixes.flags == want.flags and fixes.crb_shape is None and fixes.fit_chi2 is None
    assert fixes.posterior == ["root" if refine else "network"] * 300
    np.testing.assert_array_equal(fixes.valid, valid(fixes.in_domain, fixes.flags, fixes.std))
    assert len(set(fixes.flags)) >= 2 and not fixes.valid.all()
    assert fixes.valid.any() or not refine  # a network's guess alone never fits to the residual limit
    assert all(flags in FLAG_SETS for flags in fixes.flags)


def check_readings_numpy(readings):
    """check_readings as array operations: the reference of its compiled pass."""
    finite = np.isfinite(readings).all(axis=1)
    if not finite.all():
        raise ReadingsError(f"row {int(np.argmin(finite))} is not finite")
    with np.errstate(over="ignore"):
        squared = np.einsum("ni,ni->n", readings, readings)
    zero = ~(squared > 0)
    if zero.any():
        raise ReadingsError(f"row {int(np.argmax(zero))} is a zero field")
    huge = ~np.isfinite(squared)
    if huge.any():
        raise ReadingsError(f"row {int(np.argmax(huge))} is too large to square")


def outcome(check, readings):
    try:
        check(readings)
    except ReadingsError as exc:
        return " ".join(str(exc).split()[:2] + str(exc).split()[2:5])[:24]
    return None


VALUES = st.sampled_from([0.0, -0.0, 1.0, -2.5e-3, 1e-160, 1e-200, 1e160, 1e200, np.nan, np.inf, -np.inf, 1e-320])


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 6), st.just(3)), elements=VALUES | st.floats(-1e3, 1e3)))
def test_check_readings_matches_its_numpy_reference(readings):
    assert outcome(check_readings, readings) == outcome(check_readings_numpy, readings)


@pytest.mark.parametrize("name", LAYOUTS)
def test_unfinished_rows_match_the_numpy_test(name):
    layout, domain = LAYOUTS[name]
    m, p, e, _, converged = roots_like(layout, domain, 400, seed=7)
    e[:, ::3] = m[:, ::3] * (1 + 1e-10 * np.random.default_rng(1).standard_normal((3, len(m[0, ::3]))))
    search = RootSearch(layout, domain, RELATIVE_GUARD)
    unfinished = np.empty(400, dtype=bool)
    _unfinished(m, p, e, converged, *search._retry_faces, unfinished)
    with np.errstate(all="ignore"):
        miss = relative_miss(e, m)
    inside = domain.contains(p.T, tolerance=RETRY_OUTSIDE_SHARE * search.span)
    np.testing.assert_array_equal(unfinished, ~converged | (miss > RETRY_MISFIT) | ~inside)
    assert unfinished.any() and not unfinished.all()
