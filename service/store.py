"""Where targets and their fixes live: SQLAlchemy Core over SQLite or PostgreSQL.

SQLite (a file, WAL journal, fsync on every commit) is the embedded default;
PostgreSQL (psycopg 3) is for deployments that share one store between
replicas. The schema is Alembic's (migrate.py): brought up to date on first
contact, or by `efiln db upgrade` once per deployment.

The store reads and writes rows; what goes into them is decided elsewhere
(tracks.py). One ingest is one transaction: the raw fixes, the filtered
fixes and the target's filter state are written together, and the caller
answers 201 only after the commit returns, so an acknowledged fix is on
disk. Writers to one
target are serialized by a row lock (PostgreSQL: SELECT ... FOR UPDATE;
SQLite: BEGIN IMMEDIATE, one writer at a time), so two concurrent batches
for the same vehicle cannot both advance its filter from the same state. On
SQLite a stored target's batch is planned ahead, in a read transaction (WAL:
readers never wait for the writer), and the write stores it only if the
target's last_seq is still the one it was planned from; else it plans again
inside the write. The writer's transaction then runs only the statements.

Timestamps: within a target, a (kind, t) pair is unique. A reading whose t is
already stored is a duplicate (a vehicle resending a batch whose answer it
lost) and is skipped, so retries are idempotent. What a reading older than
the filter's state does is tracks.py's to decide; the store gives it, inside
the transaction, the stored state before such a reading and the raw fixes
after it (`History.rerun_from`), and replaces the filtered fixes a rerun
recomputes (delete, then insert with new sequence numbers). The cursor of a
track is the fix's sequence number within its target, so a poller sees every
new fix exactly once, late and replacing ones included.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import anyio
import orjson
from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    create_engine,
    delete,
    event,
    select,
)
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import (
    DBAPIError,
    IntegrityError,
    InterfaceError,
    InternalError,
    OperationalError,
    ProgrammingError,
)
from sqlalchemy.exc import TimeoutError as PoolTimeout

from efiln.service import migrate
from efiln.service.fixes import Fix
from efiln.service.metrics import GROUP_COMMIT

# Faults of the database or the way to it, not of the request: 503, retry later.
# (InternalError: e.g. a read-only standby after a failover; PoolTimeout: every
# connection busy.)
UNAVAILABLE = (OperationalError, InterfaceError, InternalError, PoolTimeout)

log = logging.getLogger("efiln.store")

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
    # Revision 0002: rows stored before it have none of these.
    Column("cov", Text),  # 3x3 position covariance as JSON (raw: the one the filter was fed)
    Column("mode_probability", Float(53)),  # filtered
    Column("state", Text),  # filtered: the TrackState after it, as JSON (what a rerun or the smoother starts from)
    Column("ex", Float(53)),  # raw: the reading, V/m (a rerun's residuals)
    Column("ey", Float(53)),
    Column("ez", Float(53)),
    # Revision 0003: raw, the reading's noise as stated and its measured depth (a rerun's filter input).
    Column("noise", Float(53)),
    Column("noise_floor", Float(53)),
    Column("depth", Float(53)),  # NULL: no depth measured
    Column("depth_std", Float(53)),
    # Revision 0004: filtered, the TrackState after it packed (TrackState.to_bytes); `state` is the JSON of
    # rows stored before it.
    Column("packed_state", LargeBinary),
    UniqueConstraint("target_id", "kind", "t", name="uq_efiln_fix_time"),
)

# Written once by the first migration; services from before migrations read it.
schema_info = Table("efiln_schema", metadata, Column("version", Integer, nullable=False))


class StoreUnavailable(RuntimeError):
    """The database cannot be reached (503 with Retry-After)."""


class UnknownTarget(LookupError):
    """No fixes were ever stored for that target (404)."""


@dataclass
class Batch:
    """What one ingest writes: its raw and filtered fixes (seq still 0) and the target's new filter state.

    replace_after: the stored filtered fixes after this t are deleted first (a rerun recomputed them,
    they are among `filtered`); -inf: all of them; None: none.
    """

    raw: list[Fix]
    filtered: list[Fix]
    filter_state: dict[str, Any]
    replace_after: float | None = None


@dataclass
class _Write:
    """A write queued for the writer thread's next group commit, what came of it, and who waits: a thread
    (`finished` is set once it is known) or a coroutine (its `future`, of the event loop `loop`)."""

    work: Callable[[Connection], Any]
    result: Any = None
    error: Exception | None = None
    finished: threading.Event | None = None
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future | None = None


def _settle(writes: list[_Write]) -> None:
    """On the event loop: each awaited write's outcome into its future (a cancelled one is left alone)."""
    for write in writes:
        assert write.future is not None
        if write.future.cancelled():
            continue
        if write.error is not None:
            write.future.set_exception(write.error)
        else:
            write.future.set_result(write.result)


