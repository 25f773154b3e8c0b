"""Every filter state packed and every fix complete, so the code reads one format and fills in nothing.

Upgrade:
- efiln_targets.filter_state (JSON) becomes efiln_targets.state: the packed TrackState
  (`TrackState.to_bytes`), NULL where the target has none.
- efiln_fixes.state (JSON) goes and efiln_fixes.packed_state is renamed state; a filtered fix with only a
  JSON state has it packed.
- What a fix lacks is filled in: `cov` NULL -> diag(std^2) (raw and filtered); a filtered fix with no state
  -> a state made from the fix itself (see `state_of_fix`), and `mode_probability` NULL -> 0.5; a raw fix
  with a reading and no stated noise -> noise 0.05, noise_floor 0 (the ingest's default). A raw fix with no
  reading keeps none: the filter updates on the fix itself. The targets' newest fixes (last_filtered,
  last_raw, JSON) get the same cov and mode probability as their rows, so /latest and /track agree.

JSON states come in two formats, both read here (the code reads packed states only): format 2
({"format": 2, "t", "modes": [{"mean", "cov"}], "probabilities", "rejected", "flags"}) and the per-axis
one, with no "format" ({"t", "position", "velocity", "covariance": per axis [P_xx, P_xv, P_vv],
"rejected"}), which starts both models from the same moments.

Rows are converted a chunk at a time in key order, so memory stays bounded on any store. The revision
runs in efiln.service.migrate's one transaction, so an interrupted upgrade leaves the store at 0004; and
each step does only what is left (sqlite3 in its default mode commits a column's ADD at once), so the
upgrade runs again.

Downgrade (to 0004): fixes' state is renamed packed_state again beside an empty JSON `state`, and the
targets' state is written back as format-2 JSON in filter_state; 0004's code reads both. The filled-in
values stay: 0004's code reads them as the ones it writes.

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator, Sequence
from typing import Any, Literal

import numpy as np
import sqlalchemy as sa
from alembic import op
from sqlalchemy.engine import Connection

from efiln.tracking import TrackState

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

CHUNK = 1000  # rows converted per statement round
FORMAT = 2  # the "format" of a JSON state with modes
START_PROBABILITIES = (0.5, 0.5)  # [quiet, manoeuvre] of a per-axis state, and a fix's with none stated
INITIAL_SPEED_STD = 2.0  # m/s: FilterParams' prior velocity std, for a fix with no velocity std
NOISE, NOISE_FLOOR = 0.05, 0.0  # the ingest's default stated noise

FLOAT = sa.Float(53)
FIX_FLOATS = "t x y z sx sy sz vx vy vz svx svy svz mode_probability ex noise noise_floor".split()


def _table(name: str, columns: dict[str, Any]) -> sa.TableClause:
    """The columns this revision reads or writes, as they are at 0004 and during the upgrade."""
    return sa.table(name, *(sa.column(column, kind) for column, kind in columns.items()))


TEXT, BINARY = sa.Text, sa.LargeBinary
targets = _table(
    "efiln_targets", {"id": sa.String, "filter_state": TEXT, "state": BINARY, "last_filtered": TEXT, "last_raw": TEXT}
)
fixes = _table(
    "efiln_fixes",
    {"target_id": sa.String, "kind": sa.String, "seq": sa.BigInteger, **dict.fromkeys(FIX_FLOATS, FLOAT)}
    | {"cov": TEXT, "state": TEXT, "packed_state": BINARY},
)


# --- states ------------------------------------------------------------------------


def state_from_json(text: str) -> TrackState:
    """A JSON state of either format (json reads the NaN and Infinity it writes, too)."""
    data = json.loads(text)
    if "format" not in data:
        return _per_axis_state(data)
    if data["format"] != FORMAT:
        raise ValueError(f"unknown filter state format {data['format']!r}; expected {FORMAT}")
    modes = data["modes"]
    return TrackState(
        None if data["t"] is None else float(data["t"]),
        np.array([m["mean"] for m in modes], dtype=np.float64),
        np.array([m["cov"] for m in modes], dtype=np.float64),
        np.array(data["probabilities"], dtype=np.float64),
        int(data["rejected"]),
        tuple(data["flags"]),
    )


def _per_axis_state(data: dict[str, Any]) -> TrackState:
    """Position, velocity and per axis [P_xx, P_xv, P_vv] (axes uncorrelated): every model starts from them."""
    mean = np.array([*data["position"], *data["velocity"]], dtype=np.float64)
    cov = np.zeros((6, 6))
    for a, (pxx, pxv, pvv) in enumerate(data["covariance"]):
        cov[a, a], cov[a, a + 3], cov[a + 3, a], cov[a + 3, a + 3] = pxx, pxv, pxv, pvv
    t = None if data["t"] is None else float(data["t"])
    return _same_models(t, mean, cov, START_PROBABILITIES[1], int(data["rejected"]))


def _same_models(t: float | None, mean: np.ndarray, cov: np.ndarray, manoeuvre: float, rejected: int = 0) -> TrackState:
    """Every model at the same moments; the manoeuvre model's probability `manoeuvre`; no flags."""
    models = len(START_PROBABILITIES)
    return TrackState(
        t,
        np.repeat(mean[None], models, axis=0),
        np.repeat(cov[None], models, axis=0),
        np.array([1.0 - manoeuvre, manoeuvre]),
        rejected,
        (),
    )


