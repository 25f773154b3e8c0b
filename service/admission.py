"""Ingest's admission: a few batches in the pipeline at once, the rest wait their turn briefly, then 429.

On one event loop, every ingest batch in progress puts its steps (decode, solve, plan, encode) in the
loop's queue, and a health check or a batch-1 localize that arrives waits behind all of them. So at most
`active` batches are past the door at once (ingest_active); a batch beyond them waits, costing the loop
nothing, in arrival order. The door is after the body is read (a slow upload holds no turn) and before
it is decoded. A batch has `queue_s` (ingest_queue_s) from its arrival at the door to wait in: for its
turn, and then for its target's earlier batch to commit (`Turn.wait_for`). Past it the batch is answered
429 with Retry-After, nothing of it stored: a fleet over capacity gets told so within a bounded time
instead of a queue that grows without end. docs/http-api.md (Ingest), docs/benchmarks.md.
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

    def refused(self, why: str) -> ApiError:
        """The 429 of a batch that waited its queue_s (counted in efiln_ingest_refused)."""
        INGEST_REFUSED.inc()
        return ApiError(
            429,
            f"ingest is over capacity: {why} within {self.queue_s} s; retry after {self.retry_after()} s",
            {"Retry-After": self.retry_after()},
        )

    @asynccontextmanager
    async def turn(self) -> AsyncIterator[Turn]:
        """A place in the pipeline, waited for up to queue_s (past that, a 429 ApiError); given back at the
        end, or earlier by Turn.release()."""
        deadline = asyncio.get_running_loop().time() + self.queue_s
        self._waiting += 1
        INGEST_WAITING.set(self._waiting)
        try:
            async with asyncio.timeout_at(deadline):
                await self._slots.acquire()
        except TimeoutError:
            raise self.refused("no turn") from None
        finally:
            self._waiting -= 1
            INGEST_WAITING.set(self._waiting)
        turn = Turn(self._slots, self, deadline)
        try:
            yield turn
        finally:
            turn.release()


class Turn:
    """A batch's place past the door, and what is left of its time to wait (until `deadline`, on the loop's
    clock). A batch whose commit is queued, or that waits for its target's previous batch to commit, releases
    it (`release`): waiting for the disk costs the loop nothing, and the next batch's work overlaps it."""

    def __init__(self, slots: asyncio.Semaphore, admission: Admission, deadline: float) -> None:
        self._slots: asyncio.Semaphore | None = slots
        self.admission, self.deadline = admission, deadline

    async def wait_for(self, lock: asyncio.Lock) -> None:
        """Give the place back and take `lock` (the target's, held by its previous batch until that commits)
        by the deadline; past it, a 429 ApiError, the lock not taken. Without this bound a flood of one
        target's batches would queue here, each behind the commits of all before it."""
        self.release()
        try:
            async with asyncio.timeout_at(self.deadline):
                await lock.acquire()
        except TimeoutError:
            raise self.admission.refused("its target's earlier batches did not commit") from None

    def release(self) -> None:
        if self._slots is not None:
            self._slots.release()
            self._slots = None
