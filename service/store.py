"""Where targets and their fixes live: SQLAlchemy Core over SQLite or PostgreSQL.

SQLite (a file, WAL journal, fsync on every commit) is the embedded default;
PostgreSQL (psycopg 3) is for deployments that share one store between
replicas. The schema is created on first contact and its version recorded.

One ingest is one transaction: the raw fixes, the filtered fixes and the
target's filter state are written together, and the caller answers 201 only
after the commit returns, so an acknowledged fix is on disk. Writers to one
target are serialized by a row lock (PostgreSQL: SELECT ... FOR UPDATE;
SQLite: BEGIN IMMEDIATE, one writer at a time), so two concurrent batches
for the same vehicle cannot both advance its filter from the same state.

Timestamps: within a target, a (kind, t) pair is unique. A reading whose t is
already stored is a duplicate (a vehicle resending a batch whose answer it
lost) and is skipped, so retries are idempotent. A reading older than the
filter's state is late: stored as a raw fix flagged "late", not filtered (the
filter does not run backwards). The cursor of a track is the fix's sequence
number within its target, so a poller sees every new fix exactly once, late ones
included.
"""

from __future__ import annotations

import contextlib
import json
import logging
import operator
import threading
import time
from dataclasses import dataclass

import orjson
from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    insert,
    select,
    update,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import IntegrityError, InterfaceError, InternalError, OperationalError, ProgrammingError
from sqlalchemy.exc import TimeoutError as PoolTimeout

# Faults of the database or the way to it, not of the request: 503, retry later.
# (InternalError: e.g. a read-only standby after a failover; PoolTimeout: every
# connection busy.)
UNAVAILABLE = (OperationalError, InterfaceError, InternalError, PoolTimeout)

from efiln.tracking import ConstantVelocityFilter, FilterParams, TrackState

log = logging.getLogger("efiln.store")

SCHEMA_VERSION = 1

metadata = MetaData()

targets = Table(
    "efiln_targets",
    metadata,
    Column("id", String(128), primary_key=True),
    Column("raw_count", Integer, nullable=False),
    Column("filter_state", Text, nullable=True),  # TrackState as JSON
    Column("last_filtered", Text, nullable=True),  # the newest filtered Fix as JSON
    Column("last_raw", Text, nullable=True),  # the raw Fix with the largest t
    Column("last_seq", BigInteger, nullable=False),  # the target's newest fix of either kind
)

fixes = Table(
    "efiln_fixes",
    metadata,
    # The key is also the track's index: a page is one range of (target, kind, seq).
    Column("target_id", String(128), ForeignKey(targets.c.id), primary_key=True),
    Column("kind", String(8), primary_key=True),  # raw | filtered
    Column("seq", BigInteger, primary_key=True, autoincrement=False),  # per target, across kinds: 1, 2, 3 ...
    Column("t", Float(53), nullable=False),
    Column("x", Float(53), nullable=False),
    Column("y", Float(53), nullable=False),
    Column("z", Float(53), nullable=False),
    Column("sx", Float(53), nullable=False),
    Column("sy", Float(53), nullable=False),
    Column("sz", Float(53), nullable=False),
    Column("vx", Float(53)),
    Column("vy", Float(53)),
    Column("vz", Float(53)),
    Column("svx", Float(53)),
    Column("svy", Float(53)),
    Column("svz", Float(53)),
    Column("residual", Float(53), nullable=False),
    Column("in_domain", Boolean, nullable=False),
    Column("flags", Text, nullable=False),  # comma-separated
    Column("model", String(160), nullable=False),
    Column("received", Float(53), nullable=False),  # server clock at ingest
    UniqueConstraint("target_id", "kind", "t", name="uq_efiln_fix_time"),
)

schema_info = Table("efiln_schema", metadata, Column("version", Integer, nullable=False))


class StoreUnavailable(RuntimeError):
    """The database cannot be reached (503 with Retry-After)."""


class UnknownTarget(LookupError):
    """No fixes were ever stored for that target (404)."""


