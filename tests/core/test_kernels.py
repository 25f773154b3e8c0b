"""The compiled kernels against their plain references, and the 3x3 algebra against numpy."""

import numpy as np
import pytest

from efiln import kernels, layouts, physics

LAYOUTS = {"paper_layout()": (physics.paper_layout(), physics.Domain())} | {
    name: make() for name, make in layouts.PRESETS.items()
}
BATCHES = (1, 7, 400)


def relative_gap(a, b):
    """max |a - b| per column of (3, N) positions, relative to 1 + |a|."""
    return np.max(np.abs(a - b), axis=0) / (1.0 + np.max(np.abs(a), axis=0))


def relative_miss(e, m):
    return np.linalg.norm(e - m, axis=0) / np.linalg.norm(m, axis=0)


def box(domain):
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    return lo, hi, float(np.max(hi - lo))


def readings_and_starts(layout, domain, count, seed, spread):
    """Readings from points in the domain, and starts `spread` (share of the span) off them."""
    rng = np.random.default_rng(seed)
    lo, hi, span = box(domain)
    truth = rng.uniform(lo, hi, (count, 3)).T
    start = truth + spread * span * rng.standard_normal(truth.shape)
    return truth, physics.field_stacked(layout, truth)[0], start


# --- 3x3 algebra ---------------------------------------------------------------


def random_spd(count, seed):
    a = np.random.default_rng(seed).normal(size=(count, 3, 3))
    return a @ a.transpose(0, 2, 1) + np.eye(3)


def test_batched_inverse_matches_numpy():
    spd = random_spd(50, 0)
    np.testing.assert_allclose(
        kernels.inverse3(np.moveaxis(spd, 0, -1)), np.moveaxis(np.linalg.inv(spd), 0, -1), rtol=1e-10
    )


def test_inverse_of_a_singular_matrix_is_not_finite():
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [3.0, 6.0, 9.0]])
    assert not np.isfinite(kernels.inverse3(singular[:, :, None])).all()


def test_batched_cholesky_matches_numpy():
    spd = random_spd(50, 1)
    factors = kernels.cholesky(np.moveaxis(spd, 0, -1))
    lower = np.linalg.cholesky(spd)
    for i in range(3):
        for j in range(3):
            expected = lower[:, i, j]
            if j <= i:
                np.testing.assert_allclose(factors[i, j], expected, rtol=1e-12, atol=1e-14)
            else:
                assert (i, j) not in factors and np.all(expected == 0)


def test_diagonal():
    spd = random_spd(5, 2)
    np.testing.assert_array_equal(kernels.diagonal(np.moveaxis(spd, 0, -1)), np.diagonal(spd, axis1=1, axis2=2).T)


def test_compiled_symmetric_solve_matches_lapack():
    rng = np.random.default_rng(3)
    for a in random_spd(200, 4) - 2.0 * np.eye(3):  # indefinite ones too
        v = rng.normal(size=3)
        np.testing.assert_allclose(
            kernels.solve_symmetric(a, v), kernels.solve_symmetric_reference(a, v), rtol=1e-9, atol=1e-12
        )


def test_compiled_symmetric_solve_of_a_singular_matrix_is_not_finite():
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [3.0, 6.0, 9.0]])
    v = np.array([1.0, -1.0, 2.0])
    with np.errstate(all="ignore"):
        assert not np.isfinite(kernels.solve_symmetric(singular, v)).any()
    assert not np.isfinite(kernels.solve_symmetric_reference(singular, v)).any()


