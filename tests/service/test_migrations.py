"""The store's schema under Alembic, on SQLite and PostgreSQL: an empty store,
one written before migrations and one at revision 0001 all reach the newest
revision, nothing lost."""

import json

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, insert, inspect, select, text

from efiln import physics
from efiln.service import migrate
from efiln.service.store import fixes, metadata, schema_info, targets

# The columns of revision 0001; 0002 adds cov, mode_probability, state and the reading, 0003 its stated
# noise, 0004 the packed state.
FIRST_COLUMNS = (
    "target_id kind seq t x y z sx sy sz vx vy vz svx svy svz residual in_domain flags model received".split()
)
ADDED = sorted({c.name for c in fixes.columns} - set(FIRST_COLUMNS))


def readings(count: int, t0: float = 100.0) -> list[dict]:
    # Along one line at 1 m/s in x, 0.5 m/s in z from t = 100: the former state below is on it too.
    points = [[10.0 + (t0 - 100.0) + i, 20.0, 60.0 + 0.5 * (t0 - 100.0 + i)] for i in range(count)]
    return [{"t": t0 + i, "field": f} for i, f in enumerate(physics.field(physics.paper_layout(), points).tolist())]


def rows(engine) -> dict[str, list]:
    with engine.connect() as conn:
        return {
            "targets": sorted(map(tuple, conn.execute(select(targets)))),
            "fixes": sorted(map(tuple, conn.execute(select(*[fixes.c[n] for n in FIRST_COLUMNS])))),
            "marker": [tuple(r) for r in conn.execute(select(schema_info))],
        }


def write_as_the_first_revision(engine, count: int = 6) -> None:
    """Rows as the code of revision 0001 wrote them: raw and filtered fixes, the former filter's state."""
    last_t = 99.0 + count
    state = json.dumps(
        {
            "t": last_t,
            "position": [15.0, 20.0, 62.5],
            "velocity": [1.0, 0.0, 0.5],
            "covariance": [[0.2, 0.05, 0.04], [0.2, 0.05, 0.04], [0.1, 0.02, 0.03]],
            "rejected": 0,
        }
    )
    last_filtered = json.dumps(
        {
            "seq": 2 * count,
            "t": last_t,
            "position": [15.0, 20.0, 62.5],
            "std": [0.4, 0.4, 0.3],
            "residual": 0.01,
            "in_domain": True,
            "flags": [],
            "model": "efiln@2",
            "velocity": [1.0, 0.0, 0.5],
            "velocity_std": [0.2, 0.2, 0.2],
        }
    )
    names = ", ".join(FIRST_COLUMNS)
    values = ", ".join(f":{n}" for n in FIRST_COLUMNS)
    with engine.begin() as conn:
        conn.execute(
            insert(targets).values(
                id="auv-7", raw_count=count, filter_state=state, last_filtered=last_filtered, last_seq=2 * count
            )
        )
        for i in range(count):
            for kind, seq in (("raw", i + 1), ("filtered", count + i + 1)):
                filtered = kind == "filtered"
                row = dict(zip(FIRST_COLUMNS[:4], ["auv-7", kind, seq, 100.0 + i], strict=True))
                row |= {"x": 10.0 + i, "y": 20.0, "z": 60.0 + 0.5 * i, "sx": 0.5, "sy": 0.5, "sz": 0.3}
                row |= {n: (1.0 if filtered else None) for n in ("vx", "vy", "vz", "svx", "svy", "svz")}
                row |= {"residual": 0.01, "in_domain": True, "flags": "", "model": "efiln@2", "received": 1.0}
                conn.execute(text(f"INSERT INTO efiln_fixes ({names}) VALUES ({values})"), row)


def test_an_empty_store_is_migrated_to_exactly_the_models_schema(store_url):
    engine = create_engine(store_url)
    assert migrate.upgrade(engine) == migrate.head() == "0004"
    with engine.connect() as conn:
        assert migrate.current(conn) == migrate.head()
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []  # the revisions are the models
        assert conn.execute(select(schema_info.c.version)).scalars().all() == [1]
    assert migrate.upgrade(engine) == migrate.head()  # a second run changes nothing
    assert rows(engine)["marker"] == [(1,)]
    engine.dispose()


@pytest.mark.anyio
@pytest.mark.parametrize("before", ["no migrations", "revision 0001"])
async def test_an_older_store_keeps_every_row_and_the_service_goes_on(make_client, store_url, before):
    engine = create_engine(store_url)
    migrate.upgrade(engine, "0001")
    if before == "no migrations":  # what the code before migrations made: 0001's tables, no alembic_version
        with engine.begin() as conn:
            conn.execute(text("DROP TABLE alembic_version"))
        assert not inspect(engine).has_table("alembic_version")
    write_as_the_first_revision(engine)
    old = rows(engine)
    assert len(old["fixes"]) == 12 and len(old["targets"]) == 1

    assert migrate.upgrade(engine) == migrate.head()
    assert rows(engine) == old  # nothing lost, nothing changed
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []
        added = conn.execute(select(*[fixes.c[n] for n in ADDED])).all()
        assert len(added) == 12 and all(v is None for row in added for v in row)  # the old rows have none

    # A service on the migrated store reads the track and goes on ingesting from the former state.
    client = await make_client(database_url=store_url)
    track = (await client.get("/v1/targets/auv-7/track", params={"kind": "raw"})).json()
    assert [f["t"] for f in track["fixes"]] == [100.0 + i for i in range(6)]
    assert "cov" not in track["fixes"][0]
    r = await client.post("/v1/targets/auv-7/fixes", json={"readings": readings(2, t0=106.0), "noise": 0.02})
    assert r.status_code == 201, r.text
    assert [f["flags"] for f in r.json()["filtered"]] == [[], []]  # the converted state carried on: no reset
    assert len(r.json()["filtered"][0]["cov"]) == 3
    # Smoothing: the old fixes, with no state, as filtered; the new ones smoothed.
    smoothed = (await client.get("/v1/targets/auv-7/track", params={"kind": "smoothed"})).json()["fixes"]
    assert [f["t"] for f in smoothed] == [100.0 + i for i in range(8)]
    assert [f["position"] for f in smoothed[:6]] == [f["position"] for f in track["fixes"]]
    # A reading within the reorder window whose filtered fix before it has no state stays late.
    r = await client.post("/v1/targets/auv-7/fixes", json={"readings": readings(1, t0=105.5), "noise": 0.02})
    assert r.status_code == 201 and "late" in r.json()["fixes"][0]["flags"] and r.json()["filtered"] == []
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
