"""The store's schema under Alembic, on SQLite and PostgreSQL: an empty store, one written before
migrations, one at revision 0001 and one written at revision 0004 by the code of commit 5df546b
(data/store_0004.json, made by data/make_store_fixture.py) all reach the newest revision with nothing lost,
every filter state packed and every fix complete, and the tracks answer as they did."""

import base64
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from sqlalchemy import MetaData, create_engine, event, insert, inspect, select, text

from efiln import physics
from efiln.service import migrate
from efiln.service.store import metadata
from efiln.tracking import TrackState

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).with_name("data") / "store_0004.json"
HEAD = "0006"
# The columns of revision 0001; 0002 adds cov, mode_probability, state and the reading, 0003 its stated
# noise, 0004 the packed state, which 0005 makes the only state; 0006 adds the aiding samples' table.
FIRST_COLUMNS = (
    "target_id kind seq t x y z sx sy sz vx vy vz svx svy svz residual in_domain flags model received".split()
)
FIRST_TARGET_COLUMNS = ("id", "raw_count", "last_seq")
KINDS = [("latest", "raw"), ("latest", "filtered"), ("track", "raw"), ("track", "filtered"), ("track", "smoothed")]
INITIAL_SPEED_STD = 2.0  # FilterParams' default


def store_engine(url: str):
    """An engine on the store as the service opens it (SQLite: foreign keys enforced)."""
    engine = create_engine(url)
    if url.startswith("sqlite"):

        @event.listens_for(engine, "connect")
        def on_connect(dbapi_connection, _record):
            dbapi_connection.execute("PRAGMA foreign_keys=ON")

    return engine


def tables(conn) -> dict:
    found = MetaData()
    found.reflect(conn)
    return found.tables


def rows(engine) -> dict[str, list[dict]]:
    """Every row of the store's tables in key order, binary columns as bytes."""
    with engine.connect() as conn:
        out = {}
        for name in ("efiln_targets", "efiln_fixes", "efiln_schema"):
            table = tables(conn)[name]
            found = [dict(r) for r in conn.execute(select(table).order_by(*table.primary_key.columns)).mappings()]
            for row in found:  # psycopg reads BYTEA as memoryview
                row |= {c: bytes(v) for c, v in row.items() if isinstance(v, memoryview | bytearray)}
            out[name] = found
        return out


def readings(count: int, t0: float = 100.0) -> list[dict]:
    # Along one line at 1 m/s in x, 0.5 m/s in z from t = 100: the per-axis state below is on it too.
    points = [[10.0 + (t0 - 100.0) + i, 20.0, 60.0 + 0.5 * (t0 - 100.0 + i)] for i in range(count)]
    return [{"t": t0 + i, "field": f} for i, f in enumerate(physics.field(physics.paper_layout(), points).tolist())]


PER_AXIS_STATE = {
    "t": 105.0,
    "position": [15.0, 20.0, 62.5],
    "velocity": [1.0, 0.0, 0.5],
    "covariance": [[0.2, 0.05, 0.04], [0.2, 0.05, 0.04], [0.1, 0.02, 0.03]],
    "rejected": 0,
}


