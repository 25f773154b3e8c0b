"""Schemathesis against the service's own OpenAPI document: every operation.

The schemathesis CLI generates requests (valid and invalid by the schema)
for every operation and sends them to a real uvicorn server; every answer
must not be a 5xx, must use a documented status code and content type, and
must match the documented schema. Bounded by EFILN_FUZZ_EXAMPLES examples per
operation (default 30). Every check holds everywhere but one: a schema-valid
request to an operation that takes readings or positions may meet a refusal of
the physics (docs/http-api.md).
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from tests.service.conftest import running_service

EXAMPLES = os.environ.get("EFILN_FUZZ_EXAMPLES", "30")
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"
CONFIG = Path(__file__).with_name("schemathesis.toml")
PHYSICS = "(localize|forward|fixes|infer)$"  # the operations that take readings or positions


def schemathesis(models, tmp_path, *options: str) -> subprocess.CompletedProcess:
    """The schemathesis CLI against a real server on its own copy of the models
    (the fuzzer pins defaults with the admin key); its cache lands in tmp_path."""
    cli = shutil.which("schemathesis") or str(Path(sys.executable).parent / "schemathesis")
    env = {"EFILN_ADMIN_KEYS": "fuzz-admin", "EFILN_MAX_ROWS": "2000"}
    with running_service(models, tmp_path, **env) as (url, _):
        command = [
            cli,
            "--config-file",
            str(CONFIG),
            "run",
            f"{url}/openapi.json",
            *options,
            "--max-examples",
            EXAMPLES,
        ]
        command += ["--request-timeout", "60", "--header", "X-API-Key: fuzz-admin", "--generation-deterministic"]
        return subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=tmp_path)


def test_no_5xx_and_every_answer_matches_the_schema(own_models, tmp_path):
    run = schemathesis(own_models, tmp_path, "--checks", CHECKS, "--report-dir", str(tmp_path / "report"))
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "operations" in run.stdout.lower() or "api operations" in run.stdout.lower(), run.stdout[-2000:]


def test_schema_valid_requests_are_never_answered_5xx(own_models, tmp_path):
    """Positive mode only: every request the document calls valid; none may be a server error."""
    checks = "not_a_server_error,status_code_conformance,content_type_conformance"
    run = schemathesis(own_models, tmp_path, "--mode", "positive", "--checks", checks)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]


def test_schema_valid_requests_are_accepted(own_models, tmp_path):
    """Positive mode, and every schema-valid request answered 2xx (or 404 for names that do not exist).

    Left out: the four operations that take readings or positions, where the
    physics refuses what JSON Schema cannot state (a zero field, a point on an
    electrode, a v2 data count that does not match its shape; docs/http-api.md).
    """
    options = ["--mode", "positive", "--checks", "positive_data_acceptance", "--exclude-path-regex", PHYSICS]
    run = schemathesis(own_models, tmp_path, *options)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert " passed" in run.stdout, run.stdout[-2000:]


def test_every_check_holds_but_the_physics_refusals(own_models, tmp_path):
    """Every check, in both modes, on every operation: answers, statuses, Allow headers, refusals of
    what the document calls invalid (z and depth together included); with the positive-data check
    left to the test above, which leaves out the physics."""
    run = schemathesis(own_models, tmp_path, "--checks", "all", "--exclude-checks", "positive_data_acceptance")
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert " passed" in run.stdout, run.stdout[-2000:]
