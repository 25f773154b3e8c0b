from pathlib import Path

import numpy as np
import pytest

from efiln import physics, solver
from efiln.bundle import load_bundle
from efiln.solver import Localizer, first_false

LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()


class Offset:
    """A stand-in network: the truth, pushed `by` metres off in a fixed direction."""

    def __init__(self, truth, by):
        self.truth, self.by = truth, by

    def predict(self, fields):
        return self.truth + self.by * np.array([0.6, -0.48, 0.64])


def fields_at(points):
    return physics.field(LAYOUT, np.asarray(points, dtype=float))


def test_recovers_points_noise_free_from_a_poor_start():
    truth = DOMAIN.sample(3000, np.random.default_rng(0))
    fixes = Localizer(Offset(truth, 5.0), LAYOUT, DOMAIN).localize(fields_at(truth), refine=True, noise=0.0)
    err = np.linalg.norm(fixes.positions - truth, axis=1)
    assert np.percentile(err, 99.9) < 1e-6 and err.max() < 1e-4
    assert np.all(fixes.residual < 1e-9) and fixes.in_domain.all()
    assert np.all(fixes.std == 0)  # no noise stated: the bound is zero


def test_hard_places_midplane_and_corners():
    corners = np.array([[10, 10, 10], [110, 110, 110], [10, 110, 10], [110, 10, 110], [10.0, 10.0, 100.0]])
    near_mid = np.array([[40, 30, 50 + 1e-3], [80, 20, 50 - 1e-2], [15, 100, 50.2]])
    truth = np.concatenate([corners, near_mid])
    fixes = Localizer(Offset(truth, 3.0), LAYOUT, DOMAIN).localize(fields_at(truth), refine=True, noise=0.0)
    np.testing.assert_allclose(fixes.positions, truth, atol=1e-6)


def test_midplane_is_flagged_and_std_shows_it():
    truth = np.array([[40.0, 30.0, 50.0], [40.0, 30.0, 80.0]])
    fixes = Localizer(Offset(truth, 0.0), LAYOUT, DOMAIN).localize(fields_at(truth), refine=False, noise=0.05)
    assert "azimuth-unobservable" in fixes.flags[0] and fixes.flags[1] == ()
    assert fixes.std[0, 0] > 100 and fixes.std[0, 1] > 100  # x, y unknown separately
    assert fixes.std[0, 2] < 1  # z still fixed
    assert fixes.std[1].max() < 10


def test_std_matches_the_empirical_spread():
    rng = np.random.default_rng(3)
    point = np.array([[60.0, 40.0, 80.0]])
    clean = fields_at(point)
    readings = np.repeat(clean, 600, axis=0)
    readings = physics.add_noise(readings, 0.05, rng)
    truth = np.repeat(point, 600, axis=0)
    fixes = Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN).localize(readings, refine=True, noise=0.05)
    empirical = fixes.positions.std(axis=0)
    reported = np.sqrt(np.mean(fixes.std**2, axis=0))
    np.testing.assert_allclose(reported, empirical, rtol=0.2)
    assert 0.9 <= np.mean(np.abs(fixes.positions - truth) <= 2 * fixes.std) <= 1.0


def test_outside_domain_comes_back_out_of_domain():
    # (Each reading of the paper's layout has a mirror twin at (-x, -y, 100 - z);
    # these points sit far from theirs.)
    truth = np.array([[150.0, 60.0, 60.0], [60.0, 60.0, 140.0], [60.0, 5.0, 70.0]])
    fixes = Localizer(Offset(np.full_like(truth, 60.0), 0.0), LAYOUT, DOMAIN).localize(fields_at(truth), noise=0.0)
    assert not fixes.in_domain.any()
    assert all("out-of-domain" in f for f in fixes.flags)
    np.testing.assert_allclose(fixes.positions, truth, atol=1e-6)  # the true point, not a clamped one