@dataclass
class Reading:
    """One localized reading on its way into the store."""

    t: float
    position: list[float]
    std: list[float]
    residual: float
    in_domain: bool
    flags: tuple[str, ...]


def fix_json(row) -> dict:
    """A stored row (a mapping of its columns) as the contract's Fix."""
    fix = {
        "seq": row["seq"],
        "t": row["t"],
        "position": [row["x"], row["y"], row["z"]],
        "std": [row["sx"], row["sy"], row["sz"]],
        "residual": row["residual"],
        "in_domain": bool(row["in_domain"]),
        "flags": row["flags"].split(",") if row["flags"] else [],
        "model": row["model"],
    }
    if row["kind"] == "filtered":
        fix["velocity"] = [row["vx"], row["vy"], row["vz"]]
        fix["velocity_std"] = [row["svx"], row["svy"], row["svz"]]
    return fix


def _sqlite_pragmas(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def on_connect(dbapi_connection, _record):
        dbapi_connection.isolation_level = None  # SQLAlchemy's "begin" event below issues BEGIN
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")  # readers never wait for the writer
        cursor.execute("PRAGMA synchronous=FULL")  # a commit is on disk before it returns
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def on_begin(conn):
        # A writer takes the write lock up front, so two writers never both
        # read a filter state and then race to write it back.
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("write") else "BEGIN")


