"""Ingest's admission: a few batches in the pipeline at once, the rest wait their turn briefly, then 429.

On one event loop, every ingest batch in progress puts its steps (decode, solve, plan, encode) in the
loop's queue, and a health check or a batch-1 localize that arrives waits behind all of them. So at most
`active` batches are past the door at once (ingest_active); a batch beyond them waits, costing the loop
nothing, in arrival order. The door is after the body is read (a slow upload holds no turn) and before
it is decoded. One that has waited `queue_s` (ingest_queue_s) is answered 429 with Retry-After, nothing
of it decoded or stored: a fleet over capacity gets told so within a bounded time instead of a queue
that grows without end. docs/http-api.md (Ingest), docs/benchmarks.md.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from efiln.service.body import ApiError
from efiln.service.metrics import INGEST_REFUSED, INGEST_WAITING


class Admission:
    def __init__(self, active: int, queue_s: float) -> None:
        self.queue_s = queue_s
        self._slots = asyncio.Semaphore(active)
        self._waiting = 0

    def retry_after(self) -> str:
        """Seconds a refused client should wait: the queue bound, at least 1 (Retry-After is whole seconds)."""
        return str(max(1, math.ceil(self.queue_s)))

    @asynccontextmanager
    async def turn(self) -> AsyncIterator[Turn]:
        """A place in the pipeline, waited for up to queue_s (past that, a 429 ApiError); given back at the
        end, or earlier by Turn.release()."""
        self._waiting += 1
        INGEST_WAITING.set(self._waiting)
        try:
            async with asyncio.timeout(self.queue_s):
                await self._slots.acquire()
        except TimeoutError:
            INGEST_REFUSED.inc()
            raise ApiError(
                429,
                f"ingest is over capacity: no turn within {self.queue_s} s; retry after {self.retry_after()} s",
                {"Retry-After": self.retry_after()},
            ) from None
        finally:
            self._waiting -= 1
            INGEST_WAITING.set(self._waiting)
        turn = Turn(self._slots)
        try:
            yield turn
        finally:
            turn.release()


class Turn:
    """A batch's place past the door. A batch whose commit is queued, or that waits for its target's previous
    batch to commit, releases it (`release`): waiting for the disk costs the loop nothing, and the next
    batch's work overlaps it."""

    def __init__(self, slots: asyncio.Semaphore) -> None:
        self._slots: asyncio.Semaphore | None = slots

    def release(self) -> None:
        if self._slots is not None:
            self._slots.release()
            self._slots = None