def state_of_fix(fix: dict[str, Any]) -> TrackState:
    """A filtered fix's own moments as the state after it: its position and velocity (0 where none), their
    variances (INITIAL_SPEED_STD^2 where no velocity std), uncorrelated, in both models, which have the
    fix's mode probabilities (0.5 where none); no outliers in a row, no flags."""
    velocity = [0.0 if fix[name] is None else fix[name] for name in ("vx", "vy", "vz")]
    velocity_var = [INITIAL_SPEED_STD**2 if fix[n] is None else fix[n] * fix[n] for n in ("svx", "svy", "svz")]
    mean = np.array([fix["x"], fix["y"], fix["z"], *velocity], dtype=np.float64)
    variances = [fix["sx"] * fix["sx"], fix["sy"] * fix["sy"], fix["sz"] * fix["sz"], *velocity_var]
    manoeuvre = START_PROBABILITIES[1] if fix["mode_probability"] is None else fix["mode_probability"]
    return _same_models(float(fix["t"]), mean, np.diag(np.array(variances, dtype=np.float64)), manoeuvre)


def state_to_json(state: TrackState) -> str:
    """Format 2, floats by repr (json.loads gives them back exactly)."""
    return json.dumps(
        {
            "format": FORMAT,
            "t": state.t,
            "modes": [{"mean": m.tolist(), "cov": c.tolist()} for m, c in zip(state.means, state.covs, strict=True)],
            "probabilities": state.probabilities.tolist(),
            "rejected": state.rejected,
            "flags": list(state.flags),
        }
    )


def diagonal_cov(sx: float, sy: float, sz: float) -> list[list[float]]:
    return [[sx * sx, 0.0, 0.0], [0.0, sy * sy, 0.0], [0.0, 0.0, sz * sz]]


