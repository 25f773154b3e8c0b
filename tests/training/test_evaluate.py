import json
import shutil

import numpy as np

from efiln import physics
from efiln.solver import Localizer
from efiln.training.bayes import bayes_bound
from efiln.training.evaluate import evaluate


def test_evaluate_writes_report_and_metrics(tiny_bundle, tmp_path):
    path = tmp_path / "efiln" / "1"
    shutil.copytree(tiny_bundle, path)
    evaluate(path, points=400, tail_points=1000, bayes_points=3)
    metrics = json.loads((path / "manifest.json").read_text())["metrics"]["evaluation"]
    assert set(metrics["by_noise"]) == {"0", "0.05", "0.1"}
    assert metrics["noise_free_tail"]["error_3d"]["p99.9"] < 1e-6  # refined, even from a poor network
    assert metrics["by_noise"]["0.05"]["refined"]["calibration"]["within_2sigma"] > 0.8
    assert set(metrics["bayes"]) == {"0.05", "0.1"}
    report = (path / "report.md").read_text()
    assert "Bayes bound" in report and "Test noise 10%" in report
    assert (path / "trajectories.png").read_bytes()[:4] == b"\x89PNG"


def test_grid_posterior_median_agrees_with_the_solvers_sampled_one():
    # Two independent computations of the same estimator: the evaluation's
    # grid sum and the Localizer's importance sampling, at 5 % noise.
    layout, domain = physics.paper_layout(), physics.Domain()
    rng = np.random.default_rng(0)
    truth = domain.sample(6, rng)
    readings = physics.add_noise(physics.field(layout, truth), 0.05, rng)
    grid = bayes_bound(layout, domain, truth, readings, 0.05)["median_estimates"]

    class NearTruth:
        def predict(self, fields):
            return truth + 0.5

    fixes = Localizer(NearTruth(), layout, domain).localize(readings, refine=True, noise=0.05)
    assert np.all(np.abs(grid - fixes.positions) <= 0.25 * fixes.std)


def test_the_depth_aided_bound_is_tighter_and_matches_the_solver():
    layout, domain = physics.paper_layout(), physics.Domain()
    rng = np.random.default_rng(1)
    truth = domain.sample(40, rng)
    truth = truth[np.abs(truth[:, 2] - 50) > 10][:6]  # off the midplane, where the azimuth is lost
    readings = physics.add_noise(physics.field(layout, truth), 0.05, rng, 1e4)
    z = truth[:, 2] + 0.05 * rng.standard_normal(6)
    aided = bayes_bound(layout, domain, truth, readings, 0.05, 1e4, z=z, z_std=0.05)["median_estimates"]
    alone = bayes_bound(layout, domain, truth, readings, 0.05, 1e4)["median_estimates"]
    assert np.abs(aided[:, 2] - truth[:, 2]).max() < 0.2 < np.abs(alone[:, 2] - truth[:, 2]).max()

    class NearTruth:
        def predict(self, fields):
            return truth + 0.5

    fixes = Localizer(NearTruth(), layout, domain).localize(readings, noise=0.05, noise_floor=1e4, z=z, z_std=0.05)
    assert np.all(np.abs(aided - fixes.positions) <= 0.25 * fixes.std)


def test_evaluate_with_a_floor_reports_depth_aided_results(tiny_bundle, tmp_path):
    path = tmp_path / "efiln" / "1"
    shutil.copytree(tiny_bundle, path)
    evaluate(path, points=300, tail_points=500, bayes_points=3, noise_floor=1e4)
    metrics = json.loads((path / "manifest.json").read_text())["metrics"]["evaluation"]
    assert metrics["noise_floor"] == 1e4 and set(metrics["depth_aided"]) == {"0.05", "0.1"}
    aided = metrics["depth_aided"]["0.05"]
    assert aided["refined with depth"]["mae"][2] < aided["refined without depth"]["mae"][2]
    report = (path / "report.md").read_text()
    assert "Depth-aided" in report and "noise floor, 10000 V/m" in report
