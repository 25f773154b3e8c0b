"""The store's schema under Alembic, on SQLite and PostgreSQL: an empty store
and one written before migrations both reach the newest revision, nothing lost."""

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, insert, inspect, select

from efiln import physics
from efiln.service import migrate
from efiln.service.store import fixes, metadata, schema_info, targets


def readings(count: int, t0: float = 100.0) -> list[dict]:
    points = [[10.0 + i, 20.0, 60.0 + 0.5 * i] for i in range(count)]
    return [{"t": t0 + i, "field": f} for i, f in enumerate(physics.field(physics.paper_layout(), points).tolist())]


def rows(engine) -> dict[str, list]:
    with engine.connect() as conn:
        return {
            "targets": sorted(map(tuple, conn.execute(select(targets)))),
            "fixes": sorted(map(tuple, conn.execute(select(fixes)))),
            "marker": [tuple(r) for r in conn.execute(select(schema_info))],
        }


def test_an_empty_store_is_migrated_to_exactly_the_models_schema(store_url):
    engine = create_engine(store_url)
    assert migrate.upgrade(engine) == migrate.head()
    with engine.connect() as conn:
        assert migrate.current(conn) == migrate.head()
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []  # the revision is the models
        assert conn.execute(select(schema_info.c.version)).scalars().all() == [1]
    assert migrate.upgrade(engine) == migrate.head()  # a second run changes nothing
    assert rows(engine)["marker"] == [(1,)]
    engine.dispose()


@pytest.mark.anyio
async def test_a_store_written_before_migrations_keeps_every_row(make_client, store_url):
    # What the code before migrations did on first contact: create_all and a version marker.
    engine = create_engine(store_url)
    with engine.begin() as conn:
        metadata.create_all(conn)
        conn.execute(insert(schema_info).values(version=1))
    assert not inspect(engine).has_table("alembic_version")
    client = await make_client(database_url=store_url, migrate_on_start=False)
    client._transport.app.state.store.schema_ready = True  # write as the old code did, with no migration
    r = await client.post("/v1/targets/auv-7/fixes", json={"readings": readings(6), "noise": 0.02})
    assert r.status_code == 201, r.text
    before = rows(engine)
    assert len(before["fixes"]) == 12 and len(before["targets"]) == 1

    assert migrate.upgrade(engine) == migrate.head()
    assert rows(engine) == before  # nothing lost, nothing changed
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []

    # A service on the migrated store reads the track and goes on ingesting.
    again = await make_client(database_url=store_url)
    track = (await again.get("/v1/targets/auv-7/track", params={"kind": "raw"})).json()
    assert [f["t"] for f in track["fixes"]] == [100.0 + i for i in range(6)]
    r = await again.post("/v1/targets/auv-7/fixes", json={"readings": readings(2, t0=200.0), "noise": 0.02})
    assert r.status_code == 201, r.text
    engine.dispose()


@pytest.mark.anyio
async def test_a_service_that_may_not_migrate_waits_for_the_upgrade(make_client, store_url):
    client = await make_client(database_url=store_url, migrate_on_start=False)
    r = await client.post("/v1/targets/auv-1/fixes", json={"readings": readings(1)})
    assert r.status_code == 503 and "efiln db upgrade" in r.json()["detail"]
    assert (await client.post("/v1/localize", json={"fields": [readings(1)[0]["field"]]})).status_code == 200
    engine = create_engine(store_url)
    migrate.upgrade(engine)
    engine.dispose()
    r = await client.post("/v1/targets/auv-1/fixes", json={"readings": readings(1)})
    assert r.status_code == 201, r.text


def test_efiln_db_upgrade_migrates_once_per_deployment(store_url):
    import subprocess
    import sys

    def db(action: str) -> str:
        command = [sys.executable, "-m", "efiln.cli", "db", action, "--url", store_url]
        return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()

    head = migrate.head()
    assert db("current") == f"store at revision None (head {head})"
    assert db("upgrade") == f"store at revision {head} (head {head})"
    assert db("current") == f"store at revision {head} (head {head})"
