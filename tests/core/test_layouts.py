import json

import numpy as np
import pytest

from efiln import layouts, physics
from efiln.layouts import LayoutError
from efiln.solver import Localizer
from tests.core.test_solver import Offset


@pytest.mark.parametrize("name", sorted(layouts.PRESETS))
def test_presets_are_valid_and_refine_exactly(name):
    layout, domain, warnings = layouts.load(name)
    assert warnings == []
    truth = domain.sample(2000, np.random.default_rng(0))
    fixes = Localizer(Offset(truth, 5.0), layout, domain).localize(physics.field(layout, truth), refine=True)
    err = np.linalg.norm(fixes.positions - truth, axis=1)
    assert np.percentile(err, 99.9) < 1e-6


def test_the_non_collinear_preset_breaks_the_paper_symmetry():
    layout, _, _ = layouts.load("seabed-hub")
    positions = layout.positions
    assert len(positions) >= 4
    assert np.linalg.matrix_rank(positions[1:] - positions[0]) >= 2  # not all on one line


def test_a_single_electrode_is_a_layout_too():
    layout = physics.Layout((physics.Electrode((60.0, 60.0, 0.0), 5.0),), "conductive", 4.0)
    domain = physics.Domain()
    assert layouts.check(layout, domain) == [
        "the currents sum to 5 A, not 0: a real array returns every ampere it drives "
        "(the model puts the missing return electrode at infinity)"
    ]
    truth = domain.sample(500, np.random.default_rng(2))
    fixes = Localizer(Offset(truth, 3.0), layout, domain).localize(physics.field(layout, truth))
    assert np.abs(fixes.positions - truth).max() < 1e-6


def write(tmp_path, text, suffix=".toml"):
    path = tmp_path / f"layout{suffix}"
    path.write_text(text)
    return path


GOOD = """
[medium]
kind = "conductive"
conductivity = 4.0

[domain]
min = [10, 10, 10]
max = [110, 110, 110]

[[electrodes]]
position = [60, 60, 0]
current = 20.0

[[electrodes]]
position = [-90, -45, 0]
current = -20.0
"""


def test_a_toml_file_and_its_json_twin_load_alike(tmp_path):
    layout, domain, warnings = layouts.load(write(tmp_path, GOOD))
    assert warnings == [] and layout.medium == "conductive" and layout.constant == 4.0
    assert [e.strength for e in layout.electrodes] == [20.0, -20.0]
    twin = write(tmp_path, json.dumps(layouts.to_file_dict(layout, domain)), ".json")
    assert layouts.load(twin)[:2] == (layout, domain)
    preset = layouts.load("seabed-hub")
    assert layouts.load(write(tmp_path, json.dumps(layouts.to_file_dict(*preset[:2])), ".json"))[:2] == preset[:2]


@pytest.mark.parametrize(
    "change, message",
    [
        (("position = [-90, -45, 0]", "position = [60, 60, 0]"), "at the same place"),
        (("position = [-90, -45, 0]", "position = [50, 50, 50]"), "inside the domain"),
        (("current = 20.0", "current = 0.0"), None),  # one zero electrode: a warning, not an error
        (("conductivity = 4.0", "permittivity = 4.0"), "needs 'conductivity'"),
        (("current = 20.0", "charge = 20.0"), "gives each electrode a 'current'"),
        (("max = [110, 110, 110]", "max = [110, 110]"), "domain.max"),
        (("[medium]", "[medium\n"), "not valid TOML"),
        (('kind = "conductive"', 'kind = "plasma"'), "medium.kind"),
        (("current = 20.0", 'current = 20.0\ncolour = "red"'), "colour"),
    ],
)
def test_bad_files_are_refused_with_what_is_wrong(tmp_path, change, message):
    path = write(tmp_path, GOOD.replace(*change, 1))
    if message is None:
        _, _, warnings = layouts.load(path)
        assert any("zero strength" in w for w in warnings) and any("sum to" in w for w in warnings)
        return
    with pytest.raises(LayoutError, match=message):
        layouts.load(path)


def test_all_zero_strengths_and_unknown_names_are_refused(tmp_path):
    with pytest.raises(LayoutError, match="no field"):
        layouts.load(
            write(tmp_path, GOOD.replace("current = 20.0", "current = 0.0").replace("current = -20.0", "current = 0.0"))
        )
    with pytest.raises(LayoutError, match="neither a layout preset"):
        layouts.load("no-such-layout")