@dataclass
class Planned:
    """A batch planned from its target's stored row, with its statements' values: the fixes' inserts, and
    the target's update, which names the last_seq planned from (no row updated: someone wrote since)."""

    batch: Batch
    inserts: list[tuple[str, tuple]]
    update: tuple


@dataclass
class Rerun:
    """Where a rerun of the filter starts: the stored filtered fix just before a time, and the raw fixes after it."""

    after: float  # t of that filtered fix (-inf: none before, the rerun starts the track)
    state: bytes | dict[str, Any] | None  # its TrackState as stored, packed or JSON (None: none before)
    raw: list[Fix]  # every stored raw fix after `after`, in time order (with cov, reading, stated noise where stored)


class History:
    """What a plan may read of its target, inside the write transaction and under the target's lock."""

    def __init__(self, conn: Connection, target_id: str, filter_state: dict | None, stored_times: set[float]):
        self.conn, self.target_id = conn, target_id
        self.filter_state = filter_state  # the newest state (None before the first batch)
        self.stored_times = stored_times  # which of the batch's times are already stored (raw)

    def rerun_from(self, t: float) -> Rerun | None:
        """The rerun for a reading at t; None when the filtered fix before t was stored with no state."""
        where = (fixes.c.target_id == self.target_id, fixes.c.kind == "filtered", fixes.c.t < t)
        before = self.conn.execute(
            select(fixes.c.t, fixes.c.state, fixes.c.packed_state).where(*where).order_by(fixes.c.t.desc()).limit(1)
        ).first()
        state = None if before is None else _state(before.packed_state, before.state)
        if before is not None and state is None:
            return None
        after = -math.inf if before is None else float(before[0])  # (Row.t is the row itself, not column t)
        query = select(fixes).where(fixes.c.target_id == self.target_id, fixes.c.kind == "raw")
        if before is not None:
            query = query.where(fixes.c.t > after)
        rows = self.conn.execute(query.order_by(fixes.c.t)).mappings().all()
        return Rerun(after, state, [_fix(r) for r in rows])


# Given what it may read of the target, the batch to write. It runs inside the
# write transaction, under the target's lock: whatever it raises stores nothing.
Plan = Callable[[History], Batch]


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
        # (on the driver itself, as the ingest's statements: exec_driver_sql costs more than the BEGIN)
        _execute(conn, "BEGIN IMMEDIATE" if conn.get_execution_options().get("write") else "BEGIN", ())


