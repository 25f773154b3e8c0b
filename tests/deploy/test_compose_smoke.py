"""The compose deployment built and run for real (deploy/smoke.py), on request.

    EFILN_SMOKE=1 pytest -s tests/deploy

Skipped unless EFILN_SMOKE=1: it builds images and publishes port 8000 for
several minutes, which a plain `pytest` on a machine that happens to have
podman should not do. CI runs deploy/smoke.py itself after the tests
(.ci/run), where deploy/podman-setup.sh can install podman.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    os.environ.get("EFILN_SMOKE") != "1",
    reason="the compose smoke test builds images and binds :8000; EFILN_SMOKE=1 runs it (needs root and podman)",
)


def test_the_compose_deployment_passes_the_smoke_test():
    # asked for explicitly: a missing podman is a failure, not a skip
    assert shutil.which("podman"), "podman not found: deploy/podman-setup.sh installs it"
    done = subprocess.run([sys.executable, str(ROOT / "deploy/smoke.py")], cwd=ROOT, timeout=3600)
    assert done.returncode == 0, "deploy/smoke.py failed (its output above)"
