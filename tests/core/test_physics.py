import numpy as np
import pytest

from efiln import layouts, physics
from efiln.physics import EPSILON_0, Domain, Electrode, Layout

K = 1 / (4 * np.pi * EPSILON_0)


def one_charge(q=1.0, at=(0.0, 0.0, 0.0)):
    return Layout((Electrode(at, q),))


def test_single_charge_by_hand():
    # 1 C at the origin, point 2 m along x: E = k / 4 along +x.
    e = physics.field(one_charge(), np.array([[2.0, 0.0, 0.0]]))
    np.testing.assert_allclose(e, [[K / 4, 0, 0]], rtol=1e-15)
    # (3, 4, 0) m from a -2 C charge at (1, 1, 1): r = (2, 3, -1), |r| = sqrt(14).
    e = physics.field(one_charge(-2.0, (1, 1, 1)), np.array([[3.0, 4.0, 0.0]]))
    r = np.array([2.0, 3.0, -1.0])
    np.testing.assert_allclose(e[0], -2 * K * r / 14**1.5, rtol=1e-14)


def test_superposition():
    a, b = Electrode((0, 0, 100), 1.0), Electrode((5, -3, 20), -0.5)
    points = np.random.default_rng(0).uniform(10, 110, (50, 3))
    both = physics.field(Layout((a, b)), points)
    np.testing.assert_allclose(both, physics.field(Layout((a,)), points) + physics.field(Layout((b,)), points))


def test_conductive_medium_uses_current_over_conductivity():
    # I / (4 pi sigma r^2): 1 A in 4 S/m at 1 m.
    layout = Layout((Electrode((0, 0, 0), 1.0),), medium="conductive", constant=4.0)
    e = physics.field(layout, np.array([[0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(e, [[0, 1 / (16 * np.pi), 0]], rtol=1e-15)


def test_paper_layout_symmetries():
    layout = physics.paper_layout()
    p = np.array([[30.0, 40.0, 70.0]])
    e = physics.field(layout, p)[0]
    # Rotating the point about the z axis rotates the field with it.
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(physics.field(layout, p @ rot.T)[0], rot @ e, rtol=1e-12)
    # Mirror through z = 50 swaps the charges' roles: E_xy flips, E_z stays.
    mirrored = physics.field(layout, np.array([[30.0, 40.0, 30.0]]))[0]
    np.testing.assert_allclose(mirrored, [-e[0], -e[1], e[2]], rtol=1e-12)
    # On the midplane the field is purely vertical, pointing to the - charge.
    mid = physics.field(layout, np.array([[30.0, 40.0, 50.0]]))[0]
    assert abs(mid[0]) < 1e-9 * abs(mid[2]) and abs(mid[1]) < 1e-9 * abs(mid[2]) and mid[2] < 0


@pytest.mark.parametrize(
    "layout",
    [
        Layout((Electrode((0, 0, 100), 1.0), Electrode((0, 0, 0), -1.0), Electrode((50, -20, 5), 0.3))),
        layouts.load("paper-seawater")[0],
        layouts.load("seabed-hub")[0],
    ],
    ids=["three charges", "paper-seawater", "seabed-hub"],
)
def test_jacobian_matches_finite_differences(layout):
    points = np.random.default_rng(1).uniform(10, 110, (40, 3))
    _, jac = physics.field_and_jacobian(layout, points)
    h = 1e-4
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        fd = (physics.field(layout, points + step) - physics.field(layout, points - step)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, j], fd, rtol=1e-6, atol=1e-12 * np.abs(fd).max())
    # E is a gradient field, so its Jacobian is symmetric.
    np.testing.assert_allclose(jac, np.swapaxes(jac, 1, 2), rtol=0, atol=1e-14 * np.abs(jac).max())


def test_layout_dict_round_trip_matches_spec_shape():
    d = physics.paper_layout().to_dict()
    assert d == {
        "medium": {"kind": "electrostatic", "permittivity": 8.854e-12},
        "electrodes": [{"position": [0.0, 0.0, 100.0], "charge": 1.0}, {"position": [0.0, 0.0, 0.0], "charge": -1.0}],
    }
    assert Layout.from_dict(d) == physics.paper_layout()
    with pytest.raises(ValueError, match="unknown medium"):
        Layout.from_dict({"medium": {"kind": "plasma"}, "electrodes": []})


def test_grid_and_noise():
    grid = Domain().grid(0.5)
    assert grid.shape == (201**3, 3)
    assert grid.min() == 10 and grid.max() == 110
    rng = np.random.default_rng(0)
    fields = physics.field(physics.paper_layout(), Domain().sample(20000, rng))
    noisy = physics.add_noise(fields, 0.05, rng)
    rel = (noisy - fields) / np.abs(fields)
    assert abs(rel.std() - 0.05) < 0.002
    np.testing.assert_array_equal(physics.add_noise(fields, 0.0, rng), fields)


def test_stacked_field_keeps_any_shape_of_points():
    """field_stacked takes coordinates first, (3,) or (3, ...), and answers in the same shape."""
    layout = physics.paper_layout()
    points = np.random.default_rng(2).uniform(10, 110, (4, 5, 3))
    e, jac = physics.field_stacked(layout, np.moveaxis(points, -1, 0), jacobian=True)
    assert e.shape == (3, 4, 5) and jac.shape == (3, 3, 4, 5)
    flat_e, flat_jac = physics.field_and_jacobian(layout, points.reshape(-1, 3))
    np.testing.assert_array_equal(np.moveaxis(e, 0, -1).reshape(-1, 3), flat_e)
    np.testing.assert_array_equal(np.moveaxis(jac, (0, 1), (-2, -1)).reshape(-1, 3, 3), flat_jac)
    one, none = physics.field_stacked(layout, points[0, 0])
    assert one.shape == (3,) and none is None
    np.testing.assert_array_equal(one, flat_e[0])