class Store:
    def __init__(self, url: str, filter_params: FilterParams | None = None):
        self.url = url
        self.filter_params = filter_params or FilterParams()
        self.is_sqlite = url.startswith("sqlite")
        kwargs = (
            {} if self.is_sqlite else {"pool_pre_ping": True, "pool_size": 8, "connect_args": {"connect_timeout": 3}}
        )
        self.engine = create_engine(url, **kwargs)
        if self.is_sqlite:
            _sqlite_pragmas(self.engine)
        # SQLite has one writer at a time anyway; queueing writers here, not
        # in SQLite's busy handler (which sleeps and retries), keeps ingest
        # latency flat under concurrent batches.
        self._writer = threading.Lock() if self.is_sqlite else contextlib.nullcontext()
        self.schema_ready = False
        self._schema_lock = threading.Lock()
        self.last_error: str | None = None

    # -- schema and health ------------------------------------------------

    def ensure_schema(self) -> None:
        """Create the tables on first contact; raise StoreUnavailable when unreachable."""
        if self.schema_ready:
            return
        with self._schema_lock:  # one thread creates; the others find it done
            if self.schema_ready:
                return
            try:
                try:
                    self._create_schema()
                except (IntegrityError, ProgrammingError):
                    # Another replica created the tables at the same moment (a
                    # PostgreSQL catalog race): once more, now they exist.
                    self._create_schema()
            except (*UNAVAILABLE, IntegrityError, ProgrammingError) as exc:
                raise self._unavailable(exc) from None
            self.schema_ready, self.last_error = True, None

    def _create_schema(self) -> None:
        with self.engine.connect().execution_options(write=True) as conn, conn.begin():
            metadata.create_all(conn)
            version = conn.execute(select(schema_info.c.version)).scalar()
            if version is None:
                conn.execute(insert(schema_info).values(version=SCHEMA_VERSION))
            elif version > SCHEMA_VERSION:
                raise RuntimeError(f"store schema {version} is newer than this service's {SCHEMA_VERSION}")

    def _unavailable(self, exc: Exception) -> StoreUnavailable:
        self.last_error = (str(getattr(exc, "orig", exc)).strip().splitlines() or [type(exc).__name__])[0]
        log.error("store unavailable: %s", self.last_error)
        return StoreUnavailable(self.last_error)

    def healthy(self) -> bool:
        try:
            self.ensure_schema()
            with self.engine.connect() as conn:
                conn.exec_driver_sql("SELECT 1")
            self.last_error = None
            return True
        except StoreUnavailable:
            return False
        except UNAVAILABLE as exc:
            self._unavailable(exc)
            return False

    def _run(self, work, write: bool = False):
        """Run `work(conn)` in one transaction; database faults become StoreUnavailable."""
        self.ensure_schema()
        try:
            with self._writer if write else contextlib.nullcontext():
                with self.engine.connect().execution_options(write=write) as conn, conn.begin():
                    return work(conn)
        except UNAVAILABLE as exc:  # unreachable, failed over, or locked past the timeout
            raise self._unavailable(exc) from None

    # -- writes -----------------------------------------------------------

    def ingest(self, target_id: str, model: str, readings: list[Reading], misfit) -> dict:
        """Store one batch (sorted by t, no repeated t) and its filtered fixes, atomically.

        `misfit(positions)` gives the relative misfit of filtered positions
        against the batch's readings, in batch order (computed by the caller,
        which holds the physics). Returns what was stored and what was skipped.
        """
        return self._run(lambda conn: self._ingest(conn, target_id, model, readings, misfit), write=True)

    def _ingest(self, conn: Connection, target_id, model, readings, misfit) -> dict:
        dialect = postgresql if conn.dialect.name == "postgresql" else sqlite
        # Two first batches of a new target may race: whoever inserts second does nothing.
        conn.execute(dialect.insert(targets).values(id=target_id, raw_count=0, last_seq=0).on_conflict_do_nothing())
        row = conn.execute(select(targets).where(targets.c.id == target_id).with_for_update()).one()
        # The batch is time-sorted: one range query finds any time already stored.
        stored_times = set(
            conn.execute(
                select(fixes.c.t).where(
                    fixes.c.target_id == target_id,
                    fixes.c.kind == "raw",
                    fixes.c.t.between(readings[0].t, readings[-1].t),
                )
            ).scalars()
        )
        fresh = [i for i, r in enumerate(readings) if r.t not in stored_times]
        skipped = [{"t": r.t, "reason": "duplicate"} for r in readings if r.t in stored_times]

        state = TrackState.from_dict(json.loads(row.filter_state)) if row.filter_state else TrackState()
        track = ConstantVelocityFilter(self.filter_params, state)
        now = time.time()
        raw_rows, filtered_rows, estimates_at = [], [], []
        for i in fresh:
            r = readings[i]
            late = state.t is not None and r.t <= state.t
            flags = r.flags + ("late",) if late else r.flags
            raw_rows.append(_row(target_id, "raw", r.t, r.position, r.std, r.residual, r.in_domain, flags, model, now))
            if not late:
                estimates_at.append((i, track.update(r.t, r.position, r.std)))
        if estimates_at:
            residuals = misfit([i for i, _ in estimates_at], [e.position for _, e in estimates_at])
            for (i, e), residual in zip(estimates_at, residuals, strict=False):
                filtered_rows.append(
                    _row(
                        target_id,
                        "filtered",
                        e.t,
                        e.position,
                        e.std,
                        float(residual),
                        readings[i].in_domain,
                        e.flags,
                        model,
                        now,
                        e.velocity,
                        e.velocity_std,
                    )
                )
        # Sequence numbers are the target's own, handed out under its row lock.
        for seq, values in enumerate(raw_rows + filtered_rows, start=row.last_seq + 1):
            values["seq"] = seq
        _insert_fixes(conn, raw_rows + filtered_rows)
        stored = {"raw": [fix_json(r) for r in raw_rows], "filtered": [fix_json(r) for r in filtered_rows]}

        values = {"raw_count": row.raw_count + len(raw_rows), "filter_state": json.dumps(track.state.to_dict())}
        if stored["filtered"]:
            values["last_filtered"] = orjson.dumps(stored["filtered"][-1]).decode()
        newest_raw = max(stored["raw"], key=lambda f: f["t"], default=None)
        previous_raw = json.loads(row.last_raw) if row.last_raw else None
        if newest_raw and (previous_raw is None or newest_raw["t"] > previous_raw["t"]):
            values["last_raw"] = orjson.dumps(newest_raw).decode()
        values["last_seq"] = row.last_seq + len(raw_rows) + len(filtered_rows)
        conn.execute(update(targets).where(targets.c.id == target_id).values(**values))
        return {"target_id": target_id, "fixes": stored["raw"], "filtered": stored["filtered"], "skipped": skipped}

    # -- reads ------------------------------------------------------------

    def list_targets(self) -> list[dict]:
        def work(conn):
            rows = conn.execute(
                select(targets.c.id, targets.c.raw_count, targets.c.last_filtered, targets.c.last_raw).order_by(
                    targets.c.id
                )
            )
            return [
                {
                    "id": r.id,
                    "count": r.raw_count,
                    "last_fix": orjson.loads(r.last_filtered or r.last_raw)
                    if (r.last_filtered or r.last_raw)
                    else None,
                }
                for r in rows
            ]

        return self._run(work)

    def latest(self, target_id: str, kind: str) -> dict:
        """The newest fix of `kind` (its seq makes the ETag)."""

        def work(conn):
            row = conn.execute(select(targets).where(targets.c.id == target_id)).first()
            if row is None:
                raise UnknownTarget(f"no target {target_id!r}")
            text = row.last_filtered if kind == "filtered" else row.last_raw
            if text is None:
                raise UnknownTarget(f"target {target_id!r} has no {kind} fix yet")
            return orjson.loads(text)

        return self._run(work)

    def track(
        self, target_id: str, kind: str, after: int, start: float | None, end: float | None, limit: int
    ) -> tuple[list[dict], int]:
        """Fixes of `kind` stored after cursor `after`, oldest first; and the next cursor."""

        def work(conn):
            if conn.execute(select(targets.c.id).where(targets.c.id == target_id)).first() is None:
                raise UnknownTarget(f"no target {target_id!r}")
            query = select(fixes).where(fixes.c.target_id == target_id, fixes.c.kind == kind, fixes.c.seq > after)
            if start is not None:
                query = query.where(fixes.c.t >= start)
            if end is not None:
                query = query.where(fixes.c.t <= end)
            rows = conn.execute(query.order_by(fixes.c.seq).limit(limit)).mappings().all()
            return [fix_json(r) for r in rows], (rows[-1]["seq"] if rows else after)

        return self._run(work)

    def dispose(self) -> None:
        self.engine.dispose()