# --- Levenberg-Marquardt and Newton --------------------------------------------


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("count", BATCHES)
@pytest.mark.parametrize("spread", [0.02, 0.3])
def test_levenberg_marquardt_matches_its_reference(name, count, spread):
    layout, domain = LAYOUTS[name]
    truth, m, start = readings_and_starts(layout, domain, count, seed=count, spread=spread)
    step = 0.1 * box(domain)[2]
    p, converged, e, jac = kernels.levenberg_marquardt(layout, m, start, step)
    ref_p, ref_converged, ref_e, ref_jac = kernels.levenberg_marquardt_reference(layout, m, start, step)
    np.testing.assert_array_equal(converged, ref_converged)
    gap = relative_gap(p, ref_p)
    assert gap[converged].max(initial=0) < 1e-9
    # A row stuck in a local minimum crawls under heavy damping, where rounding
    # steers it: the two end near each other with the same misfit.
    assert gap.max() < 1e-5
    np.testing.assert_allclose(relative_miss(e, m), relative_miss(ref_e, m), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(e[:, converged], ref_e[:, converged], rtol=1e-9)
    jac_scale = np.abs(ref_jac[:, :, converged]).max(initial=0)
    np.testing.assert_allclose(jac[:, :, converged], ref_jac[:, :, converged], rtol=1e-7, atol=1e-9 * jac_scale)
    # The answer really is the point: the compiled field and Jacobian are the ones at p.
    e_at_p, jac_at_p = physics.field_stacked(layout, p, jacobian=True)
    np.testing.assert_array_equal(e, e_at_p)
    np.testing.assert_array_equal(jac, jac_at_p)
    if spread < 0.1:  # started near the truth, every row finds it
        assert converged.all() and relative_gap(truth, p).max() < 1e-9


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("count", BATCHES)
@pytest.mark.parametrize("spread", [0.02, 0.3])
def test_newton_best_matches_its_reference(name, count, spread):
    layout, domain = LAYOUTS[name]
    truth, m, start = readings_and_starts(layout, domain, count, seed=100 + count, spread=spread)
    step = 0.1 * box(domain)[2]
    best = kernels.newton_best(layout, m, start, step)
    assert relative_gap(best, kernels.newton_best_reference(layout, m, start, step)).max() < 1e-8
    if spread < 0.1:
        assert relative_gap(truth, best).max() < 1e-9


def degenerate_starts(count, rng):
    """Starts where the step is singular or the misfit not finite, on the paper's layout."""
    return {
        "on the midplane (azimuth unobservable)": np.vstack([rng.uniform(10, 110, (2, count)), np.full(count, 50.0)]),
        "on the axis": np.vstack([np.zeros((2, count)), rng.uniform(10, 90, count)]),
        "on an electrode": np.tile(np.array([[0.0], [0.0], [100.0]]), count),
        "not finite": np.full((3, count), np.nan),
        "far field": rng.uniform(-1e4, 1e4, (3, count)),
    }


@pytest.mark.parametrize("count", [1, 40])
def test_degenerate_starts_go_the_same_way(count):
    layout, rng = physics.paper_layout(), np.random.default_rng(7)
    m = physics.field_stacked(layout, rng.uniform(10, 110, (3, count)))[0]
    for label, start in degenerate_starts(count, rng).items():
        p, converged, _, _ = kernels.levenberg_marquardt(layout, m, start, 10.0)
        ref_p, ref_converged, _, _ = kernels.levenberg_marquardt_reference(layout, m, start, 10.0)
        np.testing.assert_array_equal(converged, ref_converged, err_msg=label)
        np.testing.assert_array_equal(np.isfinite(p), np.isfinite(ref_p), err_msg=label)
        finite = np.isfinite(p).all(axis=0)
        assert relative_gap(p[:, finite], ref_p[:, finite]).max(initial=0) < 1e-8, label
        best = kernels.newton_best(layout, m, start, 10.0)
        ref_best = kernels.newton_best_reference(layout, m, start, 10.0)
        np.testing.assert_array_equal(np.isfinite(best), np.isfinite(ref_best), err_msg=label)
        finite = np.isfinite(best).all(axis=0)
        assert relative_gap(best[:, finite], ref_best[:, finite]).max(initial=0) < 1e-8, label
    start = degenerate_starts(count, rng)
    assert not kernels.levenberg_marquardt(layout, m, start["on an electrode"], 10.0)[1].any()
    assert np.isnan(kernels.levenberg_marquardt(layout, m, start["not finite"], 10.0)[0]).all()


def test_roots_on_the_midplane_agree_where_they_are_observable():
    # On z = 50 the paper's pair does not fix the azimuth: the two codes may part
    # along it by rounding, but both fit the reading and agree on z and the radius.
    layout, rng = physics.paper_layout(), np.random.default_rng(8)
    truth = np.vstack([rng.uniform(10, 110, (2, 60)), np.full(60, 50.0)])
    m = physics.field_stacked(layout, truth)[0]
    start = truth + rng.normal(0, 3, truth.shape)
    for solve in (kernels.levenberg_marquardt, kernels.levenberg_marquardt_reference):
        p, converged, e, _ = solve(layout, m, start, 10.0)
        assert converged.all()
        assert relative_miss(e, m).max() < 1e-12
        np.testing.assert_allclose(p[2], truth[2], rtol=1e-9)
        np.testing.assert_allclose(np.hypot(p[0], p[1]), np.hypot(truth[0], truth[1]), rtol=1e-9)


def test_empty_batches():
    layout = physics.paper_layout()
    empty = np.empty((3, 0))
    for solve in (kernels.levenberg_marquardt, kernels.levenberg_marquardt_reference):
        p, converged, e, jac = solve(layout, empty, empty, 10.0)
        assert p.shape == e.shape == (3, 0) and jac.shape == (3, 3, 0) and converged.shape == (0,)
    assert kernels.newton_best(layout, empty, empty, 10.0).shape == (3, 0)
    assert kernels.newton_best_reference(layout, empty, empty, 10.0).shape == (3, 0)


# --- Flags ---------------------------------------------------------------------


def random_flag_inputs(count, span, rng):
    """Rows of every kind: on the axis, unobservable along the azimuth or elsewhere, NaN, misfitting."""
    p = rng.uniform(10, 110, (3, count))
    p[:2, ::7] = 0.0  # on the axis
    axes = rng.normal(size=(count, 3, 3))
    cov = axes @ axes.transpose(0, 2, 1) * 10.0 ** rng.uniform(-4, 6, (count, 1, 1))
    azimuth = np.stack([-p[1], p[0], np.zeros(count)], axis=1) / np.maximum(np.hypot(p[0], p[1]), 1e-300)[:, None]
    along = rng.random(count) < 0.3
    cov[along] += (30 * span) ** 2 * azimuth[along, :, None] * azimuth[along, None, :]
    # Rows whose share of variance along the azimuth, and whose total, sit near the thresholds.
    edge = (rng.random(count) < 0.3) & (np.hypot(p[0], p[1]) > 0)
    share = rng.uniform(0.7, 0.9, count)[edge, None, None]
    across = np.cross(azimuth[edge], rng.normal(size=(edge.sum(), 3)))
    across /= np.linalg.norm(across, axis=1)[:, None]
    total = (kernels.UNOBSERVABLE_STD_PER_NOISE * span * rng.uniform(0.8, 1.2, edge.sum())) ** 2
    cov[edge] = total[:, None, None] * (
        share * azimuth[edge, :, None] * azimuth[edge, None, :] + (1 - share) * across[:, :, None] * across[:, None, :]
    )
    cov[rng.random(count) < 0.05] = np.nan
    cov[rng.random(count) < 0.05] = np.inf
    residual = 10.0 ** rng.uniform(-14, 0, count)
    residual[rng.random(count) < 0.05] = np.inf
    residual[rng.random(count) < 0.05] = np.nan
    return p, np.moveaxis(cov, 0, -1), rng.random(count) < 0.8, residual, rng.random(count) < 0.8


@pytest.mark.parametrize("count", BATCHES)
@pytest.mark.parametrize("noise", [0.0, 0.05])
@pytest.mark.parametrize("floor_and_depth", [False, True])
def test_flag_codes_match_their_reference(count, noise, floor_and_depth):
    rng = np.random.default_rng(count)
    span = 100.0
    inputs = random_flag_inputs(count, span, rng)
    extra = {}
    if floor_and_depth:  # floor / |m| around 1 / BELOW_FLOOR_MULTIPLE, depth misses around the multiple
        extra = {"floor_share": 10.0 ** rng.uniform(-8, 0, count), "depth_miss": rng.uniform(0, 8, count)}
    codes = kernels.flag_codes(*inputs, noise, span, **extra)
    np.testing.assert_array_equal(codes, kernels.flag_codes_reference(*inputs, noise, span, **extra))
    below = codes >> kernels.FLAG_NAMES.index("below-noise-floor") & 1
    if count >= 100:  # the inputs reach every flag
        bits = range(len(kernels.FLAG_NAMES) - (0 if floor_and_depth else 1))
        assert all(np.any(codes >> bit & 1) for bit in bits)
    if floor_and_depth:
        np.testing.assert_array_equal(below, extra["floor_share"] * kernels.BELOW_FLOOR_MULTIPLE > 1)
        inconsistent = codes >> kernels.FLAG_NAMES.index("inconsistent-reading") & 1
        assert inconsistent[extra["depth_miss"] > kernels.RESIDUAL_NOISE_MULTIPLE].all()
    else:
        assert not below.any()
        # With no floor and no depth the codes are those of the plain allowance.
        plain = kernels.flag_codes(*inputs, noise, span, np.zeros(count), np.zeros(count))
        np.testing.assert_array_equal(codes, plain)


@pytest.mark.parametrize("name", LAYOUTS)
def test_flag_codes_match_their_reference_on_real_covariances(name):
    from efiln.uncertainty import fisher_covariance

    layout, domain = LAYOUTS[name]
    lo, hi, span = box(domain)
    rng = np.random.default_rng(9)
    p = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (300, 3)).T
    p[2, :100] = 50.0  # the paper's midplane, where its pair loses the azimuth
    cov = fisher_covariance(layout, p, 0.0)
    in_domain = domain.contains(p.T)
    converged = rng.random(300) < 0.9
    residual = 10.0 ** rng.uniform(-12, -4, 300)
    codes = kernels.flag_codes(p, cov, converged, residual, in_domain, 0.05, span)
    np.testing.assert_array_equal(
        codes, kernels.flag_codes_reference(p, cov, converged, residual, in_domain, 0.05, span)
    )
    azimuth = codes >> kernels.FLAG_NAMES.index("azimuth-unobservable") & 1
    if name == "seabed-hub":  # no direction is unobservable in its domain
        assert not codes[in_domain].any() or not (codes[in_domain] & 0b110).any()
    else:
        assert azimuth[:100].all() and not azimuth[100:].any()


