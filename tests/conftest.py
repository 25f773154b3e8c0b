import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# The suite's processes keep bytecode caches even where the shell says not to (PYTHONDONTWRITEBYTECODE): the
# xdist workers and every server and CLI the tests start would otherwise compile each module from source,
# and pytest rewrite its plugins' asserts anew, in every process. Read here, in the controller, before the
# workers start (they and the tests' subprocesses inherit this environment).
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: its controller, just before the workers start
def pytest_xdist_setupnodes(config, specs):
    """The compiled loops' disk cache filled once, before the workers start (efiln.service.warm, its parts
    side by side): otherwise each worker, and each server the tests start before the cache is full,
    compiles every loop itself. Where the cache is already full, this loads it. With no cache
    (EFILN_JIT_CACHE=0) it does nothing; if it fails, the tests compile as they go, and it says why."""
    from efiln import jit

    if jit.CACHE_DIR is None:
        return
    env = {**os.environ, "EFILN_MODELS_DIR": str(ROOT / "models")}
    command = [sys.executable, "-m", "efiln.service.warm"]
    try:
        run = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, check=False)
    except subprocess.TimeoutExpired:
        print("efiln warm: no answer within 600 s; the tests compile as they go", file=sys.stderr)
        return
    if run.returncode != 0:
        print(
            f"efiln warm failed ({run.returncode}); the tests compile as they go:\n{run.stderr[-2000:]}",
            file=sys.stderr,
        )


def pytest_collection_finish(session):
    """One torch thread in the test process (each xdist worker's). The tests' networks are a few hundred
    weights: torch's second thread only adds hand-offs, and beside the other worker it fights that worker
    for a core (tests/training on two workers: 31 s and 56 s of CPU on torch's two threads each, 22 s and
    40 s of CPU on one)."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_config():
    """A training run small enough for a unit test (seconds on a CPU)."""
    from efiln.training.config import load_config

    def make(out, **overrides):
        values = dict(
            out=str(out),
            sampling="random",
            points=3000,
            input_transform="logdir",
            width=16,
            hidden_layers=1,
            adam_steps=300,
            adam_lr=3e-3,
            batch_size=512,
            lbfgs_iters=20,
            lbfgs_lr=1.0,
            lbfgs_points=1000,
            eval_points=500,
            seed=7,
        )
        values.update(overrides)
        return load_config("paper", values)

    return make


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory, tiny_config):
    from efiln.training.train import train

    return train(tiny_config(tmp_path_factory.mktemp("models")), progress=False)
