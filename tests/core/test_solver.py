import numpy as np
import pytest

from efiln import physics, solver
from efiln.bundle import load_bundle
from efiln.solver import Localizer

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

    for name in ("Localizer", "Fixes", "ReadingsError", "check_readings", "relative_miss", "FLAG_NAMES"):
        assert hasattr(solver, name), name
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