class Store:
    def __init__(self, url: str, migrate: bool = True):
        self.url = url
        self.migrate = migrate
        self.is_sqlite = url.startswith("sqlite")
        kwargs = (
            {} if self.is_sqlite else {"pool_pre_ping": True, "pool_size": 8, "connect_args": {"connect_timeout": 3}}
        )
        self.engine = create_engine(url, **kwargs)
        if self.is_sqlite:
            _sqlite_pragmas(self.engine)
        # SQLite has one writer at a time anyway: writes queue here, not in
        # SQLite's busy handler (which sleeps and retries), and one thread of
        # the store's own commits every write queued at once (`_write_loop`).
        self._queued: list[_Write] = []
        self._queue_ready = threading.Condition()
        self._writer: threading.Thread | None = None
        self._closing = False
        self.schema_ready = False
        self._schema_lock = threading.Lock()
        self.last_error: str | None = None

    # -- schema and health ------------------------------------------------

    def ensure_schema(self) -> None:
        """Bring the schema to this code's revision on first contact (or, with
        `migrate` off, check that `efiln db upgrade` has); raise StoreUnavailable
        when unreachable or behind."""
        if self.schema_ready:
            return
        with self._schema_lock:  # one thread migrates; the others find it done
            if self.schema_ready:
                return
            try:
                if self.migrate:
                    migrate.upgrade(self.engine)
                else:
                    self._check_revision()
            except (*UNAVAILABLE, IntegrityError, ProgrammingError) as exc:
                raise self._unavailable(exc) from None
            self.schema_ready, self.last_error = True, None

    def _check_revision(self) -> None:
        with self.engine.connect() as conn:
            found, wanted = migrate.current(conn), migrate.head()
        if found != wanted:
            self.last_error = f"schema at revision {found}, this code needs {wanted}: run efiln db upgrade"
            log.error("store unavailable: %s", self.last_error)
            raise StoreUnavailable(self.last_error)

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
        if write and self.is_sqlite:
            return self._write(work)
        try:
            with self.engine.connect().execution_options(write=write) as conn, conn.begin():
                return work(conn)
        except UNAVAILABLE as exc:  # unreachable, failed over, or locked past the timeout
            raise self._unavailable(exc) from None

    def _write(self, work):
        """SQLite's group commit, from a thread: `work(conn)` queued for the writer thread, which runs it in
        a savepoint of one transaction with every write queued meanwhile and commits once (one fsync for
        them all); it returns only after that commit. A write that raises rolls back its savepoint alone
        (the others are committed); a database fault, or a failed commit, fails every write of the group.
        Under load the queue grows while a group commits, so the fsync is shared by as many writes as
        arrive meanwhile."""
        mine = _Write(work, finished=threading.Event())
        self._enqueue(mine)
        mine.finished.wait()
        if mine.error is not None:
            raise mine.error
        return mine.result

    def _enqueue(self, write: _Write) -> None:
        with self._queue_ready:
            self._queued.append(write)
            self._queue_ready.notify()
            if self._writer is None or not self._writer.is_alive():
                self._start_writer()

    def _start_writer(self) -> None:  # holding _queue_ready
        self._writer = threading.Thread(target=self._write_loop, name="efiln-sqlite-writer", daemon=True)
        self._writer.start()

    def _write_loop(self) -> None:
        """The writer thread: commits what is queued, as one group, and tells each write's waiter, until
        the store is disposed (what was queued by then is committed first).

        One thread of its own, not each writer in turn: a thread waiting on the commit is one more
        that the GIL is handed to, and every write would wake one; this thread wakes once a group, and
        the event loop hears of a group once (`loop.call_soon_threadsafe`)."""
        while True:
            with self._queue_ready:
                while not self._queued and not self._closing:
                    self._queue_ready.wait()
                if not self._queued:
                    return
                group, self._queued = self._queued, []
            try:
                self.ensure_schema()
                self._commit(group)  # never raises: each write ends with its result or its error
                GROUP_COMMIT.observe(len(group))
            except StoreUnavailable as exc:  # the schema is out of reach: no write of the group was tried
                self._fail(group, exc)
            finally:
                self._answer(group)

    @staticmethod
    def _answer(group: list[_Write]) -> None:
        awaited: dict[asyncio.AbstractEventLoop, list[_Write]] = {}
        for write in group:
            if write.loop is None:
                assert write.finished is not None
                write.finished.set()
            else:
                awaited.setdefault(write.loop, []).append(write)
        for loop, writes in awaited.items():
            try:
                loop.call_soon_threadsafe(_settle, writes)
            except RuntimeError:  # that loop is closed: nobody awaits these any more
                pass

    def _stop_writer(self) -> None:
        with self._queue_ready:
            writer, self._closing = self._writer, True
            self._queue_ready.notify()
        if writer is not None:
            writer.join()
        with self._queue_ready:
            self._writer, self._closing = None, False
            if self._queued:  # queued as the writer was leaving: a writer of its own
                self._start_writer()

    def _commit(self, group: list[_Write]) -> None:
        committed = False
        try:
            with self.engine.connect().execution_options(write=True) as conn, conn.begin():
                for write in group:
                    if len(group) == 1:  # alone, it needs no savepoint: what it raises rolls back the whole
                        write.result = write.work(conn)
                        continue
                    # A savepoint a write, on the driver: SQLAlchemy's begin_nested holds the GIL, which
                    # the event loop waits for, many times longer (bench/ingest_micro.py).
                    _execute(conn, "SAVEPOINT efiln_write", ())
                    try:
                        write.result = write.work(conn)
                    except UNAVAILABLE:
                        raise
                    except Exception as exc:  # the write's own fault: its savepoint is rolled back
                        _execute(conn, "ROLLBACK TO efiln_write", ())
                        write.error = exc
                    _execute(conn, "RELEASE efiln_write", ())
            committed = True
        except UNAVAILABLE as exc:  # unreachable, locked past the timeout, or the commit failed
            self._fail(group, self._unavailable(exc))
        except Exception as exc:
            self._fail(group, exc)
        finally:
            if not committed:  # however it ended, no write of the group is acknowledged
                self._fail([w for w in group if w.error is None], RuntimeError("the group commit did not finish"))

    @staticmethod
    def _fail(group: list[_Write], error: Exception) -> None:
        for write in group:
            write.result, write.error = None, error

    # -- writes -----------------------------------------------------------

    def ingest(self, target_id: str, first_t: float, last_t: float, plan: Plan) -> Batch:
        """Write the batch that `plan` makes for one target, atomically; the fixes come back with their seq.
        `plan_ahead`, then `write`, in the calling thread (the ingest route runs the two apart)."""
        return self.write(target_id, first_t, last_t, plan, self.plan_ahead(target_id, first_t, last_t, plan))

    def plan_ahead(self, target_id: str, first_t: float, last_t: float, plan: Plan) -> Planned | None:
        """On SQLite, a stored target's batch planned in a read transaction, outside the writer's lock, with
        its rows; `write` then stores them if nobody wrote the target in between. None for a target not
        stored yet, and on PostgreSQL (its replicas write concurrently, each target under its row lock):
        `write` plans those inside the write transaction."""
        if not self.is_sqlite:
            return None

        def work(conn: Connection) -> Planned | None:
            sql = _driver_sql(conn.dialect.paramstyle, False)
            head = _execute(conn, sql.read_target, (target_id,)).fetchone()
            return None if head is None else self._plan(conn, target_id, head, first_t, last_t, plan)

        return self._run(work)

    def write(self, target_id: str, first_t: float, last_t: float, plan: Plan, ahead: Planned | None) -> Batch:
        """Store the batch planned ahead if the target's last_seq is still the one it was planned from; else
        (another writer came between, or nothing was planned ahead) plan it inside the write transaction."""
        return self._run(self._write_work(target_id, first_t, last_t, plan, ahead), write=True)

    async def write_async(
        self, target_id: str, first_t: float, last_t: float, plan: Plan, ahead: Planned | None
    ) -> Batch:
        """`write`, awaited on the event loop: on SQLite queued for the writer thread straight from the loop
        (no worker thread waits on the commit), elsewhere in a worker thread."""
        if not self.is_sqlite:
            return await anyio.to_thread.run_sync(self.write, target_id, first_t, last_t, plan, ahead)
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Batch] = loop.create_future()
        self._enqueue(_Write(self._write_work(target_id, first_t, last_t, plan, ahead), loop=loop, future=future))
        return await future

    def _write_work(self, target_id: str, first_t: float, last_t: float, plan: Plan, ahead: Planned | None):
        def work(conn: Connection) -> Batch:
            if ahead is not None and self._put(conn, target_id, ahead):
                return ahead.batch
            return self._ingest(conn, target_id, first_t, last_t, plan)

        return work

    def _ingest(self, conn: Connection, target_id: str, first_t: float, last_t: float, plan: Plan) -> Batch:
        """Plan and write a batch inside the write transaction, under the target's lock."""
        sql = _driver_sql(conn.dialect.paramstyle, conn.dialect.name == "postgresql")
        # Two first batches of a new target may race: whoever inserts second does nothing.
        _execute(conn, sql.new_target, (target_id,))
        planned = self._plan(
            conn, target_id, _execute(conn, sql.read_target, (target_id,)).fetchone(), first_t, last_t, plan
        )
        self._put(conn, target_id, planned)  # under the lock, nobody can have written the target since
        return planned.batch

    @staticmethod
    def _plan(conn: Connection, target_id: str, head, first_t: float, last_t: float, plan: Plan) -> Planned:
        """The batch `plan` makes from the target's stored row (`head`), with the values of its statements."""
        sql = _driver_sql(conn.dialect.paramstyle, conn.dialect.name == "postgresql")
        raw_count, filter_state, last_raw, last_seq = head
        # One range query finds any time of the batch already stored.
        stored_times = {t for (t,) in _execute(conn, sql.stored_times, (target_id, first_t, last_t))}
        state = _state_from_json(filter_state) if filter_state else None
        batch = plan(History(conn, target_id, state, stored_times))
        now = time.time()
        # Sequence numbers are the target's own, handed out from its stored last_seq (which the write checks).
        written = batch.raw + batch.filtered
        for seq, fix in enumerate(written, start=last_seq + 1):
            fix.seq = seq
        inserts = []
        for start in range(0, len(written), INSERT_CHUNK):
            rows = [_row(target_id, fix, now) for fix in written[start : start + INSERT_CHUNK]]
            # the statement: each row's template (its shape), run by run of one shape
            runs = tuple((shape, len(list(group))) for shape, group in itertools.groupby(shape for shape, _ in rows))
            inserts.append((sql.insert_fixes(runs), tuple(itertools.chain.from_iterable(v for _, v in rows))))

        # in time order, and a rerun reaches the newest: the last filtered one is the newest
        newest_filtered = orjson.dumps(batch.filtered[-1].to_json()).decode() if batch.filtered else None
        newest_raw = max(batch.raw, key=lambda f: f.t, default=None)
        if newest_raw and last_raw and newest_raw.t <= orjson.loads(last_raw)["t"]:
            newest_raw = None  # an older reading: the stored newest stays
        update = (
            raw_count + len(batch.raw),
            _state_json(batch.filter_state),
            newest_filtered,
            None if newest_raw is None else orjson.dumps(newest_raw.to_json()).decode(),
            last_seq + len(written),
            target_id,
            last_seq,
        )
        return Planned(batch, inserts, update)

    @staticmethod
    def _put(conn: Connection, target_id: str, planned: Planned) -> bool:
        """Write a planned batch, if the target's last_seq is still the one it was planned from (else write
        nothing and say so)."""
        sql = _driver_sql(conn.dialect.paramstyle, conn.dialect.name == "postgresql")
        if _execute(conn, sql.update_target, planned.update).rowcount != 1:
            return False
        batch = planned.batch
        if batch.replace_after is not None:
            gone = delete(fixes).where(fixes.c.target_id == target_id, fixes.c.kind == "filtered")
            if math.isfinite(batch.replace_after):
                gone = gone.where(fixes.c.t > batch.replace_after)
            conn.execute(gone)
        for statement, values in planned.inserts:
            _execute(conn, statement, values)
        return True

    # -- reads ------------------------------------------------------------

    def list_targets(self) -> list[tuple[str, int, Fix | None]]:
        """(id, raw fixes stored, newest fix: the filtered one, the raw one before any is filtered) by id."""

        def work(conn):
            rows = conn.execute(
                select(targets.c.id, targets.c.raw_count, targets.c.last_filtered, targets.c.last_raw).order_by(
                    targets.c.id
                )
            )
            return [(r.id, r.raw_count, _stored_fix(r.last_filtered or r.last_raw)) for r in rows]

        return self._run(work)

    def latest(self, target_id: str, kind: str) -> Fix:
        """The newest fix of `kind` (its seq makes the ETag)."""

        def work(conn):
            row = conn.execute(select(targets).where(targets.c.id == target_id)).first()
            if row is None:
                raise UnknownTarget(f"no target {target_id!r}")
            text = row.last_filtered if kind == "filtered" else row.last_raw
            if text is None:
                raise UnknownTarget(f"target {target_id!r} has no {kind} fix yet")
            return Fix.from_json(orjson.loads(text))

        return self._run(work)

    def track(
        self,
        target_id: str,
        kind: str,
        after: int,
        start: float | None,
        end: float | None,
        limit: int,
        conn: Connection | None = None,
    ) -> tuple[list[Fix], int]:
        """Fixes of `kind` stored after cursor `after`, oldest first; and the next cursor."""

        def work(conn):
            if conn.execute(select(targets.c.id).where(targets.c.id == target_id)).first() is None:
                raise UnknownTarget(f"no target {target_id!r}")
            query = select(*ANSWERED_COLUMNS).where(
                fixes.c.target_id == target_id, fixes.c.kind == kind, fixes.c.seq > after
            )
            if start is not None:
                query = query.where(fixes.c.t >= start)
            if end is not None:
                query = query.where(fixes.c.t <= end)
            rows = conn.execute(query.order_by(fixes.c.seq).limit(limit)).mappings().all()
            return [_fix(r) for r in rows], (rows[-1]["seq"] if rows else after)

        return work(conn) if conn is not None else self._run(work)

    def smoothing_window(
        self,
        target_id: str,
        after: int,
        start: float | None,
        end: float | None,
        limit: int,
        horizon_s: float,
    ) -> tuple[list[Fix], list[tuple[float, bytes | dict | None]], int]:
        """What a page of the smoothed track needs: the page of filtered fixes (as `track` finds them, with
        their readings), the stored states (t, state) of every filtered fix from the page's earliest t
        to horizon_s past its latest, not past `end`, in time order; and the next cursor."""

        def work(conn):
            page, cursor = self.track(target_id, "filtered", after, start, end, limit, conn)
            if not page:
                return [], [], cursor
            first, last = min(f.t for f in page), max(f.t for f in page)
            until = last + horizon_s if end is None else min(end, last + horizon_s)
            mine = (fixes.c.target_id == target_id, fixes.c.t >= first)
            readings = conn.execute(
                select(fixes.c.t, fixes.c.ex, fixes.c.ey, fixes.c.ez).where(
                    *mine, fixes.c.kind == "raw", fixes.c.t <= last
                )
            )
            by_t = {t: [ex, ey, ez] for t, ex, ey, ez in readings if ex is not None}
            for fix in page:
                fix.reading = by_t.get(fix.t)
            rows = conn.execute(
                select(fixes.c.t, fixes.c.packed_state, fixes.c.state)
                .where(*mine, fixes.c.kind == "filtered", fixes.c.t <= until)
                .order_by(fixes.c.t)
            )
            states = [(t, _state(packed, state)) for t, packed, state in rows]
            return page, states, cursor

        return self._run(work)

    def dispose(self) -> None:
        self._stop_writer()
        self.engine.dispose()


