"""The noise model, the Cramer-Rao covariance and the posterior, against plain computations."""

import math

import numpy as np
import pytest

from efiln import layouts, physics, tracking, uncertainty

LAYOUTS = {name: make() for name, make in layouts.PRESETS.items()}


def chi2_3_survival(x):
    """P(X > x) for chi-square with 3 degrees of freedom, in closed form."""
    return math.erfc(math.sqrt(x / 2)) + math.sqrt(2 * x / math.pi) * math.exp(-x / 2)


def chi2_4_survival(x):
    """P(X > x) for chi-square with 4 degrees of freedom, in closed form."""
    return math.exp(-x / 2) * (1 + x / 2)


def test_one_gate_for_the_solver_and_the_tracking_filter():
    assert tracking.DEFAULT_GATE is uncertainty.CHI2_GATE
    assert tracking.FilterParams().gate == uncertainty.CHI2_GATE


def test_the_gates_are_the_chi_square_quantiles_at_one_in_a_thousand():
    # Within 1e-12 of the survival, the gates lie within ~3e-12 of the quantiles (16.3 misses by 1.6 %).
    assert chi2_3_survival(uncertainty.CHI2_GATE) == pytest.approx(0.001, rel=1e-12)
    assert chi2_4_survival(uncertainty.CHI2_GATE_DEPTH) == pytest.approx(0.001, rel=1e-12)


def test_the_gates_are_scipys_quantiles():
    chi2 = pytest.importorskip("scipy.stats").chi2
    assert uncertainty.CHI2_GATE == chi2.ppf(0.999, 3)
    assert uncertainty.CHI2_GATE_DEPTH == chi2.ppf(0.999, 4)


def test_sigma_is_relative_and_floored():
    e = np.array([[3.0, 1e-9], [-4.0, 2.0], [0.0, -1.0]])
    magnitude = np.linalg.norm(e, axis=0)
    s = uncertainty.sigma(e, 0.05)
    expected = 0.05 * np.maximum(np.abs(e), uncertainty.RELATIVE_GUARD * magnitude)
    np.testing.assert_array_equal(s, expected)
    assert s[2, 0] == 0.05 * uncertainty.RELATIVE_GUARD * 5.0  # a zero component is not a perfect one
    np.testing.assert_allclose(uncertainty.sigma(e, 0.0), s / 0.05, rtol=1e-15)  # level 0: per unit noise


def points_in(domain, count, seed):
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    return np.random.default_rng(seed).uniform(lo, hi, (count, 3)).T


@pytest.mark.parametrize("name", LAYOUTS)
def test_fisher_covariance_is_the_inverse_information(name):
    layout, domain = LAYOUTS[name]
    p = points_in(domain, 40, 0)
    p = p[:, np.abs(p[2] - 50) > 5]  # off the paper's midplane, where its information is singular
    cov = uncertainty.fisher_covariance(layout, p, 0.05)
    e, jac = physics.field_stacked(layout, p, jacobian=True)
    for n in range(p.shape[1]):
        s = 0.05 * np.maximum(np.abs(e[:, n]), uncertainty.RELATIVE_GUARD * np.linalg.norm(e[:, n]))
        information = jac[:, :, n].T @ np.diag(1 / s**2) @ jac[:, :, n]
        np.testing.assert_allclose(cov[:, :, n], np.linalg.inv(information), rtol=1e-6, atol=1e-9)
    unit = uncertainty.fisher_covariance(layout, p, 0.0)
    np.testing.assert_allclose(cov, 0.05**2 * unit, rtol=1e-12)
    np.testing.assert_array_equal(uncertainty.covariance_from_jacobian(e, jac, 0.05), cov)


def test_singular_information_stays_finite_and_says_so():
    # The paper's midplane: the azimuth is not observed at all.
    p = np.array([[40.0], [30.0], [50.0]])
    cov = uncertainty.fisher_covariance(physics.paper_layout(), p, 0.0)
    assert np.isfinite(cov).all()
    variances = np.linalg.eigvalsh(cov[:, :, 0])
    assert variances.min() > 0 and variances.max() > 1e6 * variances.min()


def test_standard_samples_are_fixed_and_antithetic():
    z = uncertainty.standard_samples(64)
    assert z.shape == (3, 64) and z is uncertainty.standard_samples(64)
    np.testing.assert_array_equal(z[:, :32], -z[:, 32:])
    fresh = np.random.default_rng(uncertainty.SAMPLE_SEED).standard_normal((3, 32))
    np.testing.assert_array_equal(z[:, :32], fresh)


def test_weighted_median_matches_a_plain_one():
    rng = np.random.default_rng(1)
    values = rng.normal(size=(30, 11))
    weights = rng.random((30, 11))
    weights /= weights.sum(axis=1, keepdims=True)
    medians = uncertainty.weighted_median(values, weights)
    for row in range(30):
        pairs = sorted(zip(values[row], weights[row], strict=True))
        cumulative = np.cumsum([weight for _, weight in pairs])
        first_past_half = next(i for i, c in enumerate(cumulative) if c >= 0.5)
        assert medians[row] == pairs[first_past_half][0]


def test_chi_square_matches_a_plain_sum():
    layout, domain = LAYOUTS["paper-seawater"]
    p = points_in(domain, 20, 2)
    readings = physics.field_stacked(layout, p)[0] * (1 + 0.05 * np.random.default_rng(3).standard_normal((3, 20)))
    chi2 = uncertainty.chi_square(layout, p, readings, 0.05)
    e = physics.field_stacked(layout, p)[0]
    for n in range(20):
        s = 0.05 * np.maximum(np.abs(e[:, n]), uncertainty.RELATIVE_GUARD * np.linalg.norm(e[:, n]))
        np.testing.assert_allclose(chi2[n], np.sum(((e[:, n] - readings[:, n]) / s) ** 2), rtol=1e-12)