# --- With a measured depth: the same loops, a fourth residual ---------------------


def depth_inputs(layout, domain, count, seed, noise):
    """Readings at `noise`, Weights (the noise model's, a depth of std 0.05 m) and starts a share of the span off."""
    from efiln.uncertainty import sigma

    truth, m, start = readings_and_starts(layout, domain, count, seed=seed, spread=0.05)
    rng = np.random.default_rng(seed + 1)
    m = m * (1 + noise * rng.standard_normal(m.shape))
    weights = 1.0 / sigma(m, max(noise, 1e-9))
    depth = truth[2] + 0.05 * rng.standard_normal(count)
    return truth, m, kernels.Weights(weights, depth, np.full(count, 1 / 0.05)), start


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("count", BATCHES)
@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_depth_aided_kernels_match_their_references(name, count, noise):
    layout, domain = LAYOUTS[name]
    truth, m, weights, start = depth_inputs(layout, domain, count, 200 + count, noise)
    step = 0.1 * box(domain)[2]
    p, converged, e, jac = kernels.levenberg_marquardt(layout, m, start, step, weights)
    ref_p, ref_converged, ref_e, _ = kernels.levenberg_marquardt_reference(layout, m, start, step, weights)
    assert np.mean(converged == ref_converged) > 0.99
    both = converged & ref_converged
    assert relative_gap(p[:, both], ref_p[:, both]).max(initial=0) < 1e-8
    e_at_p, jac_at_p = physics.field_stacked(layout, p, jacobian=True)
    np.testing.assert_array_equal(e, e_at_p)
    np.testing.assert_array_equal(jac, jac_at_p)
    np.testing.assert_allclose(weights.cost(e, p, m)[both], weights.cost(ref_e, ref_p, m)[both], rtol=1e-6)
    best = kernels.newton_best(layout, m, start, step, weights)
    ref_best = kernels.newton_best_reference(layout, m, start, step, weights)
    cost = weights.cost(physics.field_stacked(layout, best)[0], best, m)
    ref_cost = weights.cost(physics.field_stacked(layout, ref_best)[0], ref_best, m)
    np.testing.assert_allclose(cost, ref_cost, rtol=1e-6, atol=1e-9)
    if noise == 0:
        # Noise-free, the field outweighs the depth: the answer is the true point, not the noisy depth.
        assert converged.mean() > 0.99 and relative_gap(truth[:, converged], p[:, converged]).max() < 1e-9