def _stored_fix(text: str | None) -> Fix | None:
    return Fix.from_json(orjson.loads(text)) if text else None


def _state(packed: bytes | None, text: str | None) -> bytes | dict | None:
    """A filtered row's state as stored: packed (revision 0004), else JSON (before it), else none."""
    if packed is not None:
        return bytes(packed)  # psycopg hands BYTEA as memoryview
    return None if text is None else orjson.loads(text)


# The columns of the table, in the order the insert names them (the table's own order is the migrations').
ROW_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "vx", "vy", "vz", "svx", "svy", "svz",
    "residual", "in_domain", "flags", "model", "received", "cov", "mode_probability", "state", "ex", "ey", "ez",
    "noise", "noise_floor", "depth", "depth_std", "packed_state",
)  # fmt: skip
# What each kind of fix has: the insert writes NULL for the others as literals. The sqlite3 driver
# binds a None only after looking for an adapter for it, holding the GIL, at several times a float's
# cost, and most of a row's columns are None for one kind or the other (bench/gil_convoy.py).
RAW_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "residual", "in_domain", "flags", "model",
    "received", "cov", "ex", "ey", "ez", "noise", "noise_floor", "depth", "depth_std",
)  # fmt: skip
FILTERED_COLUMNS = (
    "target_id", "kind", "seq", "t", "x", "y", "z", "sx", "sy", "sz", "vx", "vy", "vz", "svx", "svy", "svz",
    "residual", "in_domain", "flags", "model", "received", "cov", "mode_probability", "packed_state",
)  # fmt: skip
# A raw fix with no depth measured (most): its depth and depth_std are NULL literals too.
RAW_PLAIN_COLUMNS = tuple(c for c in RAW_COLUMNS if c not in ("depth", "depth_std"))
SHAPES = {"raw": RAW_COLUMNS, "raw_plain": RAW_PLAIN_COLUMNS, "filtered": FILTERED_COLUMNS}
KIND_OF = {"raw": "raw", "raw_plain": "raw", "filtered": "filtered"}  # a literal in the shape's row
BOUND = {shape: tuple(c for c in columns if c != "kind") for shape, columns in SHAPES.items()}  # `_row`'s values
NONE3, NONE4 = (None,) * 3, (None,) * 4