def write_as_the_first_revision(engine, count: int = 6) -> None:
    """Rows as the code of revision 0001 wrote them: raw and filtered fixes, the per-axis filter's state."""
    last_filtered = {
        "seq": 2 * count,
        "t": 99.0 + count,
        "position": [15.0, 20.0, 62.5],
        "std": [0.4, 0.4, 0.3],
        "residual": 0.01,
        "in_domain": True,
        "flags": [],
        "model": "efiln@2",
        "velocity": [1.0, 0.0, 0.5],
        "velocity_std": [0.2, 0.2, 0.2],
    }
    names = ", ".join(FIRST_COLUMNS)
    values = ", ".join(f":{n}" for n in FIRST_COLUMNS)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO efiln_targets (id, raw_count, filter_state, last_filtered, last_seq) "
                "VALUES ('auv-7', :count, :state, :last, :seq)"
            ),
            {"count": count, "state": json.dumps(PER_AXIS_STATE), "last": json.dumps(last_filtered), "seq": 2 * count},
        )
        for i in range(count):
            for kind, seq in (("raw", i + 1), ("filtered", count + i + 1)):
                filtered = kind == "filtered"
                row = dict(zip(FIRST_COLUMNS[:4], ["auv-7", kind, seq, 100.0 + i], strict=True))
                row |= {"x": 10.0 + i, "y": 20.0, "z": 60.0 + 0.5 * i, "sx": 0.5, "sy": 0.5, "sz": 0.3}
                row |= {n: (1.0 if filtered else None) for n in ("vx", "vy", "vz", "svx", "svy", "svz")}
                row |= {"residual": 0.01, "in_domain": True, "flags": "", "model": "efiln@2", "received": 1.0}
                conn.execute(text(f"INSERT INTO efiln_fixes ({names}) VALUES ({values})"), row)


# --- what a state and a filled-in value must be ---------------------------------------------


def bits(values) -> list[int]:
    return np.ascontiguousarray(values, dtype=np.float64).view(np.uint64).ravel().tolist()


def assert_state(packed: bytes, t, means, covs, probabilities, rejected: int, flags=()) -> None:
    """The packed state holds exactly these values, bit for bit."""
    state = TrackState.from_bytes(packed)
    assert state.to_bytes() == packed
    assert bits([math.nan if state.t is None else state.t]) == bits([math.nan if t is None else t])
    assert bits(state.means) == bits(means) and bits(state.covs) == bits(covs)
    assert bits(state.probabilities) == bits(probabilities)
    assert (state.rejected, tuple(state.flags)) == (rejected, tuple(flags))


def assert_json_state(packed: bytes, stored: str) -> None:
    """The packed state is the JSON one: format 2 as it is; per axis, both models at its moments."""
    data = json.loads(stored)
    if "format" in data:
        modes = data["modes"]
        means, covs = [m["mean"] for m in modes], [m["cov"] for m in modes]
        assert_state(packed, data["t"], means, covs, data["probabilities"], data["rejected"], data["flags"])
        return
    pxx, pxv, pvv = np.array(data["covariance"], dtype=np.float64).T  # per axis: [P_xx, P_xv, P_vv]
    cov = np.block([[np.diag(pxx), np.diag(pxv)], [np.diag(pxv), np.diag(pvv)]])
    mean = [*data["position"], *data["velocity"]]
    assert_state(packed, data["t"], [mean, mean], [cov, cov], [0.5, 0.5], data["rejected"])


def diagonal(std) -> list[list[float]]:
    return np.diag(np.square(np.array(std, dtype=np.float64))).tolist()


def assert_state_of_fix(packed: bytes, fix: dict) -> None:
    """A filtered fix stored with no state has one made from itself."""
    velocity = [0.0 if fix[n] is None else fix[n] for n in ("vx", "vy", "vz")]
    velocity_std = [INITIAL_SPEED_STD if fix[n] is None else fix[n] for n in ("svx", "svy", "svz")]
    mean = [fix["x"], fix["y"], fix["z"], *velocity]
    cov = diagonal([fix["sx"], fix["sy"], fix["sz"], *velocity_std])
    m = 0.5 if fix["mode_probability"] is None else fix["mode_probability"]
    assert_state(packed, fix["t"], [mean, mean], [cov, cov], [1.0 - m, m], 0)


def completed(answer):
    """An answer's fixes as the upgrade fills them in: cov diag(std^2); a filtered fix's mode probability 0.5."""
    if isinstance(answer, list):
        return [completed(item) for item in answer]
    if not isinstance(answer, dict):
        return answer
    if "std" in answer and "position" in answer:
        answer = {"cov": diagonal(answer["std"]), **answer}
        if "velocity" in answer and answer.get("mode_probability") is None:
            answer["mode_probability"] = 0.5
        return answer
    return {key: completed(value) for key, value in answer.items()}