def test_depth_aided_least_squares_is_the_minimum_of_its_cost():
    # At the answer the gradient J^T r of the four weighted residuals vanishes.
    layout, domain = LAYOUTS["paper_layout()"]
    truth, m, weights, start = depth_inputs(layout, domain, 50, 5, 0.05)
    w, depth, wd = weights.field, weights.depth, weights.depth_weight
    p, converged, e, jac = kernels.levenberg_marquardt(layout, m, start, 10.0, weights)
    assert converged.all()
    for n in range(50):
        jw = np.vstack([jac[:, :, n] * w[:, n, None], [0.0, 0.0, wd[n]]])
        r = np.append((e[:, n] - m[:, n]) * w[:, n], (p[2, n] - depth[n]) * wd[n])
        assert np.linalg.norm(jw.T @ r) < 1e-6 * np.linalg.norm(jw, 2) * max(np.linalg.norm(r), 1.0)


@pytest.mark.parametrize("spread", [0.02, 0.3])
def test_a_row_without_a_depth_is_stepped_as_a_plain_one(spread):
    # One loop serves both: relative weights with no depth row (weight 0, any
    # measured z, NaN included) give the plain answers bit for bit.
    layout, domain = LAYOUTS["paper_layout()"]
    _, m, start = readings_and_starts(layout, domain, 400, seed=11, spread=spread)
    relative = np.broadcast_to(1.0 / np.linalg.norm(m, axis=0), m.shape)
    depth = np.where(np.arange(400) % 2 == 0, np.nan, 50.0)
    weights = kernels.Weights(np.ascontiguousarray(relative), depth, np.zeros(400))
    plain = kernels.levenberg_marquardt(layout, m, start, 10.0)
    for got, expected in zip(kernels.levenberg_marquardt(layout, m, start, 10.0, weights), plain, strict=True):
        np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(
        kernels.newton_best(layout, m, start, 10.0, weights), kernels.newton_best(layout, m, start, 10.0)
    )
    assert not np.array_equal(plain[0], start)  # the rows did move
    # A row with a depth weight beside them takes the depth's fourth residual.
    aided = kernels.Weights(weights.field, np.full(400, 50.0), np.where(np.arange(400) < 200, 0.0, 20.0))
    p, _, e, _ = kernels.levenberg_marquardt(layout, m, start, 10.0, aided)
    np.testing.assert_array_equal(p[:, :200], plain[0][:, :200])
    assert not np.array_equal(p[:, 200:], plain[0][:, 200:])
    cost = aided.cost(e, p, m)
    np.testing.assert_allclose(cost[:200], (relative_miss(e, m) ** 2)[:200], rtol=1e-12, atol=1e-300)


