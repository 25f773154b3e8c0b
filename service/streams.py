"""Live streams of stored fixes (Server-Sent Events): what is new, found without a connection per stream.

One `Hub` per process knows every target's last_seq (the store's cursor). It
learns it two ways: ingest on this replica tells it after each commit (so a
stream here sees the fix at once), and while any stream is open one task
polls `Store.cursors()` every stream_poll_s (so a fix committed by another
replica on the same PostgreSQL arrives too). A stream reads the store only
when its target's cursor moved past what it has read, a page at a time, and
yields each fix as it goes: an idle stream costs no query and holds no
connection, a busy one holds one page.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import orjson
from fastapi.sse import ServerSentEvent
from starlette.concurrency import run_in_threadpool

from efiln.service.fixes import Fix, answers
from efiln.service.settings import Settings
from efiln.service.store import Store, StoreUnavailable, UnknownTarget

log = logging.getLogger("efiln.service")
PAGE = 1000  # fixes read at a time: a stream holds at most one page


class Hub:
    """This process's streams: the targets' cursors as last seen, a wake-up for the streams, the slots."""

    def __init__(self, store: Store, poll_s: float, max_streams: int) -> None:
        self.store, self.poll_s, self.max_streams = store, poll_s, max_streams
        self.open = 0
        self._cursors: dict[str, int] = {}
        self._moved = asyncio.Event()
        self._poller: asyncio.Task | None = None

    def cursor(self, target_id: str) -> int:
        return self._cursors.get(target_id, 0)

    def cursors(self) -> dict[str, int]:
        return dict(self._cursors)

    def committed(self, target_id: str, last_seq: int) -> None:
        """A commit of this process: the target's cursor is at least last_seq; wake the streams."""
        if last_seq > self._cursors.get(target_id, 0):
            self._cursors[target_id] = last_seq
            self._wake()

    def _wake(self) -> None:
        # A fresh event per change: a stream that took the old one before its read is woken, never missed.
        moved, self._moved = self._moved, asyncio.Event()
        moved.set()

    def moved(self) -> asyncio.Event:
        """The event the next change sets; take it before reading, so a commit during the read wakes."""
        return self._moved

    def acquire(self) -> bool:
        """A slot for one more stream (False: all max_streams are open); starts the poller with the first."""
        if self.open >= self.max_streams:
            return False
        self.open += 1
        if self._poller is None or self._poller.done():
            self._poller = asyncio.get_running_loop().create_task(self._poll())
        return True

    def release(self) -> None:
        self.open -= 1

    async def _poll(self) -> None:
        """Every poll_s while a stream is open: every target's cursor from the store (other replicas' commits)."""
        down = False
        while self.open > 0:
            try:
                found = await run_in_threadpool(self.store.cursors)
            except StoreUnavailable:
                if not down:  # once per outage: the streams end on their own reads
                    log.warning("streams: the store is unavailable; polling on")
                down = True
            else:
                down = False
                changed = False
                for target_id, seq in found.items():
                    if seq > self._cursors.get(target_id, 0):
                        self._cursors[target_id], changed = seq, True
                if changed:
                    self._wake()
            await asyncio.sleep(self.poll_s)

    async def stop(self) -> None:
        if self._poller is not None:
            self._poller.cancel()
            try:
                await self._poller
            except (asyncio.CancelledError, Exception):
                pass  # stopping: how the task ended no longer matters


@dataclass
class Position:
    """Where a stream stands on one target: its cursor (the newest seq sent), the hub's cursor when it last
    read (a read is due only past it) and the newest t sent (a filtered fix at or before it is a correction)."""

    after: int
    read_at: int = -1
    newest_t: float = field(default=-math.inf)


def event(answer: dict, fix: Fix, position: Position, kind: str, event_id: str) -> ServerSentEvent:
    """One fix as its event: `correction` for a filtered fix that a rerun stored at or before a t already
    sent (it replaces what the client holds from its t on), `fix` otherwise."""
    correction = kind == "filtered" and fix.t <= position.newest_t
    position.newest_t = max(position.newest_t, fix.t)
    return ServerSentEvent(
        raw_data=orjson.dumps(answer, option=orjson.OPT_SERIALIZE_NUMPY).decode(),
        event="correction" if correction else "fix",
        id=event_id,
    )


async def pages(store: Store, target_id: str, kind: str, position: Position) -> AsyncIterator[list[Fix]]:
    """The target's fixes after the position's cursor, a page at a time, off the event loop."""
    while True:
        page, cursor = await run_in_threadpool(store.track, target_id, kind, position.after, None, None, PAGE)
        if page:
            yield page
        if len(page) < PAGE:
            return
        position.after = cursor


def due(hub: Hub, target_id: str, position: Position) -> int | None:
    """The hub's cursor of the target if a read is due (it moved past the position's last read), else None."""
    now = hub.cursor(target_id)
    return now if now != position.read_at else None


async def target_stream(
    hub: Hub, settings: Settings, target_id: str, kind: str, after: int
) -> AsyncIterator[ServerSentEvent]:
    """One target's fixes of `kind` after cursor `after`, then each new one as it is stored; ids: the seq."""
    position = Position(after)
    try:
        while True:
            moved = hub.moved()
            now = due(hub, target_id, position)
            if now is not None:
                position.read_at = now  # before the read: a commit during it moves the hub past this
                async for page in pages(hub.store, target_id, kind, position):
                    for fix, answer in zip(page, answers(page, settings), strict=True):
                        yield event(answer, fix, position, kind, str(fix.seq))
                        position.after = fix.seq
            await moved.wait()
    except (StoreUnavailable, UnknownTarget) as exc:
        # The answer has begun: the stream ends, and the client's reconnect (Last-Event-ID) gets the 503.
        log.warning("stream of %s ended: %s", target_id, exc)


def vector(positions: dict[str, Position]) -> str:
    """The all-targets stream's id: every target's cursor, 'id=seq,...' ('=' and ',' are in no target id)."""
    return ",".join(f"{target_id}={p.after}" for target_id, p in sorted(positions.items()))


def parse_vector(text: str) -> dict[str, int] | None:
    """An all-targets id back to cursors; None if it is not one."""
    out: dict[str, int] = {}
    for item in filter(None, text.split(",")):
        name, sep, seq = item.rpartition("=")
        if not (sep and name and seq.isdigit()) or int(seq) > 2**63 - 1:
            return None
        out[name] = int(seq)
    return out


async def all_stream(hub: Hub, settings: Settings, kind: str, start: dict[str, int]) -> AsyncIterator[ServerSentEvent]:
    """Every target's new fixes of `kind` (each answer with its target_id); targets not in `start` from
    their first fix. Ids: every target's cursor (`vector`), so a reconnect resumes each exactly."""
    positions = {target_id: Position(seq) for target_id, seq in start.items()}
    try:
        while True:
            moved = hub.moved()
            for target_id in sorted(set(hub.cursors()) | set(positions)):
                position = positions.setdefault(target_id, Position(0))
                now = due(hub, target_id, position)
                if now is None:
                    continue
                position.read_at = now
                async for page in pages(hub.store, target_id, kind, position):
                    for fix, answer in zip(page, answers(page, settings), strict=True):
                        position.after = fix.seq
                        yield event({"target_id": target_id, **answer}, fix, position, kind, vector(positions))
            await moved.wait()
    except StoreUnavailable as exc:
        log.warning("stream of every target ended: %s", exc)