def test_degenerate_inputs_are_rejected_not_crashed():
    loc = Localizer(Offset(np.zeros((1, 3)), 0.0), LAYOUT, DOMAIN)
    with pytest.raises(ValueError, match="zero field"):
        loc.localize(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        loc.localize(np.array([[np.nan, 1.0, 2.0]]))
    with pytest.raises(ValueError, match="N x 3"):
        loc.localize(np.ones((2, 2)))
    with pytest.raises(ValueError, match="noise"):
        loc.localize(np.ones((1, 3)), noise=-0.1)


def test_answers_that_misfit_the_reading_are_flagged():
    # Unrefined, a network answer 5 m off does not reproduce the reading.
    truth = np.array([[60.0, 60.0, 60.0]])
    fixes = Localizer(Offset(truth, 5.0), LAYOUT, DOMAIN).localize(fields_at(truth), refine=False, noise=0.0)
    assert fixes.residual[0] > 0.01 and "inconsistent-reading" in fixes.flags[0]


def test_strong_axial_reading_is_found_below_the_layout():
    # 1e9 V/m straight up exists: on the axis, 3 m below the -1 C charge.
    fixes = Localizer(Offset(np.full((1, 3), 60.0), 0.0), LAYOUT, DOMAIN).localize(np.array([[0.0, 0.0, 1e9]]))
    assert fixes.flags[0] == ("out-of-domain",) and fixes.residual[0] < 1e-12
    np.testing.assert_allclose(fixes.positions[0, :2], 0, atol=1e-9)
    assert -4 < fixes.positions[0, 2] < -2


def test_localizer_from_a_real_bundle(tiny_bundle):
    truth = DOMAIN.sample(500, np.random.default_rng(5))
    fixes = Localizer.from_bundle(load_bundle(tiny_bundle)).localize(fields_at(truth), refine=True, noise=0.0)
    assert np.percentile(np.linalg.norm(fixes.positions - truth, axis=1), 99) < 1e-6


def test_the_entry_points_stay_importable_from_the_solver():
    # The service, training and benches import these from efiln.solver.
    from efiln import kernels, uncertainty

    names = ("Localizer", "Fixes", "ReadingsError", "check_readings", "relative_miss", "FLAG_NAMES", "FLAG_SETS")
    names += ("valid", "INVALIDATING_FLAGS", "POSTERIOR_PATHS", "DEFAULT_Z_STD", "DEFAULT_VALID_MAX_STD")
    for name in names:
        assert hasattr(solver, name), name
    for name in ("diagonal", "cholesky", "inverse3", "BELOW_FLOOR_MULTIPLE", "Weights", "levenberg_marquardt"):
        assert hasattr(kernels, name), name
    assert solver.fisher_covariance is uncertainty.fisher_covariance
    assert solver.FLAG_NAMES is kernels.FLAG_NAMES
    assert solver.CHI2_GATE is uncertainty.CHI2_GATE


def test_every_flag_combination_is_one_shared_tuple():
    assert len(solver.FLAG_SETS) == 1 << len(solver.FLAG_NAMES)
    assert solver.FLAG_SETS[0] == () and solver.FLAG_SETS[-1] == solver.FLAG_NAMES
    assert solver.FLAG_SETS[0b01010] == ("azimuth-unobservable", "out-of-domain")


def test_the_validity_rule():
    from efiln.solver import valid

    std = np.array([[1.0, 1.0, 0.5], [1.0, 9.0, 0.5], [0.1, 0.1, np.nan], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    flags = [(), ("azimuth-unobservable",), (), ("not-converged",), ("late",)]
    in_domain = np.array([True, True, True, True, False])
    assert valid(in_domain, flags, std, 5.0).tolist() == [True, False, False, False, False]
    assert valid(in_domain, flags, std, 10.0).tolist() == [True, True, False, False, False]
    assert valid(np.ones(1, bool), [("late",)], [[1.0, 1.0, 1.0]]).tolist() == [True]


# --- Depth aiding, the noise floor and validity ---------------------------------


def noisy_case(count, seed, noise=0.05, floor=0.0, layout=LAYOUT):
    rng = np.random.default_rng(seed)
    truth = DOMAIN.sample(count, rng)
    readings = physics.add_noise(physics.field(layout, truth), noise, rng, floor)
    return rng, truth, readings


def test_fixes_carry_the_validity_rule_and_rows_keep_it():
    rng, truth, readings = noisy_case(300, 11)
    loc = Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN, valid_max_std=2.0)
    fixes = loc.localize(readings, noise=0.05)
    np.testing.assert_array_equal(fixes.valid, solver.valid(fixes.in_domain, fixes.flags, fixes.std, 2.0))
    assert 0 < fixes.valid.mean() < 1  # the 2 m bound bites somewhere
    assert fixes.rows(5, 9).valid.tolist() == fixes.valid[5:9].tolist()


def test_depth_aided_noise_free_is_exact_even_with_a_noisy_depth():
    rng = np.random.default_rng(12)
    truth = DOMAIN.sample(2000, rng)
    loc = Localizer(Offset(truth, 5.0), LAYOUT, DOMAIN)
    for z in (truth[:, 2], truth[:, 2] + 0.05 * rng.standard_normal(2000)):
        fixes = loc.localize(fields_at(truth), noise=0.0, z=z)
        err = np.linalg.norm(fixes.positions - truth, axis=1)
        assert np.percentile(err, 99.9) < 1e-6 and np.all(fixes.std == 0)
        assert not any("inconsistent-reading" in f for f in fixes.flags)


def test_a_depth_of_nan_is_no_depth():
    rng, truth, readings = noisy_case(200, 13, noise=0.0)
    loc = Localizer(Offset(truth, 3.0), LAYOUT, DOMAIN)
    z = truth[:, 2].copy()
    z[::2] = np.nan
    plain = loc.localize(readings)
    mixed = loc.localize(readings, z=z)
    np.testing.assert_array_equal(mixed.positions[::2], plain.positions[::2])
    np.testing.assert_allclose(mixed.positions[1::2], truth[1::2], atol=1e-6)


def test_depth_aided_answers_beat_those_without_and_keep_their_coverage():
    rng, truth, readings = noisy_case(1500, 14)
    z = truth[:, 2] + 0.05 * rng.standard_normal(len(truth))
    loc = Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN)
    aided = loc.localize(readings, noise=0.05, z=z)
    alone = loc.localize(readings, noise=0.05)
    mae_aided = np.abs(aided.positions - truth).mean(axis=0)
    mae_alone = np.abs(alone.positions - truth).mean(axis=0)
    assert np.all(mae_aided < mae_alone) and mae_aided[2] < 0.06  # z at about the depth's own error
    assert np.all(np.mean(np.abs(aided.positions - truth) <= 2 * aided.std, axis=0) >= 0.9)
    # About the depth's 0.05 m (less near a face, where the domain cuts the posterior off).
    assert np.all(aided.std[:, 2] < 0.08) and 0.04 < np.median(aided.std[:, 2]) < 0.07


def test_depth_does_not_fix_the_azimuth_and_an_inconsistent_depth_is_flagged():
    truth = np.array([[40.0, 30.0, 50.0], [40.0, 30.0, 80.0]])
    loc = Localizer(Offset(truth, 0.0), LAYOUT, DOMAIN)
    fixes = loc.localize(fields_at(truth), refine=False, noise=0.05, z=truth[:, 2])
    assert "azimuth-unobservable" in fixes.flags[0] and fixes.flags[1] == ()
    assert fixes.std[0, 0] > 100 and fixes.std[0, 2] < 0.05
    wrong = loc.localize(fields_at(truth), noise=0.0, z=truth[:, 2] + 3.0, z_std=0.05)
    assert all("inconsistent-reading" in f for f in wrong.flags) and not wrong.valid.any()


def test_bad_depths_are_refused():
    loc = Localizer(Offset(np.zeros((2, 3)), 0.0), LAYOUT, DOMAIN)
    readings = fields_at([[40.0, 30.0, 60.0], [50, 50, 70]])
    with pytest.raises(solver.ReadingsError, match="one value per reading"):
        loc.localize(readings, z=np.zeros(3))
    with pytest.raises(solver.ReadingsError, match="not finite"):
        loc.localize(readings, z=np.array([np.inf, 1.0]))
    with pytest.raises(solver.ReadingsError, match="z_std"):
        loc.localize(readings, z=np.zeros(2), z_std=0.0)
    with pytest.raises(ValueError, match="noise_floor"):
        loc.localize(readings, noise_floor=-1.0)


def test_a_floor_alone_still_has_an_uncertainty():
    rng, truth, readings = noisy_case(500, 15, noise=0.0, floor=2e4)  # the paper's fields are 4e5-4e6 V/m
    loc = Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN)
    fixes = loc.localize(readings, noise=0.0, noise_floor=2e4)
    assert np.all(fixes.std > 0)
    assert 0.9 <= np.mean(np.abs(fixes.positions - truth) <= 2 * fixes.std)
    np.testing.assert_array_equal(loc.localize(readings, noise_floor=0.0).std, 0.0)


