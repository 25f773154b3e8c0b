"""Property tests (hypothesis): random layouts and points, forward then inverse.

Derandomized, so CI sees the same examples every run; explore further with
`pytest tests/core/test_properties.py --hypothesis-seed=N` after removing
`derandomize` (runs with random seeds passed here before it was set)."""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from efiln import physics
from efiln.solver import Localizer

DOMAIN = physics.Domain()  # 10..110 m on each axis
coordinate = st.floats(-60.0, 180.0)
strength = st.one_of(st.floats(-20.0, -1.0), st.floats(1.0, 20.0))


@st.composite
def layouts(draw):
    electrodes = []
    for _ in range(draw(st.integers(1, 5))):
        position = (draw(coordinate), draw(coordinate), draw(coordinate))
        assume(not DOMAIN.contains(np.array(position), tolerance=10.0))  # at least 10 m outside
        electrodes.append(physics.Electrode(position, draw(strength)))
    positions = np.array([e.position for e in electrodes])
    for i in range(len(positions)):
        for j in range(i):
            assume(np.linalg.norm(positions[i] - positions[j]) > 1.0)
    medium, constant = draw(st.sampled_from([("electrostatic", physics.EPSILON_0), ("conductive", 4.0)]))
    return physics.Layout(tuple(electrodes), medium, constant)


points = st.tuples(*[st.floats(lo, hi) for lo, hi in zip(DOMAIN.min, DOMAIN.max, strict=False)])
offsets = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))


class Near:
    """A stand-in network that answers a fixed offset from the truth."""

    def __init__(self, truth, offset):
        self.guess = np.asarray(truth, dtype=float) + np.asarray(offset)

    def predict(self, fields):
        return np.broadcast_to(self.guess, (len(fields), 3)).copy()


@settings(max_examples=150, deadline=None, derandomize=True)
@given(layout=layouts(), truth=points, offset=offsets)
def test_forward_then_inverse_gives_the_point_back_or_its_exact_twin(layout, truth, offset):
    truth = np.array([truth])
    reading, jac = physics.field_and_jacobian(layout, truth)
    # Where the layout observes the point: the Jacobian is not near singular
    # (harmonic fields have singular surfaces; on them no reading can tell).
    assume(np.linalg.cond(jac[0]) < 1e6)
    fix = Localizer(Near(truth[0], offset), layout, DOMAIN).localize(reading, refine=True)
    assert fix.residual[0] < 1e-9 and "not-converged" not in fix.flags[0]
    found = fix.positions[0]
    if np.linalg.norm(found - truth[0]) > 1e-6:
        # Hypothesis found layouts whose field is not one-to-one (two points read
        # exactly alike, like the paper pair's mirror twin): the answer must be
        # such a twin, and say honestly whether it lies in the domain. (A twin
        # just outside is kept, by design: a noisy reading near a face may
        # rightly root there; the in-domain truth is then not what is answered.)
        twin = physics.field(layout, found[None])[0]
        assert np.linalg.norm(twin - reading[0]) <= 1e-9 * np.linalg.norm(reading[0])
        assert fix.in_domain[0] == DOMAIN.contains(found, tolerance=1e-9)
        assert fix.in_domain[0] or "out-of-domain" in fix.flags[0]


@settings(max_examples=100, deadline=None, derandomize=True)
@given(layout=layouts(), truth=points)
def test_forward_matches_superposed_coulomb(layout, truth):
    p = np.array(truth)
    terms = []
    for e in layout.electrodes:
        d = p - np.array(e.position)
        terms.append(e.strength * d / (4 * np.pi * layout.constant * np.linalg.norm(d) ** 3))
    expected = np.sum(terms, axis=0)
    # Components can cancel between electrodes: compare to the size of the terms, not of the sum.
    scale = np.sum(np.linalg.norm(terms, axis=1))
    np.testing.assert_allclose(physics.field(layout, p[None])[0], expected, rtol=0, atol=1e-13 * scale)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(position=st.tuples(coordinate, coordinate, coordinate), source=strength, truth=points, offset=offsets)
def test_one_electrode_always_gives_the_point_back(position, source, truth, offset):
    # A single source is one-to-one (direction and distance): no twin can exist.
    assume(not DOMAIN.contains(np.array(position), tolerance=10.0))
    layout = physics.Layout((physics.Electrode(position, source),), "conductive", 4.0)
    truth = np.array([truth])
    fix = Localizer(Near(truth[0], offset), layout, DOMAIN).localize(physics.field(layout, truth), refine=True)
    assert np.linalg.norm(fix.positions[0] - truth[0]) < 1e-6