def _row(target_id: str, fix: Fix, now: float) -> tuple[str, tuple]:
    """A fix as its shape (a key of SHAPES) and the values the batch's insert (`_driver_sql`) binds for it,
    in that shape's columns (`BOUND`: its kind is a literal).

    A raw fix has no velocity, mode probability nor state; a filtered one no reading nor stated noise (the
    raw fix at its t keeps them), and its state is packed (a JSON state is only read: from rows stored
    before revision 0004). The values are of the types the sqlite3 driver binds without looking for an
    adapter, holding the GIL (bench/gil_convoy.py): in_domain as 0 or 1 (a bool is looked up), the state
    as a bytearray (bytes are), and no None where the template can write NULL (a raw fix with no depth)."""
    x, y, z = fix.position
    sx, sy, sz = fix.std
    cov = None if fix.cov is None else orjson.dumps(fix.cov).decode()
    in_domain = 1 if fix.in_domain else 0
    if fix.kind == "filtered":
        vx, vy, vz = fix.velocity
        svx, svy, svz = fix.velocity_std
        state = bytearray(fix.state) if isinstance(fix.state, bytes) else fix.state
        return "filtered", (
            target_id, fix.seq, fix.t, x, y, z, sx, sy, sz, vx, vy, vz, svx, svy, svz, fix.residual,
            in_domain, ",".join(fix.flags), fix.model, now, cov, fix.mode_probability, state,
        )  # fmt: skip
    ex, ey, ez = fix.reading or NONE3
    noise, floor, depth, depth_std = fix.stated or NONE4
    head = (
        target_id, fix.seq, fix.t, x, y, z, sx, sy, sz, fix.residual, in_domain, ",".join(fix.flags),
        fix.model, now, cov, ex, ey, ez, _none_for_nan(noise), _none_for_nan(floor),
    )  # fmt: skip
    depth, depth_std = _none_for_nan(depth), _none_for_nan(depth_std)  # NaN: none measured
    if depth is None and depth_std is None:
        return "raw_plain", head
    return "raw", (*head, depth, depth_std)