def test_the_compiled_posterior_is_the_readable_one():
    """efiln.kernels.posterior (body-frame readings' fast path) against uncertainty's numpy sampler."""
    from efiln import physics, uncertainty
    from efiln.attitude import Attitude
    from efiln.kernels import inverse3
    from efiln.kernels.posterior import posterior_rows

    layout, domain = physics.paper_layout(), physics.Domain()
    rng = np.random.default_rng(12)
    truth = domain.sample(300, rng)
    att = np.column_stack([rng.uniform(-15, 15, 300), rng.uniform(-15, 15, 300), rng.uniform(-180, 180, 300)])
    body = Attitude.from_degrees(att, [0.5, 0.5, 3.0], heading_deg=30.0)
    sensor = np.einsum("nji,nj->ni", body.rotation(), physics.field(layout, truth)) * (
        1 + 0.05 * rng.standard_normal((300, 3))
    )
    precision = inverse3(np.moveaxis(body.noise_covariance(sensor, 0.05), 0, -1))
    m = body.to_layout(sensor).T
    cov = uncertainty.fisher_covariance(layout, truth.T, 0.05) * 4
    depth = uncertainty.Depth(truth[:, 2] + 0.05 * rng.standard_normal(300), np.full(300, 0.05))
    for rows_depth in (None, depth):
        cand, w = uncertainty.posterior_samples(
            layout, domain, m, truth.T, cov, 0.05, depth=rows_depth, precision=precision
        )
        median, std, ess = uncertainty.posterior_summary(cand, w)
        z = uncertainty.standard_samples(uncertainty.POSTERIOR_SAMPLES)
        fast = posterior_rows(
            layout, domain, m, truth.T, cov, precision, z, uncertainty.PROPOSAL_SCALE,
            None if rows_depth is None else (rows_depth.z, rows_depth.std),
        )  # fmt: skip
        ok = np.isfinite(ess)
        assert ok.mean() > 0.95
        assert np.allclose(fast[0][:, ok], median[:, ok], atol=1e-9)
        assert np.allclose(fast[1][:, ok], std[:, ok], atol=1e-9)
        assert np.allclose(fast[2][ok], ess[ok], rtol=1e-9)
        best = cand[:, np.arange(300), np.argmax(w, axis=1)]
        assert np.allclose(fast[3][:, ok], best[:, ok], atol=1e-12)
