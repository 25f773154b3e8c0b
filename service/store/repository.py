"""The store: targets and their fixes, as rows, over SQLite or PostgreSQL.

What a write holds is decided by its caller; the store reads rows (`head`,
`since`, the tracks) and commits a `Batch` whole, in one transaction: its
raw and filtered fixes, the target's new filter state, and the filtered fixes
it replaces. A commit names the target's last_seq its batch was made from
(`expected`) and writes nothing if that moved (TargetMoved): two writers of
one target, in this process or another, never both advance it from the same
stored state. On PostgreSQL the commit's UPDATE takes the target's row lock,
so a second writer waits for the first and then finds last_seq moved; on
SQLite every write goes through the one writer thread (writer.py). A commit
returns only after the transaction is committed, so whatever it returns is
on disk.

Sequence numbers are the target's own, across kinds: a commit hands out
expected + 1, + 2, ... in the batch's order (raw, then filtered), so a
poller's cursor sees every new fix once, replacing ones included.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import anyio
import orjson
from sqlalchemy import create_engine, delete, event, select
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import IntegrityError, ProgrammingError

from efiln.service import migrate
from efiln.service.fixes import Fix
from efiln.service.fixtable import last, newest, number
from efiln.service.store import aiding, rows
from efiln.service.store.heads import LIMIT, Heads
from efiln.service.store.tables import UNAVAILABLE, StoreUnavailable, TargetMoved, UnknownTarget, fixes, targets
from efiln.service.store.writer import GroupCommit

log = logging.getLogger("efiln.store")


@dataclass(frozen=True)
class Head:
    """What a write to a target starts from: its last_seq (0: not stored), its filter state (None: none
    yet), and which of a span of times its raw fixes already hold."""

    last_seq: int
    state: bytes | None
    taken: frozenset[float]


@dataclass(frozen=True)
class Since:
    """A target's stored track from a time on: the filtered fix just before it (its t, -inf where there is
    none, and state), and every raw fix after that one, in time order."""

    after: float
    state: bytes | None
    raw: list[Fix]


@dataclass
class Batch:
    """One commit to a target: raw and filtered fixes (in time order each; their seq is handed out by the
    commit) and the target's filter state after them. replace_after: the stored filtered fixes after this
    t are deleted first (-inf: all of them; None: none)."""

    target_id: str
    raw: Sequence[Fix]  # a list, or a FixTable (an all-new batch's)
    filtered: Sequence[Fix]
    state: bytes
    replace_after: float | None = None
    last_seq: int = 0  # once committed: the seq of its newest fix (the target's last_seq)
    state_t: float | None = None  # the filter state's time (None: not told, or no state)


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
        # A writer takes the write lock up front (the migration too), so no two writers interleave.
        rows.execute(conn, "BEGIN IMMEDIATE" if conn.get_execution_options().get("write") else "BEGIN", ())


class Store:
    def __init__(self, url: str, migrate: bool = True, sole_writer: bool = False):
        self.url = url
        self.migrate = migrate
        self.is_sqlite = url.startswith("sqlite")
        kwargs = (
            {} if self.is_sqlite else {"pool_pre_ping": True, "pool_size": 8, "connect_args": {"connect_timeout": 3}}
        )
        self.engine = create_engine(url, **kwargs)
        if self.is_sqlite:
            _sqlite_pragmas(self.engine)
        self.sql = rows.driver_sql(self.engine.dialect.paramstyle, not self.is_sqlite)
        self._writer = GroupCommit(self.engine, self.ensure_schema, self._unavailable) if self.is_sqlite else None
        # The only process writing it (one worker) keeps the heads it writes; PostgreSQL is shared by replicas.
        self.heads = Heads(LIMIT if sole_writer and self.is_sqlite else 0)
        self.schema_ready = False
        self._schema_lock = threading.Lock()
        self.last_error: str | None = None

    @property
    def local(self) -> bool:
        """Whether a read is of a local file that is ready (SQLite, its schema checked): it waits for no
        network and no writer (WAL), so a caller may read from a thread that must not wait."""
        return self.is_sqlite and self.schema_ready

    # -- schema and health ------------------------------------------------

    def ensure_schema(self) -> None:
        """Bring the schema to this code's revision on first contact (or, with `migrate` off, check that
        `efiln db upgrade` has); raise StoreUnavailable when unreachable or behind."""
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
            found, wanted = migrate.stored(conn), migrate.HEAD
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
        """Run `work(conn)` in one transaction of this thread; database faults become StoreUnavailable."""
        self.ensure_schema()
        try:
            with self.engine.connect().execution_options(write=write) as conn, conn.begin():
                return work(conn)
        except UNAVAILABLE as exc:  # unreachable, failed over, or locked past the timeout
            raise self._unavailable(exc) from None

    def dispose(self) -> None:
        if self._writer is not None:
            self._writer.stop()
        self.engine.dispose()

    # -- the write path ---------------------------------------------------

    def head(self, target_id: str, first_t: float, last_t: float) -> Head:
        """The target's last_seq and filter state, and which times from first_t to last_t its raw fixes hold
        (as this process's last commit of it left them, where it keeps them and the batch is after them)."""
        if (known := self.heads.get(target_id, first_t)) is not None:
            return Head(known.last_seq, known.state, frozenset())

        def work(conn: Connection) -> Head:
            found = rows.execute(conn, self.sql.read_target, (target_id,)).fetchone()
            if found is None:
                return Head(0, None, frozenset())
            taken = rows.execute(conn, self.sql.taken_times, (target_id, first_t, last_t))
            return Head(found[1], None if found[0] is None else bytes(found[0]), frozenset(t for (t,) in taken))

        return self._run(work)

    def since(self, target_id: str, t: float) -> Since:
        """The target's stored track from t on (see Since)."""

        def work(conn: Connection) -> Since:
            where = (fixes.c.target_id == target_id, fixes.c.kind == "filtered", fixes.c.t < t)
            before = conn.execute(
                select(fixes.c.t, fixes.c.state).where(*where).order_by(fixes.c.t.desc()).limit(1)
            ).first()
            after = -math.inf if before is None else float(before[0])  # (Row.t is the row itself, not column t)
            query = select(fixes).where(fixes.c.target_id == target_id, fixes.c.kind == "raw")
            if before is not None:
                query = query.where(fixes.c.t > after)
            found = conn.execute(query.order_by(fixes.c.t)).mappings().all()
            state = None if before is None else bytes(before[1])
            return Since(after, state, [rows.fix(r) for r in found])

        return self._run(work)

    async def commit(
        self, batch: Batch, expected: int, off_loop: bool = False, queued: Callable[[], None] | None = None
    ) -> Batch:
        """Write the batch if the target's last_seq is still `expected` (else TargetMoved, and nothing is
        written); the batch, its fixes numbered, once committed. On SQLite the write is queued for the
        writer thread from the event loop; elsewhere it runs in a worker thread. `off_loop`: the rows are
        built in a worker thread too (a large batch, which would hold the loop while they are). `queued`:
        called as the write is handed over, before waiting for it."""
        if not batch.raw and not batch.filtered:
            return batch  # nothing new: what the batch repeats is stored already
        if self._writer is None:
            handed = anyio.to_thread.run_sync(lambda: self._run(self._prepare(batch, expected), True))
        else:
            if off_loop:
                work = await anyio.to_thread.run_sync(self._prepare, batch, expected)
            else:
                work = self._prepare(batch, expected)
            handed = self._writer.write(work)
        if queued is not None:
            queued()
        try:
            await handed
        except BaseException:
            self.heads.forget(batch.target_id)  # moved by another writer, or not written: read it again
            raise
        self.heads.committed(batch.target_id, batch.last_seq, batch.state, batch.state_t)
        return batch

    def _prepare(self, batch: Batch, expected: int):
        """The commit's statements, with its fixes' sequence numbers from `expected` on; as work for a
        connection in a write transaction."""
        batch.last_seq = number(batch.filtered, number(batch.raw, expected + 1)) - 1
        inserts = self.sql.inserts(batch.target_id, (batch.raw, batch.filtered), time.time())
        newest_raw, newest_filtered = newest(batch.raw), last(batch.filtered)
        update = (
            len(batch.raw),
            bytearray(batch.state),
            None if newest_filtered is None else orjson.dumps(newest_filtered.to_json()).decode(),
            batch.target_id,
            None if newest_raw is None else newest_raw.t,
            None if newest_raw is None else orjson.dumps(newest_raw.to_json()).decode(),
            batch.last_seq,
            batch.target_id,
            expected,
        )

        def work(conn: Connection) -> None:
            if expected == 0:  # two first batches of a new target may race: whoever inserts second does nothing
                rows.execute(conn, self.sql.new_target, (batch.target_id,))
            if rows.execute(conn, self.sql.update_target, update).rowcount != 1:
                raise TargetMoved(f"target {batch.target_id!r} was written since its last_seq {expected}")
            if batch.replace_after is not None:
                gone = delete(fixes).where(fixes.c.target_id == batch.target_id, fixes.c.kind == "filtered")
                if math.isfinite(batch.replace_after):
                    gone = gone.where(fixes.c.t > batch.replace_after)
                conn.execute(gone)
            for statement, values in inserts:
                rows.execute(conn, statement, values)

        return work

    # -- aiding -----------------------------------------------------------

    async def write_aiding(
        self, target_id: str, samples: list[aiding.Sample], keep_s: float, off_loop: bool = False
    ) -> int:
        """Store a target's aiding samples and prune its older than its newest less keep_s, in one
        transaction (store.aiding); the number written, once committed. On SQLite through the writer
        thread, as a commit; `off_loop`: the rows are built in a worker thread (a large batch)."""
        if self._writer is None:
            work = aiding.writes(self.engine.dialect.name, target_id, samples, keep_s)
            return await anyio.to_thread.run_sync(lambda: self._run(work, True))
        if off_loop:
            work = await anyio.to_thread.run_sync(aiding.writes, "sqlite", target_id, samples, keep_s)
        else:
            work = aiding.writes("sqlite", target_id, samples, keep_s)
        return await self._writer.write(work)

    def read_aiding(
        self, target_id: str, start: float, end: float, neighbours: bool = False, limit: int | None = None
    ) -> list[aiding.Sample]:
        """The target's aiding samples from start to end in time order (and with `neighbours` the nearest
        of each series outside: store.aiding.reads)."""
        return self._run(aiding.reads(target_id, start, end, neighbours, limit))

    # -- reads ------------------------------------------------------------

    def list_targets(self) -> list[tuple[str, int, Fix | None]]:
        """(id, raw fixes stored, newest fix: the filtered one, the raw one before any is filtered) by id."""

        def work(conn):
            found = conn.execute(
                select(targets.c.id, targets.c.raw_count, targets.c.last_filtered, targets.c.last_raw).order_by(
                    targets.c.id
                )
            )
            return [(r.id, r.raw_count, rows.stored_fix(r.last_filtered or r.last_raw)) for r in found]

        return self._run(work)

    def cursors(self) -> dict[str, int]:
        """Every target's last_seq: what a stream polls to learn which tracks moved (one small read)."""
        return self._run(
            lambda conn: {r.id: r.last_seq for r in conn.execute(select(targets.c.id, targets.c.last_seq))}
        )

    def latest(self, target_id: str, kind: str) -> Fix:
        """The newest fix of `kind` (its seq makes the ETag)."""

        def work(conn):
            row = conn.execute(select(targets).where(targets.c.id == target_id)).first()
            if row is None:
                raise UnknownTarget(f"no target {target_id!r}")
            fix = rows.stored_fix(row.last_filtered if kind == "filtered" else row.last_raw)
            if fix is None:
                raise UnknownTarget(f"target {target_id!r} has no {kind} fix yet")
            return fix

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
            query = select(*rows.ANSWERED_COLUMNS).where(
                fixes.c.target_id == target_id, fixes.c.kind == kind, fixes.c.seq > after
            )
            if start is not None:
                query = query.where(fixes.c.t >= start)
            if end is not None:
                query = query.where(fixes.c.t <= end)
            found = conn.execute(query.order_by(fixes.c.seq).limit(limit)).mappings().all()
            return [rows.fix(r) for r in found], (found[-1]["seq"] if found else after)

        return work(conn) if conn is not None else self._run(work)

    def smoothing_window(
        self,
        target_id: str,
        after: int,
        start: float | None,
        end: float | None,
        limit: int,
        horizon_s: float,
    ) -> tuple[list[Fix], list[tuple[float, bytes]], int]:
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
            found = conn.execute(
                select(fixes.c.t, fixes.c.state)
                .where(*mine, fixes.c.kind == "filtered", fixes.c.t <= until)
                .order_by(fixes.c.t)
            )
            return page, [(t, bytes(state)) for t, state in found], cursor

        return self._run(work)