def _row(
    target_id, kind, t, position, std, residual, in_domain, flags, model, now, velocity=None, velocity_std=None
) -> dict:
    velocity = velocity or [None] * 3
    velocity_std = velocity_std or [None] * 3
    return {
        "target_id": target_id,
        "kind": kind,
        "t": float(t),
        "x": position[0],
        "y": position[1],
        "z": position[2],
        "sx": std[0],
        "sy": std[1],
        "sz": std[2],
        "vx": velocity[0],
        "vy": velocity[1],
        "vz": velocity[2],
        "svx": velocity_std[0],
        "svy": velocity_std[1],
        "svz": velocity_std[2],
        "residual": float(residual),
        "in_domain": bool(in_domain),
        "flags": ",".join(flags),
        "model": model,
        "received": now,
    }


FIX_COLUMNS = [column.name for column in fixes.columns]
_fix_tuple = operator.itemgetter(*FIX_COLUMNS)


def _insert_fixes(conn: Connection, rows: list[dict]) -> None:
    """One executemany at the driver with plain tuples.

    Measured: SQLAlchemy's per-row parameter processing of a compiled insert
    cost 6 ms of a 14 ms batch of 200 fixes, more than SQLite's own insert.
    """
    if not rows:
        return
    marker = "?" if conn.dialect.paramstyle == "qmark" else "%s"
    sql = f"INSERT INTO {fixes.name} ({', '.join(FIX_COLUMNS)}) VALUES ({', '.join([marker] * len(FIX_COLUMNS))})"
    conn.exec_driver_sql(sql, list(map(_fix_tuple, rows)))
