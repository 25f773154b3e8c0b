from efiln import layouts
from efiln.training.layout_report import analyse, report


def test_the_paper_layout_loses_the_azimuth_on_its_midplane():
    layout, domain, _ = layouts.load("paper")
    result = analyse(layout, domain, 0.05, points_per_axis=21)
    assert result["jacobian_sign_changes"]
    regions = result["regions"]
    assert regions["z_levels"] == [50.0] and set(regions["mostly_along"]) <= {"x", "y"}


def test_the_seabed_hub_has_no_unobservable_region_and_a_lower_p95():
    hub = analyse(*layouts.load("seabed-hub")[:2], 0.05, points_per_axis=21)
    paper = analyse(*layouts.load("paper")[:2], 0.05, points_per_axis=21)
    assert hub["regions"] == {} and not hub["jacobian_sign_changes"]
    assert hub["percentiles"][95] < paper["percentiles"][95]
    assert hub["max"] < 10


def test_report_writes_markdown_json_and_a_map(tmp_path):
    path = report("seabed-hub", 0.05, tmp_path, points_per_axis=11)
    text = path.read_text()
    assert "No unobservable region" in text and "0.5 m:" in text
    assert (tmp_path / "bound.png").stat().st_size > 10_000 and (tmp_path / "report.json").is_file()


def test_a_floor_marks_where_the_seawater_layout_stops_working(tmp_path):
    layout, domain, _ = layouts.load("paper-seawater")  # fields of 9 uV/m and more in its domain
    quiet = analyse(layout, domain, 0.01, points_per_axis=11, noise_floor=1e-6)
    loud = analyse(layout, domain, 0.01, points_per_axis=11, noise_floor=2e-5)
    assert quiet["below_floor_share"] == 0 < loud["below_floor_share"] < 1
    assert loud["percentiles"][50] > quiet["percentiles"][50] > analyse(layout, domain, 0.01, 11)["percentiles"][50]
    text = report("paper-seawater", 0.01, tmp_path, points_per_axis=11, noise_floor=2e-5).read_text()
    assert "Sensor noise floor 2e-05 V/m" in text and "below-noise-floor" in text