def _none_for_nan(value: float | None) -> float | None:
    return None if value != value else value


def _state_json(state: dict[str, Any]) -> str:
    """A filter state as JSON that loads back exactly: orjson's (shortest round-trip floats, as repr), and
    json's where orjson wrote a null, which a None or a non-finite float both give (json writes NaN)."""
    text = orjson.dumps(state).decode()
    return json.dumps(state) if "null" in text else text


def _state_from_json(text: str) -> dict[str, Any]:
    try:
        return orjson.loads(text)
    except orjson.JSONDecodeError:  # a NaN or an Infinity, which json writes and orjson does not read
        return json.loads(text)


def _fix(row) -> Fix:
    """A stored row (a mapping of some or all of its columns) as a Fix."""
    filtered = row["kind"] == "filtered"
    cov, ex, noise = row.get("cov"), row.get("ex"), row.get("noise")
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
        cov=None if cov is None else orjson.loads(cov),
        mode_probability=row.get("mode_probability"),
        reading=None if ex is None else [ex, row["ey"], row["ez"]],
        state=_state(row.get("packed_state"), row.get("state")),
        stated=None if noise is None else [noise, row["noise_floor"], *_depth(row)],
    )


def _depth(row) -> list[float]:
    depth = row["depth"]
    return [math.nan, math.nan] if depth is None else [depth, row["depth_std"]]