def test_readings_below_the_floor_are_flagged_and_invalid():
    from efiln.kernels import BELOW_FLOOR_MULTIPLE

    rng, truth, readings = noisy_case(400, 16, noise=0.05)
    magnitude = np.linalg.norm(readings, axis=1)
    floor = float(np.median(magnitude)) / BELOW_FLOOR_MULTIPLE
    fixes = Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN).localize(readings, noise=0.05, noise_floor=floor)
    below = np.array(["below-noise-floor" in f for f in fixes.flags])
    np.testing.assert_array_equal(below, magnitude < BELOW_FLOOR_MULTIPLE * floor)
    assert 0.3 < below.mean() < 0.7 and not fixes.valid[below].any()
    assert "below-noise-floor" in solver.INVALIDATING_FLAGS and solver.FLAG_NAMES[-1] == "below-noise-floor"


def test_the_floor_widens_the_inconsistency_allowance():
    # A network answer 0.5 m off misfits the reading by a few percent: inconsistent with 0.1 % noise,
    # consistent once the floor is as large as the misfit.
    truth = np.array([[60.0, 60.0, 70.0]])
    loc = Localizer(Offset(truth, 0.5), LAYOUT, DOMAIN)
    m = fields_at(truth)
    tight = loc.localize(m, refine=False, noise=0.001)
    loose = loc.localize(m, refine=False, noise=0.001, noise_floor=float(np.linalg.norm(m)) * tight.residual[0])
    assert "inconsistent-reading" in tight.flags[0] and "inconsistent-reading" not in loose.flags[0]


