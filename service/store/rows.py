"""A fix as a row and back, and the write path's statements in the driver's own SQL.

The reads are SQLAlchemy Core. A commit's statements are built here once per
dialect and run by the driver itself (`execute`): compiled by SQLAlchemy each
time, and with its per-row parameter processing, a batch's statements cost
more than SQLite takes to run them. The fixes go in as plain tuples flattened
into multi-row inserts (`INSERT_CHUNK` rows a statement), a table's
(fixtable.py) made from its columns (`table_rows`).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import orjson
from sqlalchemy.engine import Connection
from sqlalchemy.exc import DBAPIError, OperationalError

from efiln.service.fixes import Fix
from efiln.service.fixtable import FixTable
from efiln.service.store.tables import fixes, targets

# The columns of the table, in the order the insert names them (the table's own order is the migrations').
ROW_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "vx", "vy", "vz", "svx", "svy", "svz",
    "residual", "in_domain", "flags", "model", "received", "cov", "mode_probability", "ex", "ey", "ez",
    "noise", "noise_floor", "depth", "depth_std", "state",
)  # fmt: skip
# What each kind of fix has: the insert writes NULL for the others as literals. The sqlite3 driver
# binds a None only after looking for an adapter for it, holding the GIL, at several times a float's
# cost, and most of a row's columns are None for one kind or the other.
RAW_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "residual", "in_domain", "flags", "model",
    "received", "cov", "ex", "ey", "ez", "noise", "noise_floor", "depth", "depth_std",
)  # fmt: skip
FILTERED_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "vx", "vy", "vz", "svx", "svy", "svz",
    "residual", "in_domain", "flags", "model", "received", "cov", "mode_probability", "state",
)  # fmt: skip
# A raw fix with no depth measured (most): its depth and depth_std are NULL literals too.
RAW_PLAIN_COLUMNS = tuple(c for c in RAW_COLUMNS if c not in ("depth", "depth_std"))
SHAPES = {"raw": RAW_COLUMNS, "raw_plain": RAW_PLAIN_COLUMNS, "filtered": FILTERED_COLUMNS}
KIND_OF = {"raw": "raw", "raw_plain": "raw", "filtered": "filtered"}  # a literal in the shape's row
NONE3, NONE4 = (None,) * 3, (None,) * 4
assert sorted(ROW_COLUMNS) == sorted(c.name for c in fixes.columns), "the insert must name every column"
assert [c for c in ROW_COLUMNS if c in RAW_COLUMNS] == list(RAW_COLUMNS), "in ROW_COLUMNS order"
assert [c for c in ROW_COLUMNS if c in FILTERED_COLUMNS] == list(FILTERED_COLUMNS), "in ROW_COLUMNS order"

# What a page of a track reads: not the filter's state nor the reading and its noise.
UNREAD = ("state", "ex", "ey", "ez", "noise", "noise_floor", "depth", "depth_std")
ANSWERED_COLUMNS = [c for c in fixes.columns if c.name not in UNREAD]

# Rows per insert statement. One statement of many rows, not an executemany: the driver gives up
# the GIL around every statement it steps, and a thread that must take it back from one running
# Python waits up to the switch interval, per row with executemany. A batch of 100 readings
# (200 rows) is one statement; 200 x 31 parameters stay well inside SQLite's and PostgreSQL's
# limits (32,766 and 65,535).
INSERT_CHUNK = 200


def row(target_id: str, fix: Fix, now: float) -> tuple[str, tuple]:
    """A fix as its shape (a key of SHAPES) and the values the insert binds for it, in that shape's
    columns less its kind (a literal of the shape's row).

    A raw fix has no velocity, mode probability nor state; a filtered one no reading nor stated noise (the
    raw fix at its t keeps them). The values are of the types the sqlite3 driver binds without looking for
    an adapter, holding the GIL: in_domain as 0 or 1 (a bool is looked up), the state as a bytearray
    (bytes are), and no None where the shape's row writes NULL (a raw fix with no depth)."""
    x, y, z = fix.position
    sx, sy, sz = fix.std
    cov = orjson.dumps(fix.cov).decode()
    in_domain = 1 if fix.in_domain else 0
    if fix.kind == "filtered":
        vx, vy, vz = fix.velocity
        svx, svy, svz = fix.velocity_std
        return "filtered", (
            target_id, fix.seq, fix.t, x, y, z, sx, sy, sz, vx, vy, vz, svx, svy, svz, fix.residual,
            in_domain, ",".join(fix.flags), fix.model, now, cov, fix.mode_probability, bytearray(fix.state),
        )  # fmt: skip
    ex, ey, ez = fix.reading or NONE3
    noise, floor, depth, depth_std = fix.stated or NONE4
    head = (
        target_id, fix.seq, fix.t, x, y, z, sx, sy, sz, fix.residual, in_domain, ",".join(fix.flags),
        fix.model, now, cov, ex, ey, ez, noise, floor,
    )  # fmt: skip
    if depth is None or depth != depth:  # NaN: none measured
        return "raw_plain", head
    return "raw", (*head, depth, depth_std)


def table_rows(target_id: str, table: FixTable, now: float) -> list[tuple[str, tuple]]:
    """`row` of each row of a table, from its columns' lists and its covs' JSON (table.lists, .cov_json)."""
    t, position, std, residual, in_domain, flags, *rest = table.lists()
    seqs, cov, ids = table.seqs(), table.cov_json(), table.in_domain.astype(np.int8).tolist()
    named, model = {f: ",".join(f) for f in set(flags)}, table.model
    if table.kind == "filtered":
        velocity, velocity_std, mode = rest
        assert table.state is not None, "a filtered row keeps its state"
        return [
            ("filtered", (target_id, seq, ti, x, y, z, sx, sy, sz, vx, vy, vz, svx, svy, svz, r, d, named[f], model,
                          now, c, m, bytearray(state)))
            for seq, ti, (x, y, z), (sx, sy, sz), (vx, vy, vz), (svx, svy, svz), r, d, f, c, m, state in zip(
                seqs, t, position, std, velocity, velocity_std, residual, ids, flags, cov, mode, table.state,
                strict=True,
            )
        ]  # fmt: skip
    reading, stated = rest
    out: list[tuple[str, tuple]] = []
    for seq, ti, (x, y, z), (sx, sy, sz), r, d, f, c, (ex, ey, ez), (noise, floor, depth, depth_std) in zip(
        seqs, t, position, std, residual, ids, flags, cov, reading, stated, strict=True
    ):
        head = (target_id, seq, ti, x, y, z, sx, sy, sz, r, d, named[f], model, now, c, ex, ey, ez, noise, floor)
        out.append(("raw_plain", head) if depth != depth else ("raw", (*head, depth, depth_std)))  # NaN: none
    return out


def fix(row) -> Fix:
    """A stored row (a mapping of some or all of its columns) as a Fix."""
    filtered = row["kind"] == "filtered"
    ex, state = row.get("ex"), row.get("state")
    return Fix(
        kind=row["kind"],
        seq=row["seq"],
        t=row["t"],
        position=[row["x"], row["y"], row["z"]],
        std=[row["sx"], row["sy"], row["sz"]],
        residual=row["residual"],
        in_domain=bool(row["in_domain"]),
        flags=tuple(row["flags"].split(",")) if row["flags"] else (),
        model=row["model"],
        velocity=[row["vx"], row["vy"], row["vz"]] if filtered else None,
        velocity_std=[row["svx"], row["svy"], row["svz"]] if filtered else None,
        cov=orjson.loads(row["cov"]),
        mode_probability=row["mode_probability"],
        reading=None if ex is None else [ex, row["ey"], row["ez"]],
        state=None if state is None else bytes(state),  # psycopg hands BYTEA as memoryview
        stated=None if ex is None else [row["noise"], row["noise_floor"], *_depth(row)],
    )


def _depth(row) -> list[float]:
    depth = row["depth"]
    return [math.nan, math.nan] if depth is None else [depth, row["depth_std"]]


def stored_fix(text: str | None) -> Fix | None:
    """The newest fix a target's row keeps, as JSON."""
    return Fix.from_json(orjson.loads(text)) if text else None


@dataclass(frozen=True)
class DriverSql:
    """The write path's statements, with the driver's parameter markers."""

    new_target: str
    read_target: str
    taken_times: str
    update_target: str
    rows: tuple[tuple[str, str], ...]  # (shape, its row "(?, ?, NULL, ...)" in ROW_COLUMNS order) for SHAPES
    insert_into: str

    @functools.lru_cache(maxsize=64)  # noqa: B019 (two instances; a fleet's batches repeat a few sizes)
    def insert_fixes(self, runs: tuple[tuple[str, int], ...]) -> str:
        """The insert of runs of (shape, count) rows, their values flattened as `row` lays each out."""
        by_shape = dict(self.rows)
        return self.insert_into + ", ".join(", ".join([by_shape[shape]] * count) for shape, count in runs)

    def inserts(self, target_id: str, parts: Sequence[Sequence[Fix]], now: float) -> list[tuple[str, tuple]]:
        """The statements and values that insert the fixes of `parts` in order, INSERT_CHUNK rows a statement."""
        rows: list[tuple[str, Sequence]] = []
        for part in parts:
            if isinstance(part, FixTable):
                rows += table_rows(target_id, part, now)
            else:
                rows += [row(target_id, f, now) for f in part]
        out = []
        for start in range(0, len(rows), INSERT_CHUNK):
            chunk = rows[start : start + INSERT_CHUNK]
            # the statement: each row's template (its shape), run by run of one shape
            runs = tuple((shape, len(list(group))) for shape, group in itertools.groupby(shape for shape, _ in chunk))
            out.append((self.insert_fixes(runs), tuple(itertools.chain.from_iterable(v for _, v in chunk))))
        return out


@functools.cache
def driver_sql(paramstyle: str, postgresql: bool) -> DriverSql:
    """The statements in the driver's own SQL (both dialects take ON CONFLICT)."""

    def marked(text: str) -> str:
        return text if paramstyle == "qmark" else text.replace("?", "%s")

    def shape_row(shape: str) -> str:
        # The kind is the shape's, a literal; in_domain comes as 0 or 1 (see `row`), a boolean to PostgreSQL.
        marker = {"kind": f"'{KIND_OF[shape]}'"} | ({"in_domain": "(? <> 0)"} if postgresql else {})
        columns = SHAPES[shape]
        return marked(f"({', '.join(marker.get(c, '?') if c in columns else 'NULL' for c in ROW_COLUMNS)})")

    t, f = targets.name, fixes.name
    return DriverSql(
        marked(f"INSERT INTO {t} (id, raw_count, last_seq) VALUES (?, 0, 0) ON CONFLICT (id) DO NOTHING"),
        marked(f"SELECT state, last_seq FROM {t} WHERE id = ?"),
        marked(f"SELECT t FROM {f} WHERE target_id = ? AND kind = 'raw' AND t BETWEEN ? AND ?"),
        # Only from the last_seq the batch was made from. The newest raw fix replaces the row's own
        # unless a raw fix as new is stored (the index finds the target's largest raw t at once).
        marked(
            f"UPDATE {t} SET raw_count = raw_count + ?, state = ?, last_filtered = COALESCE(?, last_filtered), "
            f"last_raw = CASE WHEN (SELECT MAX(t) FROM {f} WHERE target_id = ? AND kind = 'raw') >= ? "
            "THEN last_raw ELSE COALESCE(?, last_raw) END, last_seq = ? WHERE id = ? AND last_seq = ?"
        ),
        tuple((shape, shape_row(shape)) for shape in SHAPES),
        f"INSERT INTO {f} ({', '.join(ROW_COLUMNS)}) VALUES ",
    )


def execute(conn: Connection, statement: str, values: tuple):
    """One of `driver_sql`'s statements, run by the driver itself in the connection's transaction; its
    cursor (even `exec_driver_sql` adds its result handling to every statement). The driver's errors
    are raised as SQLAlchemy's (an OperationalError is still a 503)."""
    dbapi, driver = conn.dialect.loaded_dbapi, conn.connection.driver_connection
    if driver is None:  # invalidated: the database went away
        raise OperationalError(statement, values, ConnectionError("the connection was invalidated"))
    try:
        return driver.execute(statement, values)
    except dbapi.Error as exc:
        raise DBAPIError.instance(statement, values, exc, dbapi.Error, dialect=conn.dialect) from None