assert sorted(ROW_COLUMNS) == sorted(c.name for c in fixes.columns), "the insert must name every column"
assert [c for c in ROW_COLUMNS if c in RAW_COLUMNS] == list(RAW_COLUMNS), "in ROW_COLUMNS order"
assert [c for c in ROW_COLUMNS if c in FILTERED_COLUMNS] == list(FILTERED_COLUMNS), "in ROW_COLUMNS order"
# What a page of a track reads: not the filter's state nor the reading and its noise.
UNREAD = ("state", "packed_state", "ex", "ey", "ez", "noise", "noise_floor", "depth", "depth_std")
ANSWERED_COLUMNS = [c for c in fixes.columns if c.name not in UNREAD]


# Rows per insert statement. One statement of many rows, not an executemany: the driver gives up
# the GIL around every statement it steps, and a thread that must take it back from one running
# Python waits up to the switch interval (5 ms), per row with executemany (bench/gil_convoy.py).
# A batch of 100 readings (200 rows) is one statement; 200 x 32 parameters stay well inside
# SQLite's and PostgreSQL's limits (32,766 and 65,535).
INSERT_CHUNK = 200


@dataclass(frozen=True)
class _IngestSql:
    new_target: str
    read_target: str
    stored_times: str
    update_target: str
    rows: tuple[tuple[str, str], ...]  # (shape, its row "(?, ?, NULL, ...)" in ROW_COLUMNS order) for SHAPES
    insert_into: str

    @functools.lru_cache(maxsize=64)  # noqa: B019 (two instances; a fleet's batches repeat a few sizes)
    def insert_fixes(self, runs: tuple[tuple[str, int], ...]) -> str:
        """The insert of runs of (shape, count) rows, their values flattened as `_row` lays each out."""
        row = dict(self.rows)
        return self.insert_into + ", ".join(", ".join([row[shape]] * count) for shape, count in runs)


