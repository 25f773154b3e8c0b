"""Schemathesis against the service's own OpenAPI document: every operation.

The schemathesis CLI generates requests (valid and invalid by the schema)
for every operation and sends them to a real uvicorn server; every answer
must not be a 5xx, must use a documented status code and content type, and
must match the documented schema. Bounded by EFILN_FUZZ_EXAMPLES examples per
operation (default 30). Every check holds everywhere but one: a schema-valid
request to an operation that takes readings or positions may meet a refusal of
the physics (docs/http-api.md).

The first test's run and the last test's run differ in their checks only: with
--generation-deterministic both send the same requests in the same order (3,503
of them, compared request by request in their HAR reports), so the last test's
run, which has every check but one, holds the first test's four checks too. It
runs once, for both (`every_check`); where it fails, the first test runs its own.
The two positive-mode tests share one run likewise (`positive`): its four checks
are chosen in schemathesis-positive.toml, the positive-data one left off the
physics there, and where it fails, each test runs its own.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.conftest import running_service

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("fuzz")

EXAMPLES = os.environ.get("EFILN_FUZZ_EXAMPLES", "30")
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"
CONFIG = Path(__file__).with_name("schemathesis.toml")
POSITIVE_CHECKS = Path(__file__).with_name("schemathesis-positive.toml")  # the shared positive run's checks
PHYSICS = "(localize|forward|fixes|infer)$"  # the operations that take readings or positions
EVERY_CHECK = ["--checks", "all", "--exclude-checks", "positive_data_acceptance"]


def schemathesis(models, tmp_path, *options: str, config: Path = CONFIG) -> subprocess.CompletedProcess:
    """The schemathesis CLI against a real server on its own copy of the models
    (the fuzzer pins defaults with the admin key); its cache lands in tmp_path."""
    cli = shutil.which("schemathesis") or str(Path(sys.executable).parent / "schemathesis")
    env = {"EFILN_ADMIN_KEYS": "fuzz-admin", "EFILN_MAX_ROWS": "2000"}
    with running_service(models, tmp_path, **env) as (url, _):
        command = [
            cli,
            "--config-file",
            str(config),
            "run",
            f"{url}/openapi.json",
            *options,
            "--max-examples",
            EXAMPLES,
        ]
        command += ["--request-timeout", "60", "--header", "X-API-Key: fuzz-admin", "--generation-deterministic"]
        return subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=tmp_path)


@pytest.fixture(scope="module")
def every_check(models_dir, tmp_path_factory) -> subprocess.CompletedProcess:
    """The run of every check but the positive-data one, in both modes, on every operation (the last
    test's), once for the module, on a copy of the models of its own."""
    root = tmp_path_factory.mktemp("fuzz-every-check")
    shutil.copytree(models_dir, root / "models")
    return schemathesis(root / "models", root, *EVERY_CHECK, "--report-dir", str(root / "report"))


@pytest.fixture(scope="module")
def positive(models_dir, tmp_path_factory) -> subprocess.CompletedProcess:
    """The positive-mode run of the two tests that send schema-valid requests only, once for the module:
    the not-a-server-error, status code and content type checks on every operation, and the positive-data
    check on every operation but the physics (schemathesis-positive.toml)."""
    checks = POSITIVE_CHECKS.read_text()
    assert f'"{PHYSICS}"' in checks, "the config leaves the physics operations as PHYSICS names"
    root = tmp_path_factory.mktemp("fuzz-positive")
    shutil.copytree(models_dir, root / "models")
    config = root / "schemathesis.toml"  # the module's operations, then the positive run's checks
    config.write_text(CONFIG.read_text() + "\n" + checks)
    return schemathesis(root / "models", root, "--mode", "positive", config=config)


def test_no_5xx_and_every_answer_matches_the_schema(every_check, own_models, tmp_path):
    run = every_check  # the same requests, checked by these four checks among the others
    if run.returncode != 0:  # a check of the others failed there: this test's own run says whether its four hold
        run = schemathesis(own_models, tmp_path, "--checks", CHECKS, "--report-dir", str(tmp_path / "report"))
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "operations" in run.stdout.lower() or "api operations" in run.stdout.lower(), run.stdout[-2000:]


def test_schema_valid_requests_are_never_answered_5xx(positive, own_models, tmp_path):
    """Positive mode only: every request the document calls valid; none may be a server error."""
    run = positive  # these three checks, and the positive-data one off the physics
    if run.returncode != 0:  # which check failed there: this test's own run says whether its three hold
        checks = "not_a_server_error,status_code_conformance,content_type_conformance"
        run = schemathesis(own_models, tmp_path, "--mode", "positive", "--checks", checks)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]


def test_schema_valid_requests_are_accepted(positive, own_models, tmp_path):
    """Positive mode, and every schema-valid request answered 2xx (or 404 for names that do not exist).

    Left out: the four operations that take readings or positions, where the
    physics refuses what JSON Schema cannot state (a zero field, a point on an
    electrode, a v2 data count that does not match its shape; docs/http-api.md).
    """
    run = positive  # the positive-data check off the physics, beside three others
    if run.returncode != 0:  # which check failed there: this test's own run says whether its check holds
        options = ["--mode", "positive", "--checks", "positive_data_acceptance", "--exclude-path-regex", PHYSICS]
        run = schemathesis(own_models, tmp_path, *options)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert " passed" in run.stdout, run.stdout[-2000:]


def test_every_check_holds_but_the_physics_refusals(every_check):
    """Every check, in both modes, on every operation: answers, statuses, Allow headers, refusals of
    what the document calls invalid (z and depth together included); with the positive-data check
    left to the test above, which leaves out the physics."""
    run = every_check
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert " passed" in run.stdout, run.stdout[-2000:]