def test_posterior_median_of_a_precise_reading_is_the_root_and_its_spread_the_bound():
    # At 0.1 % noise the posterior is the Laplace Gaussian: its median is the
    # root to a small share of the std, its std the Cramer-Rao std.
    layout, domain = LAYOUTS["seabed-hub"]
    p = points_in(domain, 50, 4)
    readings = physics.field_stacked(layout, p)[0]
    cov = uncertainty.fisher_covariance(layout, p, 0.001)
    median, std, ess = uncertainty.posterior_median(layout, domain, readings, p, cov, 0.001)
    bound = np.sqrt(np.einsum("iin->in", cov))
    inside = np.all(
        (p - 3 * bound > np.asarray(domain.min)[:, None]) & (p + 3 * bound < np.asarray(domain.max)[:, None]), axis=0
    )
    assert inside.sum() > 40
    assert np.all(np.abs(median - p)[:, inside] < 0.2 * bound[:, inside])
    np.testing.assert_allclose(std[:, inside], bound[:, inside], rtol=0.25)
    assert np.all((ess > uncertainty.MIN_EFFECTIVE_SAMPLES) & (ess <= uncertainty.POSTERIOR_SAMPLES))


def test_posterior_median_stays_in_the_domain():
    # Centred on a face, half the proposal falls outside: it gets no weight.
    layout, domain = LAYOUTS["paper"]
    p = np.array([[110.0, 60.0], [60.0, 10.0], [80.0, 80.0]])
    readings = physics.field_stacked(layout, p)[0]
    cov = uncertainty.fisher_covariance(layout, p, 0.05)
    median, _, ess = uncertainty.posterior_median(layout, domain, readings, p, cov, 0.05)
    assert domain.contains(median.T).all() and np.all(ess < uncertainty.POSTERIOR_SAMPLES / 2)


def test_sigma_with_a_floor_adds_in_quadrature_and_without_one_is_unchanged():
    e = np.array([[3.0, 1e-9], [-4.0, 2.0], [0.0, -1.0]])
    guarded = 0.05 * np.maximum(np.abs(e), uncertainty.RELATIVE_GUARD * np.linalg.norm(e, axis=0))
    np.testing.assert_allclose(uncertainty.sigma(e, 0.05, noise_floor=0.3), np.sqrt(guarded**2 + 0.09), rtol=1e-15)
    np.testing.assert_array_equal(uncertainty.sigma(e, 0.0, noise_floor=0.3), np.full_like(e, 0.3))  # a floor alone
    np.testing.assert_array_equal(uncertainty.sigma(e, 0.05, noise_floor=0.0), uncertainty.sigma(e, 0.05))


@pytest.mark.parametrize("name", LAYOUTS)
def test_covariance_with_a_floor_and_a_depth_is_the_inverse_information(name):
    layout, domain = LAYOUTS[name]
    p = points_in(domain, 60, 5)
    p = p[:, np.abs(p[2] - 50) > 5][:, :30]  # off the paper's midplane, where the information is singular
    e, jac = physics.field_stacked(layout, p, jacobian=True)
    floor = 0.1 * float(np.median(np.abs(e)))
    depth = np.where(np.arange(30) % 2 == 0, 1 / 0.05**2, 0.0)
    cov = uncertainty.covariance_from_jacobian(e, jac, 0.05, noise_floor=floor, depth_information=depth)
    for n in range(30):
        s2 = (0.05 * np.maximum(np.abs(e[:, n]), 1e-3 * np.linalg.norm(e[:, n]))) ** 2 + floor**2
        information = jac[:, :, n].T @ np.diag(1 / s2) @ jac[:, :, n] + np.diag([0.0, 0.0, depth[n]])
        information += np.eye(3) * np.trace(information) * uncertainty.INFORMATION_GUARD
        np.testing.assert_allclose(cov[:, :, n], np.linalg.inv(information), rtol=1e-6, atol=1e-12)
    assert np.all(np.sqrt(cov[2, 2, ::2]) <= 0.05)  # a depth bounds the z std by its own


def test_chi_square_and_posterior_count_the_depth():
    layout, domain = LAYOUTS["seabed-hub"]
    p = points_in(domain, 40, 6)
    readings = physics.field_stacked(layout, p)[0]
    depth = uncertainty.Depth(p[2] + 0.1, np.full(40, 0.05))
    np.testing.assert_allclose(uncertainty.chi_square(layout, p, readings, 0.01, depth=depth), 4.0, rtol=1e-9)
    cov = uncertainty.fisher_covariance(layout, p, 0.01, depth_information=depth.information)
    median, std, _ = uncertainty.posterior_median(layout, domain, readings, p, cov, 0.01, depth=depth)
    # The field says z, the depth z + 0.1: the posterior lies between, nearer the more precise.
    field_std = np.sqrt(uncertainty.fisher_covariance(layout, p, 0.01)[2, 2])
    expected = p[2] + 0.1 * field_std**2 / (field_std**2 + 0.05**2)
    inside = np.all((p > np.asarray(domain.min)[:, None] + 1) & (p < np.asarray(domain.max)[:, None] - 1), axis=0)
    assert np.all(np.abs(median[2] - expected)[inside] < 0.3 * np.sqrt(cov[2, 2, inside]))
