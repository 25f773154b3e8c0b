import shutil
from contextlib import AsyncExitStack

import httpx
import pytest

from service.main import create_app
from service.settings import Settings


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


@pytest.fixture
async def make_client(models_dir, tmp_path):
    """Build an httpx client on a fresh app (lifespan run) with settings overrides.

    The store defaults to a SQLite file of the test's own."""
    async with AsyncExitStack() as stack:

        async def make(**overrides) -> httpx.AsyncClient:
            defaults = {"models_dir": models_dir, "database_url": f"sqlite:///{tmp_path}/store.sqlite3"}
            app = create_app(Settings(**{**defaults, **overrides}))
            await stack.enter_async_context(app.router.lifespan_context(app))
            transport = httpx.ASGITransport(app=app)
            return await stack.enter_async_context(httpx.AsyncClient(transport=transport, base_url="http://test"))

        yield make


@pytest.fixture
async def client(make_client):
    return await make_client()