def _to_json(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"))


# --- chunks -----------------------------------------------------------------------


def _chunks(conn: Connection, query: sa.Select, key: Sequence[sa.ColumnElement]) -> Iterator[list[dict[str, Any]]]:
    """The query's rows, CHUNK at a time in the order of `key` (the table's primary key), each chunk read
    whole before the caller writes: no cursor stays open across a write."""
    last: tuple | None = None
    while True:
        page = query if last is None else query.where(sa.tuple_(*key) > sa.tuple_(*last))
        rows = [dict(r) for r in conn.execute(page.order_by(*key).limit(CHUNK)).mappings()]
        if not rows:
            return
        yield rows
        last = tuple(rows[-1][c.name] for c in key)


def _update(conn: Connection, table: sa.TableClause, key: Sequence[str], values: list[dict[str, Any]]) -> None:
    """Per row, by its key: the columns of `values` other than the key (one statement, many rows)."""
    if not values:
        return
    where = [table.c[name] == sa.bindparam(f"k_{name}") for name in key]
    columns = [name for name in values[0] if name not in key]
    statement = table.update().where(*where).values({name: sa.bindparam(f"v_{name}") for name in columns})
    conn.execute(statement, [{(f"k_{n}" if n in key else f"v_{n}"): v for n, v in row.items()} for row in values])


# --- upgrade ----------------------------------------------------------------------


def upgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name == "postgresql":
        # With statistics the planner finds each row's update by its primary key; without (a store restored
        # or filled since the last autovacuum), by uq_efiln_fix_time, scanning every fix of the target.
        conn.exec_driver_sql("ANALYZE efiln_targets, efiln_fixes")
    if "state" not in _columns(conn, "efiln_targets"):
        with op.batch_alter_table("efiln_targets", recreate=_recreate(conn)) as table:
            table.add_column(sa.Column("state", sa.LargeBinary, nullable=True))
    if "filter_state" in _columns(conn, "efiln_targets"):
        _pack_targets(conn)
        with op.batch_alter_table("efiln_targets", recreate=_recreate(conn)) as table:
            table.drop_column("filter_state")
    if "packed_state" in _columns(conn, "efiln_fixes"):
        _complete_fixes(conn)
        with op.batch_alter_table("efiln_fixes", recreate=_recreate(conn)) as table:
            table.drop_column("state")
            table.alter_column("packed_state", new_column_name="state", existing_type=sa.LargeBinary)


def _columns(conn: Connection, table: str) -> set[str]:
    return {c["name"] for c in sa.inspect(conn).get_columns(table)}


def _recreate(conn: Connection) -> Literal["auto", "never"]:
    """SQLite: ALTER TABLE in place (3.35 drops a column, 3.25 renames one). Copying efiln_targets to a new
    table would drop the table the fixes' foreign key names, which SQLite refuses with foreign keys on."""
    if conn.dialect.name != "sqlite":
        return "auto"
    if sqlite3.sqlite_version_info < (3, 35, 0):
        raise RuntimeError(
            f"revision 0005 needs SQLite 3.35 or newer (ALTER TABLE DROP COLUMN), not {sqlite3.sqlite_version}"
        )
    return "never"


def _pack_targets(conn: Connection) -> None:
    query = sa.select(targets.c.id, targets.c.filter_state, targets.c.last_filtered, targets.c.last_raw)
    for rows in _chunks(conn, query, [targets.c.id]):
        values = []
        for row in rows:
            packed = None if row["filter_state"] is None else state_from_json(row["filter_state"]).to_bytes()
            last_filtered, last_raw = _complete_newest(row["last_filtered"]), _complete_newest(row["last_raw"])
            values.append({"id": row["id"], "state": packed, "last_filtered": last_filtered, "last_raw": last_raw})
        _update(conn, targets, ["id"], values)


def _complete_newest(text: str | None) -> str | None:
    """A target's newest fix (Fix JSON) with the cov and mode probability its row is given."""
    if text is None:
        return None
    fix = json.loads(text)
    if "cov" in fix and ("velocity" not in fix or fix.get("mode_probability") is not None):
        return text
    fix.setdefault("cov", diagonal_cov(*fix["std"]))
    if "velocity" in fix and fix.get("mode_probability") is None:  # a filtered fix
        fix["mode_probability"] = START_PROBABILITIES[1]
    return _to_json(fix)


def _complete_fixes(conn: Connection) -> None:
    c = fixes.c
    incomplete = sa.or_(
        c.cov.is_(None),
        sa.and_(c.kind == "filtered", sa.or_(c.packed_state.is_(None), c.mode_probability.is_(None))),
        sa.and_(c.kind == "raw", c.ex.is_not(None), c.noise.is_(None)),
    )
    query = sa.select(fixes).where(incomplete)
    for rows in _chunks(conn, query, [c.target_id, c.kind, c.seq]):
        _update(conn, fixes, ["target_id", "kind", "seq"], [_completed(row) for row in rows])


def _completed(row: dict[str, Any]) -> dict[str, Any]:
    """A fix's key and its columns that may be filled in, filled in (a stored value is kept as it is)."""
    out = {name: row[name] for name in ("target_id", "kind", "seq", "cov", "mode_probability", "packed_state")}
    out |= {"noise": row["noise"], "noise_floor": row["noise_floor"]}
    if out["cov"] is None:
        out["cov"] = _to_json(diagonal_cov(row["sx"], row["sy"], row["sz"]))
    if row["kind"] == "filtered":
        if out["packed_state"] is None:
            state = state_of_fix(row) if row["state"] is None else state_from_json(row["state"])
            out["packed_state"] = state.to_bytes()
        if out["mode_probability"] is None:
            out["mode_probability"] = START_PROBABILITIES[1]
    elif row["ex"] is not None and row["noise"] is None:
        out["noise"], out["noise_floor"] = NOISE, NOISE_FLOOR
    if out["packed_state"] is not None:
        out["packed_state"] = bytes(out["packed_state"])  # psycopg reads BYTEA as memoryview
    return out


# --- downgrade --------------------------------------------------------------------


def downgrade() -> None:
    conn = op.get_bind()
    with op.batch_alter_table("efiln_fixes", recreate=_recreate(conn)) as table:
        table.alter_column("state", new_column_name="packed_state", existing_type=sa.LargeBinary)
        table.add_column(sa.Column("state", sa.Text, nullable=True))
    with op.batch_alter_table("efiln_targets", recreate=_recreate(conn)) as table:
        table.add_column(sa.Column("filter_state", sa.Text, nullable=True))
    query = sa.select(targets.c.id, targets.c.state).where(targets.c.state.is_not(None))
    for rows in _chunks(conn, query, [targets.c.id]):
        states = [
            {"id": r["id"], "filter_state": state_to_json(TrackState.from_bytes(bytes(r["state"])))} for r in rows
        ]
        _update(conn, targets, ["id"], states)
    with op.batch_alter_table("efiln_targets", recreate=_recreate(conn)) as table:
        table.drop_column("state")
