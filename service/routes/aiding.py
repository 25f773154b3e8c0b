"""A target's aiding stream: the autopilot posts attitude and depth samples, ingest reads them for
body-frame readings (efiln.service.aiding), ground stations and tests read them back."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool

from efiln.service import aiding, pipeline
from efiln.service.auth import READ_KEY, require_write_key
from efiln.service.body import answer
from efiln.service.deps import SettingsDep, StoreDep, TargetId, in_store, store_faults
from efiln.service.schemas import ERRORS, STORE_ERRORS, VALIDATION_ERROR, request_body
from efiln.service.schemas.aiding import AidingList, AidingRequest, AidingResponse

router = APIRouter(tags=["targets"], responses=VALIDATION_ERROR)


@router.post(
    "/v1/targets/{target_id}/aiding",
    status_code=201,
    response_model=AidingResponse,
    responses={code: ERRORS[code] for code in (400, 413, 422)} | STORE_ERRORS,
    openapi_extra=request_body(AidingRequest),
    dependencies=[Depends(require_write_key)],  # the write key, as ingest's
)
async def post_aiding(target_id: TargetId, request: Request, settings: SettingsDep, store: StoreDep):
    """Store a batch of the target's attitude and depth samples (all or none); 201 once committed.

    Kept for the track's reorder window and the aiding reach behind the target's newest sample; a body-frame
    reading without an attitude (or depth) of its own takes them from here at its t."""
    raw = await pipeline.read_body(request)
    large = len(raw) > settings.ingest_inline_bytes
    samples = await run_in_threadpool(aiding.decode, raw, settings) if large else aiding.decode(raw, settings)
    with store_faults():
        stored = await aiding.store_samples(store, target_id, samples, settings, off_loop=large)
    return answer({"target_id": target_id, "stored": stored}, status_code=201)


@router.get(
    "/v1/targets/{target_id}/aiding",
    response_model=AidingList,
    responses=STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def get_aiding(
    target_id: TargetId,
    store: StoreDep,
    start: Annotated[float | None, Query(alias="from", allow_inf_nan=False, description="earliest t, s")] = None,
    end: Annotated[float | None, Query(alias="to", allow_inf_nan=False, description="latest t, s")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000, description="most samples in one answer, oldest first")] = 1000,
):
    """The target's stored aiding samples from `from` to `to`, oldest first (none stored: an empty list)."""
    low, high = -float("inf") if start is None else start, float("inf") if end is None else end
    rows = await in_store(store.read_aiding, target_id, low, high, False, limit)
    return answer({"target_id": target_id, "samples": aiding.stored(rows)})
