"""Targets and tracks: vehicles post timestamped readings, ground stations poll.

Ingest (efiln.service.ingest) localizes a batch, plans it onto the target's
track and commits it in one transaction (raw fixes, filtered fixes, filter
state); 201 comes only after the commit. Polling is cheap: the latest fix and
the target list are kept on the target's row, tracks are read by cursor.
"""

from __future__ import annotations

import asyncio
import time
import weakref
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response

from efiln.service import body, ingest, pipeline, tracks
from efiln.service.auth import READ_KEY, require_write_key
from efiln.service.body import ApiError, answer
from efiln.service.deps import (
    TARGET_ID,
    TARGET_ID_RULE,
    ModelResolver,
    RegistryDep,
    SettingsDep,
    StoreDep,
    TargetId,
    TrackKind,
    in_store,
    localizers,
    store_faults,
)
from efiln.service.fixes import answers
from efiln.service.schemas import (
    ERRORS,
    STORE_ERRORS,
    VALIDATION_ERROR,
    ErrorBody,
    Fix,
    IngestRequest,
    IngestResponse,
    TargetList,
    Track,
    request_body,
)

router = APIRouter(tags=["targets"], responses=VALIDATION_ERROR)
OVER_CAPACITY = {
    429: {
        "model": ErrorBody,
        "description": "ingest is over capacity: no turn, or the target's earlier batch not committed, within "
        "EFILN_INGEST_QUEUE_S; retry after Retry-After seconds",
    }
}

# The path parameter as FastAPI writes it for the routes that declare TargetId (ingest, a PlainRoute,
# declares none).
TARGET_ID_PARAMETER = {
    "name": "target_id",
    "in": "path",
    "required": True,
    "schema": {"type": "string", "pattern": TARGET_ID.pattern, "description": TARGET_ID_RULE, "title": "Target Id"},
    "description": TARGET_ID_RULE,
}
Kind = Annotated[Literal["raw", "filtered"], Query(description="raw fixes or the filtered track")]


class Turns:
    """One ingest of a target at a time in this process, from its plan to its commit: a second batch of the
    target waits for the first and plans from what the first stored (planned from the same state, its
    commit would find the target moved, and it would be planned again)."""

    def __init__(self) -> None:
        self._locks: weakref.WeakValueDictionary[str, asyncio.Lock] = weakref.WeakValueDictionary()

    def __call__(self, target_id: str) -> asyncio.Lock:
        lock = self._locks.get(target_id)
        if lock is None:  # only the event loop's thread asks: no race
            lock = self._locks[target_id] = asyncio.Lock()
        return lock


async def ingest_fixes(request: Request) -> Response:
    """Localize and store a batch of one target's readings, and advance its track."""
    # A PlainRoute (see body.py) resolves no dependencies: what they give, read here.
    await require_write_key(request)
    target_id = request.path_params["target_id"]
    if not TARGET_ID.fullmatch(target_id):
        raise ApiError(422, f"path.target_id: {TARGET_ID_RULE}")
    raw = await pipeline.read_body(request)  # before the turn: a slow upload must not hold it
    async with request.app.state.admission.turn() as turn:  # a few batches at once; past ingest_queue_s, 429
        with store_faults():
            return await ingest.ingest(
                request, raw, target_id, ModelResolver(request), localizers(request.app.state.registry), turn
            )


router.add_api_route(
    "/v1/targets/{target_id}/fixes",
    ingest_fixes,
    methods=["POST"],
    status_code=201,
    response_model=IngestResponse,
    responses=ERRORS | STORE_ERRORS | OVER_CAPACITY,
    openapi_extra=request_body(IngestRequest) | {"parameters": [TARGET_ID_PARAMETER]},
    route_class_override=body.PlainRoute,  # FastAPI's request handling costs a share of a batch's CPU
)


@router.get("/v1/targets", response_model=TargetList, responses=STORE_ERRORS, dependencies=[READ_KEY])
async def list_targets(store: StoreDep, settings: SettingsDep):
    """Every target with its newest fix and how old it is."""
    rows = await in_store(store.list_targets)
    now = time.time()
    last = iter(answers([fix for _, _, fix in rows if fix], settings))
    summaries = [
        {"id": id_, "count": count, "last_fix": next(last) if fix else None, "age_s": now - fix.t if fix else None}
        for id_, count, fix in rows
    ]
    return answer({"targets": summaries})


@router.get(
    "/v1/targets/{target_id}/latest",
    response_model=Fix,
    responses={304: {"description": "unchanged since the ETag given in If-None-Match"}, 404: ERRORS[404]}
    | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def latest(
    target_id: TargetId, request: Request, store: StoreDep, settings: SettingsDep, kind: Kind = "filtered"
):
    """The newest fix, with an ETag: a poller sending If-None-Match gets 304 until it changes."""
    fix = await in_store(store.latest, target_id, kind)
    etag = f'"{kind}-{fix.seq}"'
    if etag in {tag.strip() for tag in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers={"ETag": etag})
    return answer(answers([fix], settings)[0], headers={"ETag": etag, "Cache-Control": "no-cache"})


@router.get(
    "/v1/targets/{target_id}/track",
    response_model=Track,
    responses={404: ERRORS[404]} | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def track(
    target_id: TargetId,
    store: StoreDep,
    settings: SettingsDep,
    registry: RegistryDep,
    kind: TrackKind = "filtered",
    after: Annotated[
        int, Query(ge=0, le=2**63 - 1, description="cursor from a previous answer's next: only newer fixes")
    ] = 0,
    start: Annotated[float | None, Query(alias="from", allow_inf_nan=False, description="earliest t, s")] = None,
    end: Annotated[float | None, Query(alias="to", allow_inf_nan=False, description="latest t, s")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000, description="most fixes in one answer")] = 1000,
):
    """A page of the track, oldest first; poll with after=next to get only what is new.

    smoothed: the page that kind=filtered would answer, each fix smoothed over the window's stored states."""
    if kind == "smoothed":
        args = (settings.track, target_id, after, start, end, limit, localizers(registry))
        fixes, cursor = await in_store(tracks.smoothed_track, store, *args)
    else:
        fixes, cursor = await in_store(store.track, target_id, kind, after, start, end, limit)
    return answer({"fixes": answers(fixes, settings), "next": cursor})