# --- The amortized head and the path each answer takes ---------------------------


class Lookup:
    """A stand-in network for any subset of known readings: each one's truth, pushed `by` metres off."""

    def __init__(self, truth, readings, by):
        self.rows = {row.tobytes(): t for row, t in zip(np.asarray(readings, dtype=float), truth, strict=True)}
        self.by = by

    def predict(self, fields):
        truth = np.array([self.rows[row.tobytes()] for row in np.asarray(fields, dtype=float)]).reshape(-1, 3)
        return truth + self.by * np.array([0.6, -0.48, 0.64])


class Head:
    """A stand-in amortized head: the truth, pushed `by` metres off on the rows in `broken`."""

    noise_levels = (0.04, 0.11)

    def __init__(self, truth, by=0.0, broken=None):
        self.truth, self.by = truth, by
        self.broken = np.zeros(len(truth), bool) if broken is None else broken
        self.calls = 0

    def covers(self, noise, noise_floor=0.0, depth=False):
        return self.noise_levels[0] <= noise <= self.noise_levels[1] and noise_floor == 0 and not depth

    def predict(self, fields, noise):
        self.calls += 1
        return self.truth + self.by * self.broken[:, None] * np.array([0.6, -0.48, 0.64])


def test_the_gate_sends_a_broken_heads_rows_to_the_sampler():
    rng, truth, readings = noisy_case(600, 21)
    broken = rng.random(len(truth)) < 0.3
    head = Head(truth, by=25.0, broken=broken)
    loc = Localizer(Lookup(truth, readings, 1.0), LAYOUT, DOMAIN, amortized=head)
    fixes = loc.localize(readings, noise=0.05)
    sampled = loc.localize(readings, noise=0.05, amortized=False)
    paths = np.array(fixes.posterior)
    assert head.calls == 1 and set(sampled.posterior) <= {"sampled", "root"}
    # The broken rows fail the gate (all but where the clipped answer still explains the reading:
    # a corner, within a few std) and are answered exactly as the sampling path answers them.
    caught = broken & (paths != "amortized")
    assert caught.sum() >= 0.98 * broken.sum() and set(paths[caught]) <= {"sampled", "root"}
    np.testing.assert_array_equal(fixes.positions[caught], sampled.positions[caught])
    np.testing.assert_array_equal(fixes.std[caught], sampled.std[caught])
    assert [fixes.flags[i] for i in np.flatnonzero(caught)] == [sampled.flags[i] for i in np.flatnonzero(caught)]
    assert [fixes.posterior[i] for i in np.flatnonzero(caught)] == [
        sampled.posterior[i] for i in np.flatnonzero(caught)
    ]
    # A head answering the truth explains its reading: kept (chi-square beyond the gate 1 time in 1000).
    kept = (paths == "amortized") & ~broken
    assert kept[~broken].mean() > 0.98
    np.testing.assert_array_equal(fixes.positions[kept], truth[kept])
    # Its std is the Cramer-Rao std at the answer, and valid follows the one rule.
    cov = solver.fisher_covariance(LAYOUT, truth[kept].T, 0.05)
    np.testing.assert_allclose(fixes.std[kept], np.sqrt(np.einsum("iin->ni", cov)), rtol=1e-9)
    np.testing.assert_array_equal(fixes.valid, solver.valid(fixes.in_domain, fixes.flags, fixes.std))
    assert fixes.rows(3, 9).posterior == fixes.posterior[3:9]


