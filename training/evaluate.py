"""`efiln evaluate BUNDLE`: accuracy on fresh points, trajectories, a report.

Fresh points are drawn uniformly at random, so they fall off any training
grid. Figures, network alone and refined side by side: per-axis MAE and RMSE
(m) and percentiles of the 3-D error at 0 %, 5 % and 10 % relative noise (the
paper's Table III), the calibration of the reported std, the Bayes bound on
the same readings, the noise-free refined tail on 100,000 points, and
spiral / circle / random-point trajectories plotted real against predicted
(the paper's Fig. 4). With `noise_floor` (V/m) every noisy reading also
carries the sensor's absolute floor, sigma_i^2 = (level |E_i|)^2 + floor^2,
and the solver and the bound are told so. A depth-aided section gives the
solver each reading's true z plus depth noise of z_std, against the
depth-aided Bayes bound on the same readings. A bundle with an amortized
posterior head gets both posterior paths side by side at each noise level:
the head (with the chi-square gate's fallback to the sampler, what the
service answers) and the sampler alone, each against the Bayes bound on the
same readings, with its 1- and 2-sigma coverage, the share of rows that took
each path, and readings/s on the evaluation's batch beside the network's.
With `attitude_std` (degrees, roll / pitch / yaw), a body-frame section:
readings as a vehicle's sensor sees them at 5 % noise, the site heading
`site_heading`, a stated attitude with that error, localized with its std
stated and with it ignored, against the Bayes bound that integrates the
attitude error (training/body_frame.py, training/bayes.py), with 2-sigma
coverage and readings/s. Results are merged into the manifest and written as
report.md with PNGs beside the bundle.

The figures are training/metrics.py's, the rendering training/report.py's;
this module runs the sections in order, from one seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from efiln.bundle import load_bundle, update_metrics
from efiln.solver import Localizer
from efiln.training import metrics as m
from efiln.training.body_frame import DEFAULT_HEADING_DEG, body_frame, parse_std
from efiln.training.report import plot_trajectories, write_report


def evaluate(
    path: Path | str,
    points: int = 20000,
    seed: int = 12345,
    tail_points: int = 100_000,
    bayes_points: int = 1000,
    noise_floor: float = 0.0,
    attitude_std=None,
    site_heading: float = DEFAULT_HEADING_DEG,
) -> dict:
    """Evaluate a bundle, write report.md and PNGs beside it, update its manifest.

    noise_floor: the sensor's absolute noise floor in V/m, added to every noisy reading and stated to the solver.
    attitude_std: 'roll,pitch,yaw' degrees (or one number, or three numbers): adds the body-frame section, its
    readings at `site_heading` degrees; None: no such section.
    """
    path = Path(path)
    bundle = load_bundle(path)
    localizer = Localizer.from_bundle(bundle)
    rng = np.random.default_rng(seed)
    network = bundle.predictor.predict
    table, batches = m.by_noise(localizer, network, points, noise_floor, rng)
    tail = m.noise_free_tail(localizer, tail_points, rng)
    bayes, by_path = m.bayes_comparison(bundle, localizer, bayes_points, noise_floor, batches, rng)
    depth = {
        f"{noise:g}": m.depth_aided(localizer, bayes_points, noise, noise_floor, rng) for noise in m.NOISE_LEVELS[1:]
    }
    out_of_domain = m.out_of_domain(localizer, rng)
    flown = m.flights(bundle, network, 0.0, rng)
    paths = {label: m.error_metrics(truth, predicted) for label, (truth, predicted) in flown.items()}
    plot_trajectories(flown, paths, 0.0, path / "trajectories.png")
    body = None
    if attitude_std is not None:  # drawn last, so the other sections' figures are those of the same seed without it
        std = parse_std(attitude_std)
        body = body_frame(localizer, bayes_points, m.NOISE_LEVELS[1], std, site_heading, rng, batch=points)
    metrics = {
        "evaluation": {
            "seed": seed,
            "points": points,
            "noise_floor": noise_floor,
            "by_noise": table,
            "noise_free_tail": tail,
            "bayes": bayes,
            **({"posterior_paths": by_path} if by_path else {}),
            "depth_aided": depth,
            "out_of_domain": out_of_domain,
            "trajectories": paths,
            **({"body_frame": body} if body else {}),
        }
    }
    update_metrics(path, metrics)
    write_report(bundle, metrics["evaluation"], path / "report.md")
    return metrics
