"""SQLite's group commit: one thread of the store's own commits every write queued at once.

SQLite has one writer at a time anyway: writes queue here, not in SQLite's
busy handler (which sleeps and retries). The writer thread runs each queued
write in a savepoint of one transaction and commits once, one fsync for them
all; each write's coroutine hears of its outcome only after that commit.
Under load the queue grows while a group commits, so the fsync is shared by
as many writes as arrive meanwhile. A write that raises rolls back its
savepoint alone (the others are committed); a database fault, or a failed
commit, fails every write of the group.

One thread of its own, not each writer in turn: a thread waiting on the
commit is one more that the GIL is handed to, and every write would wake
one; this thread wakes once a group, and the event loop hears of a group
once (`loop.call_soon_threadsafe`).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy.engine import Connection, Engine

from efiln.service.metrics import GROUP_COMMIT
from efiln.service.store.rows import execute
from efiln.service.store.tables import UNAVAILABLE, StoreUnavailable


@dataclass
class Write:
    """A write queued for the next group commit (its statements, run on the writer's connection), what came
    of it, and the future of the event loop `loop` that awaits it."""

    work: Callable[[Connection], Any]
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    result: Any = None
    error: BaseException | None = None


class GroupCommit:
    """The writer thread of one SQLite engine. `ready()` is called first in every group (the schema, or
    StoreUnavailable); `unavailable(exc)` turns a database fault into the StoreUnavailable to raise."""

    def __init__(
        self, engine: Engine, ready: Callable[[], None], unavailable: Callable[[Exception], StoreUnavailable]
    ) -> None:
        self.engine, self.ready, self.unavailable = engine, ready, unavailable
        self._queued: list[Write] = []
        self._queue_ready = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closing = False

    async def write(self, work: Callable[[Connection], Any]) -> Any:
        """Run `work(conn)` in the next group commit; its result once that group is committed."""
        loop = asyncio.get_running_loop()
        write = Write(work, loop, loop.create_future())
        with self._queue_ready:
            self._queued.append(write)
            self._queue_ready.notify()
            if self._thread is None or not self._thread.is_alive():
                self._start()
        return await write.future

    def stop(self) -> None:
        """Commit what is queued, then end the thread (a later write starts another)."""
        with self._queue_ready:
            thread, self._closing = self._thread, True
            self._queue_ready.notify()
        if thread is not None:
            thread.join()
        with self._queue_ready:
            if self._thread is thread:  # a write between the join and here may have started another
                self._thread = None
            self._closing = False
            if self._queued and self._thread is None:  # queued as the writer was leaving: a writer of its own
                self._start()

    def _start(self) -> None:  # holding _queue_ready
        self._thread = threading.Thread(target=self._loop, name="efiln-sqlite-writer", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            with self._queue_ready:
                while not self._queued and not self._closing:
                    self._queue_ready.wait()
                if not self._queued:
                    return
                group, self._queued = self._queued, []
            try:
                self.ready()
                self._commit(group)  # never raises: each write ends with its result or its error
                GROUP_COMMIT.observe(len(group))
            except StoreUnavailable as exc:  # the schema is out of reach: no write of the group was tried
                _fail(group, exc)
            finally:
                _answer(group)

    def _commit(self, group: list[Write]) -> None:
        committed = False
        try:
            with self.engine.connect().execution_options(write=True) as conn, conn.begin():
                for write in group:
                    if len(group) == 1:  # alone, it needs no savepoint: what it raises rolls back the whole
                        write.result = write.work(conn)
                        continue
                    # A savepoint a write, on the driver: SQLAlchemy's begin_nested holds the GIL, which
                    # the event loop waits for, many times longer.
                    execute(conn, "SAVEPOINT efiln_write", ())
                    try:
                        write.result = write.work(conn)
                    except UNAVAILABLE:
                        raise
                    except Exception as exc:  # the write's own fault: its savepoint is rolled back
                        execute(conn, "ROLLBACK TO efiln_write", ())
                        write.error = exc
                    execute(conn, "RELEASE efiln_write", ())
            committed = True
        except UNAVAILABLE as exc:  # unreachable, locked past the timeout, or the commit failed
            _fail(group, self.unavailable(exc))
        except Exception as exc:
            _fail(group, exc)
        finally:
            if not committed:  # however it ended, no write of the group is acknowledged
                _fail([w for w in group if w.error is None], RuntimeError("the group commit did not finish"))


def _fail(group: list[Write], error: BaseException) -> None:
    for write in group:
        write.result, write.error = None, error


def _answer(group: list[Write]) -> None:
    """Each write's outcome to its event loop, once a loop."""
    awaited: dict[asyncio.AbstractEventLoop, list[Write]] = {}
    for write in group:
        awaited.setdefault(write.loop, []).append(write)
    for loop, writes in awaited.items():
        try:
            loop.call_soon_threadsafe(_settle, writes)
        except RuntimeError:  # that loop is closed: nobody awaits these any more
            pass


def _settle(writes: list[Write]) -> None:
    """On the event loop: each write's outcome into its future (a cancelled one is left alone)."""
    for write in writes:
        if write.future.cancelled():
            continue
        if write.error is not None:
            write.future.set_exception(write.error)
        else:
            write.future.set_result(write.result)
