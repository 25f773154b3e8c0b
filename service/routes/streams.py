"""Live streams of fixes as Server-Sent Events (FastAPI's own: keep-alive pings, no proxy buffering).

Each event is one stored fix in the track's JSON shape, its id the cursor a
reconnect (`Last-Event-ID`) resumes after: every fix after it, once, in order.
What finds new fixes, and what a stream costs, is in efiln.service.streams.
"""

from __future__ import annotations

import logging
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.routing import APIRoute
from fastapi.sse import EventSourceResponse
from starlette.requests import ClientDisconnect
from starlette.types import Message, Receive, Scope, Send

from efiln.service import streams
from efiln.service.auth import READ_KEY
from efiln.service.body import ApiError
from efiln.service.deps import RETRY_AFTER_S, SettingsDep, StoreDep, TargetId, in_store
from efiln.service.schemas import ERRORS, STORE_ERRORS, VALIDATION_ERROR

log = logging.getLogger("efiln.service")
Kind = Annotated[Literal["raw", "filtered"], Query(description="raw fixes or the filtered track")]
LastEventId = Annotated[
    str | None, Header(description="the id of the last event received: the stream resumes after it")
]
STREAM = {200: {"description": "text/event-stream: `fix` and `correction` events, `: ping` comments"}}
BUSY = {429: {"description": "every stream slot of this process is open (EFILN_MAX_STREAMS); retry later"}}


class Held:
    """A stream's response holding its slot until it ends; a send that blocks past the timeout ends it (a
    client that stopped reading must not hold the slot, nor make the stream wait on it, for ever)."""

    def __init__(self, response, hub: streams.Hub, timeout_s: float) -> None:
        self.response, self.hub, self.timeout_s = response, hub, timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def timed_send(message: Message) -> None:
            with anyio.fail_after(self.timeout_s):
                await send(message)

        try:
            await self.response(scope, receive, timed_send)
        except TimeoutError:
            log.warning("stream %s closed: a send blocked over %s s", scope.get("path"), self.timeout_s)
        except ClientDisconnect:
            pass  # how a stream ends: the client went away (it resumes with Last-Event-ID)
        finally:
            self.hub.release()


class StreamRoute(APIRoute):
    """A stream's route: a slot of the hub's first (429 when none is free), then FastAPI's own handling."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def held(request: Request):
            hub: streams.Hub = request.app.state.streams
            if not hub.acquire():
                raise ApiError(429, f"all {hub.max_streams} streams of this process are open", BUSY_RETRY)
            try:
                response = await handler(request)
            except BaseException:
                hub.release()
                raise
            return Held(response, hub, request.app.state.settings.stream_send_timeout_s)

        return held


BUSY_RETRY = {"Retry-After": RETRY_AFTER_S}
router = APIRouter(tags=["streams"], responses=VALIDATION_ERROR, route_class=StreamRoute)


def resume_cursor(after: int, last_event_id: str | None) -> int:
    """Where a target's stream starts: after Last-Event-ID when the client sends one, else after `after`."""
    if last_event_id is None:
        return after
    if not last_event_id.strip().isdigit() or int(last_event_id) > 2**63 - 1:
        raise ApiError(422, f"Last-Event-ID {last_event_id[:40]!r}: expected a cursor, a whole number >= 0")
    return int(last_event_id)


async def target_start(
    target_id: TargetId,
    store: StoreDep,
    kind: Kind = "filtered",
    after: Annotated[int, Query(ge=0, le=2**63 - 1, description="start after this cursor (0: the whole track)")] = 0,
    last_event_id: LastEventId = None,
) -> int:
    """The cursor a target's stream starts after, the target checked as the track route checks it (404)."""
    cursor = resume_cursor(after, last_event_id)
    await in_store(store.track, target_id, kind, cursor, None, None, 1)
    return cursor


async def all_start(store: StoreDep, last_event_id: LastEventId = None) -> dict[str, int]:
    """Where the every-target stream starts: the cursors its Last-Event-ID names, else every target's now."""
    if last_event_id is None:
        return await in_store(store.cursors)
    start = streams.parse_vector(last_event_id)
    if start is None:
        raise ApiError(422, "Last-Event-ID: expected the every-target stream's id, 'target=cursor,...'")
    return start


@router.get(
    "/v1/targets/{target_id}/stream",
    response_class=EventSourceResponse,
    responses=STREAM | BUSY | {404: ERRORS[404]} | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def target_stream(
    request: Request,
    target_id: TargetId,
    settings: SettingsDep,
    start: Annotated[int, Depends(target_start)],
    kind: Kind = "filtered",
):
    """One target's fixes after the cursor (Last-Event-ID, else `after`), then each one as it is stored."""
    async for item in streams.target_stream(request.app.state.streams, settings, target_id, kind, start):
        yield item


@router.get(
    "/v1/targets/stream",
    response_class=EventSourceResponse,
    responses=STREAM | BUSY | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def every_stream(
    request: Request,
    settings: SettingsDep,
    start: Annotated[dict[str, int], Depends(all_start)],
    kind: Kind = "filtered",
):
    """Every target's new fixes (from now, or after the cursors of Last-Event-ID), each with its target_id."""
    async for item in streams.all_stream(request.app.state.streams, settings, kind, start):
        yield item
