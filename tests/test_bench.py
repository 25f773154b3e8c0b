"""bench/ as a suite: one entry that lists the benches, and one way to run another checkout's code."""

import argparse
import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench import BENCHES, checkout

ROOT = Path(__file__).resolve().parents[1]


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("args", [(), ("--help",)])
def test_the_entry_lists_every_bench_with_its_question(args):
    listed = bench(*args)
    assert listed.returncode == 0, listed.stderr
    lines = {line.split()[0]: line for line in listed.stdout.splitlines() if line.startswith("  ")}
    assert list(lines) == list(BENCHES)
    assert all(len(line.split()) > 3 for line in lines.values())  # a name and its one-line description


def test_an_unknown_bench_is_refused_with_the_list():
    refused = bench("no_such_bench")
    assert refused.returncode == 2
    assert "no bench 'no_such_bench'" in refused.stderr and "solver" in refused.stderr


def test_every_module_is_a_listed_bench_or_a_helper():
    """A module a newcomer finds in bench/ is run by `python -m bench NAME`, with a main(argv)."""
    helpers = {"__init__", "__main__", "checkout", "loadgen", "timing"}
    modules = {path.stem for path in (ROOT / "bench").glob("*.py")}
    assert modules - helpers == set(BENCHES)
    for name in BENCHES:
        tree = ast.parse((ROOT / "bench" / f"{name}.py").read_text())
        assert "main" in {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}, name


def test_no_bench_patches_the_path_or_imports_the_service():
    for path in (ROOT / "bench").glob("*.py"):
        text = path.read_text()
        assert "sys.path" not in text, path.name
        assert "from efiln.service" not in text and "import efiln.service" not in text, path.name


def test_a_folder_that_is_not_a_checkout_is_refused(tmp_path):
    (tmp_path / "efiln").mkdir()
    (tmp_path / "efiln" / "__init__.py").write_text("")  # a core alone: the service would be the installed one
    with pytest.raises(checkout.NotACheckout, match="not a checkout"):
        checkout.Checkout(tmp_path)
    with pytest.raises(argparse.ArgumentTypeError, match="not a checkout"):
        checkout.parse(str(tmp_path))
    refused = bench("reference", "check", str(tmp_path / "ref.npz"), "--checkout", str(tmp_path))
    assert refused.returncode == 2 and "is not a checkout of this project" in refused.stderr


def fake_checkout(folder: Path) -> Path:
    for package in ("efiln", "service", "training"):
        (folder / package).mkdir(parents=True)
        (folder / package / "__init__.py").write_text("")
    (folder / "pyproject.toml").write_text('[project]\nname = "efiln"\n')
    return folder


def test_a_checkout_runs_its_own_service_and_training(tmp_path):
    """PYTHONPATH=<checkout> alone gives the installed efiln.service (the editable install maps it); the
    overlay gives the checkout's, and the child's check tells the two apart."""
    root = fake_checkout(tmp_path / "other")
    check = [sys.executable, "-c", "from bench.checkout import confirm; confirm()"]
    plain = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{ROOT}", checkout.CHECKOUT_ENV: str(root)}
    wrong = subprocess.run(check, env=plain, cwd=root, capture_output=True, text=True)
    assert wrong.returncode != 0 and "efiln.service resolves to" in wrong.stderr
    other = checkout.Checkout(root)
    other.confirm()  # raises CalledProcessError where the overlay's packages are not the checkout's
    overlay = other.prepare()
    assert (overlay / "efiln" / "service").resolve() == root / "service"
    assert (overlay / "bench").resolve() == ROOT / "bench"


def test_the_attitude_bench_runs_in_process(tmp_path):
    """`bench attitude` on a handful of readings: the bound, the solver's rows, the bound's cache, the speeds."""
    cache = tmp_path / "bound.npz"
    args = ("attitude", "--points", "2", "--sanity-points", "0", "--batch", "50", "--bound-cache", str(cache))
    first = bench(*args)
    assert first.returncode == 0, first.stderr
    assert "Bayes bound MAE" in first.stdout and "attitude std stated MAE" in first.stdout and cache.is_file()
    again = bench(*args)
    assert again.returncode == 0, again.stderr
    bound = [line for line in first.stdout.splitlines() if "Bayes bound MAE" in line]
    assert bound == [line for line in again.stdout.splitlines() if "Bayes bound MAE" in line]
    assert "refined, attitude stated" in again.stdout


def test_ingest_in_turn_gives_each_servers_rate_over_the_first_round_by_round():
    from bench.tracking import in_turn_summary

    lines = in_turn_summary({"a": [100.0, 200.0, 150.0], "b": [110.0, 180.0, 300.0]})
    assert "median 150 readings/s" in lines[0] and "1.000 / 1.000 / 1.000: median 1.000" in lines[0]
    assert "median 180 readings/s" in lines[1] and "1.100 / 0.900 / 2.000: median 1.100" in lines[1]
