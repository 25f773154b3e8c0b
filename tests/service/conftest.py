import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from contextlib import AsyncExitStack, contextmanager
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text

from efiln.service import migrate
from efiln.service.main import create_app
from efiln.service.settings import Settings
from efiln.service.store import Store

# The tests' calls to real servers: httpx.get() and its like build a client per call, and a client loads
# the CA bundle (tens of ms of CPU, more than the call), which for polling loops was a share of the suite.
# No keep-alive: each call has a connection of its own, as httpx.get's, so a server restarted on the same
# port is met afresh.
http = httpx.Client(limits=httpx.Limits(max_keepalive_connections=0))


@pytest.fixture
def anyio_backend():
    return "asyncio"


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory, tiny_bundle):
    """Two versions of 'efiln' (the same tiny bundle twice)."""
    root = tmp_path_factory.mktemp("served")
    shutil.copytree(tiny_bundle, root / "efiln" / "1")
    shutil.copytree(tiny_bundle, root / "efiln" / "2")
    manifest = root / "efiln" / "2" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"version": 1', '"version": 2'))
    return root


@pytest.fixture(scope="session")
def migrated_store(tmp_path_factory) -> Path:
    """An empty SQLite store at the newest revision, migrated once a session: what a fresh store is after
    the service's first start. Migrating each test's store anew is Alembic's work, not the test's (tens
    of ms each, for hundreds of apps); the migrations themselves are test_migrations.py's."""
    path = tmp_path_factory.mktemp("migrated") / "store.sqlite3"
    store = Store(f"sqlite:///{path}")  # as the service's start migrates it (WAL, its write transaction)
    try:
        store.ensure_schema()
        with store.engine.connect() as conn:
            assert migrate.stored(conn) == migrate.HEAD
    finally:
        store.dispose()
    return path


@pytest.fixture
async def make_client(models_dir, tmp_path, migrated_store):
    """Build an httpx client on a fresh app (lifespan run) with settings overrides.

    The store defaults to a SQLite file of the test's own: an empty store at the newest revision (a copy
    of `migrated_store`) unless the test has put a file there already."""
    async with AsyncExitStack() as stack:

        async def make(**overrides) -> httpx.AsyncClient:
            store = tmp_path / "store.sqlite3"
            if "database_url" not in overrides and not store.exists():
                shutil.copyfile(migrated_store, store)
            defaults = {"models_dir": models_dir, "database_url": f"sqlite:///{store}"}
            app = create_app(Settings(**{**defaults, **overrides}))
            await stack.enter_async_context(app.router.lifespan_context(app))
            transport = httpx.ASGITransport(app=app)
            return await stack.enter_async_context(httpx.AsyncClient(transport=transport, base_url="http://test"))

        yield make


@pytest.fixture
async def client(make_client):
    return await make_client()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running_service(models_dir, tmp_path, port=None, **env):
    """`efiln serve` in a subprocess on a free port (or `port`), ready; yields (url, process)."""
    port = port or free_port()
    full_env = {
        **os.environ,
        "EFILN_MODELS_DIR": str(models_dir),
        "EFILN_LOG_LEVEL": "warning",
        "EFILN_DATABASE_URL": f"sqlite:///{tmp_path}/store.sqlite3",
        **env,
    }
    proc = subprocess.Popen([sys.executable, "-m", "efiln.cli", "serve", "--port", str(port)], env=full_env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180  # numba compiles the loops at start: slow on a busy machine
        while True:
            try:
                if http.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, "the server exited"
            assert time.monotonic() < deadline, "not ready within 180 s"
            time.sleep(0.1)
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30)


@pytest.fixture
def own_models(models_dir, tmp_path):
    """A copy of the served models that a test may change."""
    root = tmp_path / "models"
    shutil.copytree(models_dir, root)
    return root


def add_version(root, version: int, source: int = 2):
    """models/efiln/<version>: a copy of <source> renumbered (a valid new bundle)."""
    target = root / "efiln" / str(version)
    shutil.copytree(root / "efiln" / str(source), target)
    manifest = target / "manifest.json"
    manifest.write_text(manifest.read_text().replace(f'"version": {source}', f'"version": {version}'))
    return target


POSTGRES = os.environ.get("EFILN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


@contextmanager
def postgres_schema():
    """A PostgreSQL schema of its own on the machine's server, dropped afterwards; yields its name."""
    schema = f"efiln_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    try:
        yield schema
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
        admin.dispose()


def postgres_url(schema: str, host_port: str = "127.0.0.1:5432") -> str:
    base = POSTGRES.replace("127.0.0.1:5432", host_port)
    return f"{base}?options=-csearch_path%3D{schema}"


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path):
    """A fresh, empty store: a SQLite file, or a PostgreSQL schema of its own."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path}/store.sqlite3"
        return
    with postgres_schema() as schema:
        yield postgres_url(schema)