def assert_close(got, want, tol: float, where: str = "") -> None:
    """Equal JSON, floats within tol (relative and absolute; 0: bit for bit)."""
    if isinstance(want, float) or isinstance(got, float):
        assert isinstance(got, float | int) and isinstance(want, float | int), where
        assert math.isclose(got, want, rel_tol=tol, abs_tol=tol) or got == want, f"{where}: {got!r} != {want!r}"
    elif isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), f"{where}: {sorted(got)} != {sorted(want)}"
        for key in want:
            assert_close(got[key], want[key], tol, f"{where}.{key}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: {len(got)} != {len(want)} items"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_close(g, w, tol, f"{where}[{i}]")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


# --- the store of revision 0004 --------------------------------------------------------


@pytest.fixture(scope="module")
def fixture() -> dict:
    return json.loads(FIXTURE.read_text())


def fixture_rows(fixture: dict) -> dict[str, list[dict]]:
    out = {name: [dict(r) for r in found] for name, found in fixture["rows"].items()}
    for row in out["efiln_fixes"]:
        if row["packed_state"] is not None:
            row["packed_state"] = base64.b64decode(row["packed_state"])
    return out


def store_at_0004(url: str, fixture: dict):
    """A store at revision 0004 holding the fixture's rows; its engine."""
    engine = store_engine(url)
    assert migrate.upgrade(engine, "0004") == "0004"
    stored = fixture_rows(fixture)
    with engine.begin() as conn:
        found = tables(conn)
        assert [dict(r) for r in conn.execute(select(found["efiln_schema"])).mappings()] == stored["efiln_schema"]
        for name in ("efiln_targets", "efiln_fixes"):
            conn.execute(insert(found[name]), stored[name])
    return engine


def test_an_empty_store_is_migrated_to_exactly_the_models_schema(store_url):
    engine = store_engine(store_url)
    assert migrate.upgrade(engine) == migrate.head() == HEAD
    with engine.connect() as conn:
        assert migrate.current(conn) == migrate.head()
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []  # the revisions are the models
        assert conn.execute(text("SELECT version FROM efiln_schema")).scalars().all() == [1]
    assert migrate.upgrade(engine) == migrate.head()  # a second run changes nothing
    assert rows(engine)["efiln_schema"] == [{"version": 1}]
    engine.dispose()


def test_a_start_on_a_store_at_the_head_reads_its_revision_without_alembic(store_url):
    assert migrate.HEAD == migrate.head() == HEAD  # what a start checks for is the migrations folder's head
    engine = store_engine(store_url)
    migrate.upgrade(engine)  # the first start migrated it
    with engine.connect() as conn:
        assert migrate.stored(conn) == migrate.current(conn) == HEAD
    engine.dispose()
    start = (
        "import sys\n"
        "from efiln.service.store import Store\n"
        f"store = Store({store_url!r})\n"
        "store.ensure_schema()\n"
        "assert store.schema_ready and store.healthy()\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'alembic'))\n"
    )
    again = subprocess.run([sys.executable, "-c", start], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert again.returncode == 0, again.stderr
    assert again.stdout.strip() == "[]"  # a second start loads no Alembic at all
    empty = store_engine(store_url.replace("store.sqlite3", "empty.sqlite3")) if "sqlite" in store_url else None
    if empty is not None:  # an empty store is migrated by Alembic, as before
        with empty.connect() as conn:
            assert migrate.stored(conn) is None
        assert migrate.upgrade(empty) == HEAD
        empty.dispose()


def test_a_store_of_0004_upgrades_with_every_value_kept_and_every_state_packed(store_url, fixture):
    engine = store_at_0004(store_url, fixture)
    old = fixture_rows(fixture)
    assert migrate.upgrade(engine) == HEAD
    new = rows(engine)
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []
    assert new["efiln_schema"] == old["efiln_schema"]

    fixes = {(r["target_id"], r["kind"], r["seq"]): r for r in new["efiln_fixes"]}
    assert sorted(fixes) == sorted((r["target_id"], r["kind"], r["seq"]) for r in old["efiln_fixes"])
    filled = {"cov": 0, "state": 0, "mode_probability": 0, "noise": 0}
    for before in old["efiln_fixes"]:
        after = fixes[before["target_id"], before["kind"], before["seq"]]
        assert set(after) == set(before) - {"packed_state"}
        kept = set(before) - {"cov", "mode_probability", "state", "packed_state", "noise", "noise_floor"}
        assert {c: after[c] for c in kept} == {c: before[c] for c in kept}  # floats exactly
        if before["cov"] is None:  # filled in: diag(std^2)
            filled["cov"] += 1
            assert json.loads(after["cov"]) == diagonal([before["sx"], before["sy"], before["sz"]])
        else:
            assert after["cov"] == before["cov"]
        if before["kind"] == "raw":
            assert after["state"] is None and after["mode_probability"] is None
            if before["ex"] is not None and before["noise"] is None:  # a reading with no stated noise
                filled["noise"] += 1
                assert (after["noise"], after["noise_floor"]) == (0.05, 0.0)
            else:  # stated, or no reading: the filter updates on the fix itself
                assert (after["noise"], after["noise_floor"]) == (before["noise"], before["noise_floor"])
            continue
        assert (after["noise"], after["noise_floor"]) == (None, None)
        assert after["mode_probability"] == (0.5 if before["mode_probability"] is None else before["mode_probability"])
        filled["mode_probability"] += before["mode_probability"] is None
        if before["packed_state"] is not None:
            assert after["state"] == before["packed_state"]  # bit for bit
        elif before["state"] is not None:
            assert_json_state(after["state"], before["state"])
        else:
            filled["state"] += 1
            assert_state_of_fix(after["state"], before)
    assert all(filled.values()), filled  # the fixture has each case

    by_id = {r["id"]: r for r in new["efiln_targets"]}
    assert sorted(by_id) == sorted(fixture["targets"])
    for before in old["efiln_targets"]:
        after = by_id[before["id"]]
        assert set(after) == set(before) - {"filter_state"} | {"state"}
        assert {c: after[c] for c in FIRST_TARGET_COLUMNS} == {c: before[c] for c in FIRST_TARGET_COLUMNS}
        assert_json_state(after["state"], before["filter_state"])
        for name in ("last_filtered", "last_raw"):
            assert json.loads(after[name]) == completed(json.loads(before[name]))
        if before["id"] != "auv-bare":  # a target's state is its newest filtered fix's
            mine = [f for f in new["efiln_fixes"] if f["target_id"] == before["id"] and f["kind"] == "filtered"]
            assert after["state"] == max(mine, key=lambda f: f["t"])["state"]
            assert (after["last_filtered"], after["last_raw"]) == (before["last_filtered"], before["last_raw"])
    assert migrate.upgrade(engine) == HEAD and rows(engine) == new  # a second run changes nothing
    engine.dispose()


def test_an_upgrade_that_fails_leaves_the_store_at_0004_and_runs_again(store_url, fixture):
    engine = store_at_0004(store_url, fixture)
    row = next(r for r in rows(engine)["efiln_fixes"] if r["kind"] == "filtered" and r["state"] is not None)
    key = {"target": row["target_id"], "seq": row["seq"]}
    mine = text("UPDATE efiln_fixes SET state = :state WHERE target_id = :target AND kind = 'filtered' AND seq = :seq")
    with engine.begin() as conn:
        conn.execute(mine, {"state": json.dumps({"format": 3}), **key})
    before = rows(engine)
    with pytest.raises(ValueError, match="unknown filter state format 3"):
        migrate.upgrade(engine)
    with engine.connect() as conn:
        assert migrate.current(conn) == "0004"
    after = rows(engine)
    for name, found in before.items():  # every row of 0004's columns as it was (SQLite may keep a new column)
        columns = set(found[0])
        assert [{c: r[c] for c in columns} for r in after[name]] == found
    with engine.begin() as conn:
        conn.execute(mine, {"state": row["state"], **key})
    assert migrate.upgrade(engine) == HEAD
    engine.dispose()


def alembic_downgrade(engine, revision: str) -> None:
    with engine.begin() as conn:
        config = Config()
        config.set_main_option("script_location", str(migrate.MIGRATIONS))
        config.attributes["connection"] = conn
        command.downgrade(config, revision)


def test_the_downgrade_gives_back_a_store_0004_reads(store_url, fixture):
    engine = store_at_0004(store_url, fixture)
    at_0004 = rows(engine)
    migrate.upgrade(engine)
    upgraded = rows(engine)
    alembic_downgrade(engine, "0004")
    with engine.connect() as conn:
        assert migrate.current(conn) == "0004"
        found = {
            name: {c["name"] for c in inspect(conn).get_columns(name)} for name in ("efiln_targets", "efiln_fixes")
        }
    assert found == {name: set(at_0004[name][0]) for name in found}  # 0004's columns
    down = rows(engine)
    states = {(r["target_id"], r["seq"]): r["state"] for r in upgraded["efiln_fixes"]}
    for row in down["efiln_fixes"]:
        assert row.pop("state") is None  # no JSON state: 0004's code reads the packed one
        assert row.pop("packed_state") == states[row["target_id"], row["seq"]]
    assert down["efiln_fixes"] == [{k: v for k, v in r.items() if k != "state"} for r in upgraded["efiln_fixes"]]
    packed = {r["id"]: r["state"] for r in upgraded["efiln_targets"]}
    for row in down["efiln_targets"]:
        assert json.loads(row["filter_state"])["format"] == 2
        assert_json_state(packed[row["id"]], row["filter_state"])
    assert migrate.upgrade(engine) == HEAD and rows(engine) == upgraded  # and up again, the same store
    alembic_downgrade(engine, "base")  # every revision's downgrade, on a store that holds rows
    assert set(inspect(engine).get_table_names()) == {"alembic_version"}
    engine.dispose()


@pytest.mark.anyio
async def test_the_upgraded_tracks_answer_as_the_code_that_wrote_them_and_go_on(make_client, store_url, fixture):
    store_at_0004(store_url, fixture).dispose()
    client = await make_client(database_url=store_url, models_dir=ROOT / "models")  # the service upgrades it

    async def answers(target: str) -> dict:
        out = {}
        for route, kind in KINDS:
            r = await client.get(f"/v1/targets/{target}/{route}", params={"kind": kind})
            assert r.status_code == 200, r.text
            out[f"{route}/{kind}"] = r.json()
        return out

    for target, recorded in fixture["targets"].items():
        bare = target == "auv-bare"  # its fixes gain cov, mode probability and states
        now, then = await answers(target), recorded["answers"]
        for key in then:
            if key == "track/smoothed":
                continue
            assert_close(now[key], completed(then[key]) if bare else then[key], 0.0, f"{target} {key}")
        if bare:  # smoothed over the states made from its fixes, where the code that wrote them had none
            smoothed, filtered = now["track/smoothed"]["fixes"], now["track/filtered"]["fixes"]
            assert [(f["seq"], f["t"]) for f in smoothed] == [(f["seq"], f["t"]) for f in filtered]
            assert all(math.isfinite(v) for f in smoothed for v in f["position"] + f["std"])
        else:
            assert_close(now["track/smoothed"], then["track/smoothed"], 1e-12, f"{target} smoothed")

        after = recorded["after"]
        r = await client.post(f"/v1/targets/{target}/fixes", json=after["batch"])
        assert r.status_code == 201, r.text
        assert_close(r.json(), after["answer"], 1e-9, f"{target} after")
        if not bare:  # the reading within the reorder window reran from the state stored before it
            assert [(f["t"], f["flags"]) for f in r.json()["fixes"]][0] == (106.5, [])
            assert r.json()["filtered"][0]["t"] == 106.5
        now = await answers(target)
        for key, then_after in after["answers"].items():
            if bare and key == "track/smoothed":
                continue
            assert_close(now[key], completed(then_after) if bare else then_after, 1e-9, f"{target} after {key}")


@pytest.mark.anyio
@pytest.mark.parametrize("before", ["no migrations", "revision 0001"])
async def test_an_older_store_keeps_every_row_and_the_service_goes_on(make_client, store_url, before):
    engine = store_engine(store_url)
    migrate.upgrade(engine, "0001")
    if before == "no migrations":  # what the code before migrations made: 0001's tables, no alembic_version
        with engine.begin() as conn:
            conn.execute(text("DROP TABLE alembic_version"))
        assert not inspect(engine).has_table("alembic_version")
    write_as_the_first_revision(engine)
    old = rows(engine)
    assert len(old["efiln_fixes"]) == 12 and len(old["efiln_targets"]) == 1

    assert migrate.upgrade(engine) == migrate.head()
    new = rows(engine)
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []
    assert [{c: r[c] for c in FIRST_COLUMNS} for r in new["efiln_fixes"]] == old["efiln_fixes"]  # nothing lost
    (target,) = new["efiln_targets"]
    assert {c: target[c] for c in FIRST_TARGET_COLUMNS} == {c: old["efiln_targets"][0][c] for c in FIRST_TARGET_COLUMNS}
    assert_json_state(target["state"], json.dumps(PER_AXIS_STATE))
    last_filtered = json.loads(old["efiln_targets"][0]["last_filtered"])
    assert json.loads(target["last_filtered"]) == completed(last_filtered)
    for row in new["efiln_fixes"]:  # every fix filled in; a raw one with no reading keeps none
        assert json.loads(row["cov"]) == diagonal([row["sx"], row["sy"], row["sz"]])
        if row["kind"] == "filtered":
            assert row["mode_probability"] == 0.5
            assert_state_of_fix(row["state"], {**row, "mode_probability": None})
        else:
            assert row["state"] is None and row["ex"] is None and row["noise"] is None

    # A service on the migrated store reads the track and goes on ingesting from the converted state.
    client = await make_client(database_url=store_url)
    track = (await client.get("/v1/targets/auv-7/track", params={"kind": "raw"})).json()
    assert [f["t"] for f in track["fixes"]] == [100.0 + i for i in range(6)]
    assert track["fixes"][0]["cov"] == diagonal(track["fixes"][0]["std"])
    r = await client.post("/v1/targets/auv-7/fixes", json={"readings": readings(2, t0=106.0), "noise": 0.02})
    assert r.status_code == 201, r.text
    assert [f["flags"] for f in r.json()["filtered"]] == [[], []]  # the converted state carried on: no reset
    assert len(r.json()["filtered"][0]["cov"]) == 3
    smoothed = (await client.get("/v1/targets/auv-7/track", params={"kind": "smoothed"})).json()["fixes"]
    assert [f["t"] for f in smoothed] == [100.0 + i for i in range(8)]
    assert all(f["mode_probability"] is not None and len(f["cov"]) == 3 for f in smoothed)
    # A reading within the reorder window reruns from the state made from the filtered fix before it.
    r = await client.post("/v1/targets/auv-7/fixes", json={"readings": readings(1, t0=105.5), "noise": 0.02})
    assert r.status_code == 201 and r.json()["fixes"][0]["flags"] == []
    assert [f["t"] for f in r.json()["filtered"]] == [105.5, 106.0, 107.0]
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