def _execute(conn: Connection, statement: str, values: tuple):
    """One of `_driver_sql`'s statements, run by the driver itself in the connection's transaction; its
    cursor. Built and compiled by SQLAlchemy each time, a batch's statements cost more than SQLite takes
    to run them, and even `exec_driver_sql` adds its result handling to every statement. The driver's
    errors are raised as SQLAlchemy's (an OperationalError is still a 503)."""
    dbapi, driver = conn.dialect.loaded_dbapi, conn.connection.driver_connection
    if driver is None:  # invalidated: the database went away
        raise OperationalError(statement, values, ConnectionError("the connection was invalidated"))
    try:
        return driver.execute(statement, values)
    except dbapi.Error as exc:
        raise DBAPIError.instance(statement, values, exc, dbapi.Error, dialect=conn.dialect) from None


@functools.cache
def _driver_sql(paramstyle: str, postgresql: bool) -> _IngestSql:
    """An ingest's statements in the driver's own SQL (both dialects take ON CONFLICT; FOR UPDATE is
    PostgreSQL's row lock, SQLite's writer holds the whole file), with its parameter markers. The fixes
    go in as plain tuples flattened into multi-row inserts (`INSERT_CHUNK`): SQLAlchemy's per-row
    parameter processing of a compiled insert costs more than SQLite's own insert."""

    def marked(text: str) -> str:
        return text if paramstyle == "qmark" else text.replace("?", "%s")

    def row(shape: str) -> str:
        # The kind is the shape's, a literal; in_domain comes as 0 or 1 (see _row), a boolean to PostgreSQL.
        marker = {"kind": f"'{KIND_OF[shape]}'"} | ({"in_domain": "(? <> 0)"} if postgresql else {})
        columns = SHAPES[shape]
        return marked(f"({', '.join(marker.get(c, '?') if c in columns else 'NULL' for c in ROW_COLUMNS)})")

    t, f = targets.name, fixes.name
    return _IngestSql(
        marked(f"INSERT INTO {t} (id, raw_count, last_seq) VALUES (?, 0, 0) ON CONFLICT (id) DO NOTHING"),
        marked(f"SELECT raw_count, filter_state, last_raw, last_seq FROM {t} WHERE id = ?")
        + (" FOR UPDATE" if postgresql else ""),
        marked(f"SELECT t FROM {f} WHERE target_id = ? AND kind = 'raw' AND t BETWEEN ? AND ?"),
        marked(
            f"UPDATE {t} SET raw_count = ?, filter_state = ?, last_filtered = COALESCE(?, last_filtered), "
            "last_raw = COALESCE(?, last_raw), last_seq = ? WHERE id = ? AND last_seq = ?"
        ),
        tuple((shape, row(shape)) for shape in SHAPES),
        f"INSERT INTO {f} ({', '.join(ROW_COLUMNS)}) VALUES ",
    )
