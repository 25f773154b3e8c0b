"""`efiln simulate` against a real running service: the vehicle's readings go in, the errors of what the
service answered come out."""

import subprocess
import sys

import numpy as np
import pytest

from efiln.clients.simulator import simulate
from tests.service.conftest import running_service


def test_a_fast_flight_posts_every_reading_and_scores_the_answers(models_dir, tmp_path):
    with running_service(models_dir, tmp_path) as (url, _):
        lines: list[str] = []
        flight = {"trajectory": "circle", "speed": 40.0, "rate": 2.0, "noise": 0.01, "batch": 4, "fast": True}
        summary = simulate(url, "auv-sim", **flight, log=lines.append)
        assert summary["readings"] > 4  # several batches
        for name in ("raw_mae", "filtered_mae"):
            assert len(summary[name]) == 3 and np.all(np.isfinite(summary[name])), summary
        assert lines[0].startswith("auv-sim: flying circle") and f"posted {summary['readings']} readings" in lines[-1]
        # the command line reaches the same program with the same options
        done = subprocess.run(
            [sys.executable, "-m", "efiln.cli", "simulate", "--url", url, "--target", "auv-cli", "--fast"]
            + ["--trajectory", "circle", "--speed", "40", "--rate", "2", "--batch", "4", "--noise", "0.01"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        assert f"auv-cli: posted {summary['readings']} readings" in done.stdout


def test_an_unknown_trajectory_is_refused_before_anything_is_posted():
    with pytest.raises(ValueError, match="unknown trajectory"):
        simulate("http://127.0.0.1:9", "auv", "figure-eight")
