"""Keys never logged or echoed, CORS by allowlist, security headers, keys required by compose."""

import logging

import pytest
import yaml

from efiln import physics
from tests.conftest import ROOT

pytestmark = pytest.mark.anyio
BODY = {"readings": [{"t": 1.0, "field": physics.field(physics.paper_layout(), [[30.0, 40.0, 70.0]]).tolist()[0]}]}


async def test_keys_are_never_logged_or_echoed(make_client, caplog):
    client = await make_client(api_keys="secret-ingest-key", admin_keys="secret-admin-key")
    with caplog.at_level(logging.DEBUG):
        for headers in (
            {"X-API-Key": "guess-1234"},
            {"Authorization": "Bearer guess-5678"},
            {"X-API-Key": "secret-ingest-key"},
        ):
            r = await client.post("/v1/targets/a/fixes", json=BODY, headers=headers)
            assert "guess" not in r.text and "secret" not in r.text
        await client.post("/v1/models/reload", headers={"X-API-Key": "secret-admin-key"})
    assert not any(
        word in caplog.text for word in ("secret-ingest-key", "secret-admin-key", "guess-1234", "guess-5678")
    )


async def test_cors_answers_only_allowed_origins(make_client):
    client = await make_client(cors_origins="https://ops.example")
    preflight = {"Access-Control-Request-Method": "POST"}
    allowed = await client.options("/v1/localize", headers={"Origin": "https://ops.example", **preflight})
    assert allowed.headers.get("access-control-allow-origin") == "https://ops.example"
    other = await client.options("/v1/localize", headers={"Origin": "https://evil.example", **preflight})
    assert "access-control-allow-origin" not in other.headers
    closed = await (await make_client()).get("/healthz", headers={"Origin": "https://ops.example"})
    assert "access-control-allow-origin" not in closed.headers  # no allowlist: no CORS at all


async def test_the_dashboard_is_served_with_security_headers(client):
    r = await client.get("/")
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp and "unsafe" not in csp
    assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff"


def test_compose_requires_keys_for_writes_and_admin():
    api = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]["api"]["environment"]
    for name in ("EFILN_API_KEYS", "EFILN_ADMIN_KEYS"):
        assert ":?" in api[name], f"{name} must be required (no default) in docker-compose.yml"