def test_the_head_answers_only_inside_what_it_covers():
    rng, truth, readings = noisy_case(50, 22)
    head = Head(truth)
    loc = Localizer(Lookup(truth, readings, 1.0), LAYOUT, DOMAIN, amortized=head)
    assert set(loc.localize(readings, noise=0.05).posterior) == {"amortized"}
    z = truth[:, 2]
    for kwargs in (
        {"noise": 0.02},
        {"noise": 0.2},
        {"noise": 0.05, "noise_floor": 1e3},
        {"noise": 0.05, "z": z},
        {"noise": 0.05, "amortized": False},
    ):
        assert set(loc.localize(readings, **kwargs).posterior) <= {"sampled", "root"}, kwargs
    assert head.calls == 1
    assert set(loc.localize(readings, noise=0.0).posterior) == {"root"}
    assert set(loc.localize(readings, refine=False, noise=0.05).posterior) == {"network"}
    assert head.calls == 1
    assert Localizer(Offset(truth, 1.0), LAYOUT, DOMAIN).amortized is None


def test_a_reading_from_outside_the_domain_keeps_its_root_despite_the_head():
    outside = np.array([[140.0, 60.0, 70.0], [60.0, 60.0, 150.0]])
    inside = np.clip(outside, 10, 110)  # a head answers in the domain, where its prior lives
    loc = Localizer(Lookup(outside, fields_at(outside), 1.0), LAYOUT, DOMAIN, amortized=Head(inside))
    fixes = loc.localize(fields_at(outside), noise=0.05)
    assert fixes.posterior == ["root", "root"] and not fixes.in_domain.any()
    assert all("out-of-domain" in f for f in fixes.flags)
    np.testing.assert_allclose(fixes.positions, outside, atol=1e-6)


def test_the_committed_heads_answers_are_the_samplers_within_the_bounds_tolerance():
    """models/efiln/3's head against the sampler on the same fresh readings: per-axis MAE within 3 %
    of it (the issue asks 5 % of the bound, which the sampler meets), row by row close to it in units
    of std, coverage kept, nearly every row on the fast path, never worse than the network."""
    from pathlib import Path

    bundle = load_bundle(Path(__file__).resolve().parents[2] / "models" / "efiln" / "3")
    assert bundle.amortized is not None and bundle.amortized.covers(0.05) and bundle.amortized.covers(0.10)
    loc = Localizer.from_bundle(bundle)
    for noise, seed in ((0.05, 31), (0.10, 32)):
        rng, truth, readings = noisy_case(3000, seed, noise=noise)
        fast = loc.localize(readings, noise=noise)
        slow = loc.localize(readings, noise=noise, amortized=False)
        assert np.mean(np.array(fast.posterior) == "amortized") > 0.99
        mae_fast, mae_slow = (np.abs(f.positions - truth).mean(axis=0) for f in (fast, slow))
        assert np.all(mae_fast <= 1.03 * mae_slow), (noise, mae_fast / mae_slow)
        # The level is an input that matters: told the other end of its range, the head does worse.
        told = np.clip(bundle.amortized.predict(readings, 0.04 if noise > 0.07 else 0.11), 10, 110)
        assert mae_fast.sum() < np.abs(told - truth).mean(axis=0).sum()
        assert np.all(np.median(np.abs(fast.positions - slow.positions) / slow.std, axis=0) < 0.25)
        assert np.all(np.mean(np.abs(fast.positions - truth) <= 2 * fast.std, axis=0) >= 0.9)
        network = np.abs(bundle.predictor.predict(readings) - truth).mean(axis=0)
        assert np.all(mae_fast <= network)


def test_the_amortized_answer_does_not_depend_on_its_batch():
    """A reading gets the same answer alone or among others (tracks refiltered from any batching rely on it)."""
    localizer = Localizer.from_bundle(load_bundle(Path(__file__).resolve().parents[2] / "models" / "efiln" / "3"))
    truth = physics.Domain().sample(300, np.random.default_rng(8))
    fields = physics.add_noise(physics.field(physics.paper_layout(), truth), 0.05, np.random.default_rng(9))
    whole = localizer.localize(fields, noise=0.05)
    assert (np.array(whole.posterior) == "amortized").mean() > 0.9
    parts = np.concatenate([localizer.localize(fields[i : i + 7], noise=0.05).positions for i in range(0, 300, 7)])
    np.testing.assert_allclose(parts, whole.positions, rtol=0, atol=1e-9)


def test_first_false_is_the_first_false_index_or_none():
    assert first_false(np.ones(4, dtype=bool)) is None
    assert first_false(np.zeros(0, dtype=bool)) is None
    assert first_false(np.array([True, False, True, False])) == 1
    assert first_false(np.array([False])) == 0
    assert first_false(np.array([[True, True, True], [True, False, True]])) == 4  # flat: row 4 // 3 = 1
