"""Targets and tracks: vehicles post timestamped readings, ground stations poll.

Ingest localizes with the core, then hands the store one batch to write in a
single transaction (raw fixes, filtered fixes, filter state); 201 comes only
after the commit. Polling is cheap: the latest fix and the target list are
kept on the target's row, tracks are read by cursor.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Path, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from efiln.service import body
from efiln.service.auth import READ_KEY, WRITE_KEY
from efiln.service.body import ApiError, answer
from efiln.service.deps import RegistryDep, SettingsDep, StoreDep
from efiln.service.routes.localize import resolve
from efiln.service.schemas import (
    ERRORS,
    STORE_ERRORS,
    VALIDATION_ERROR,
    Fix,
    IngestRequest,
    IngestResponse,
    TargetList,
    Track,
    request_body,
)
from efiln.service.store import Reading, StoreUnavailable, UnknownTarget
from efiln.solver import ReadingsError, check_readings

router = APIRouter(tags=["targets"], responses=VALIDATION_ERROR)

TargetId = Annotated[str, Path(pattern=r"^[A-Za-z0-9._:-]{1,128}$", description="letters, digits and . _ : -")]
Kind = Annotated[Literal["raw", "filtered"], Query(description="raw fixes or the filtered track")]
RETRY_AFTER_S = "5"


async def in_store(work, *args):
    """Run a store call off the event loop; an unreachable store is a 503, never a 500."""
    try:
        return await run_in_threadpool(work, *args)
    except StoreUnavailable as exc:
        raise ApiError(503, f"the store is unavailable: {exc}", {"Retry-After": RETRY_AFTER_S}) from None
    except UnknownTarget as exc:
        raise ApiError(404, str(exc)) from None


@router.post(
    "/v1/targets/{target_id}/fixes",
    status_code=201,
    response_model=IngestResponse,
    responses=ERRORS | STORE_ERRORS,
    openapi_extra=request_body(IngestRequest),
    dependencies=[WRITE_KEY],
)
async def ingest(target_id: TargetId, request: Request, registry: RegistryDep, settings: SettingsDep, store: StoreDep):
    """Localize and store a batch of one target's readings, and advance its track."""
    payload = await body.read_json(request, settings.max_body_bytes)
    body.unknown_keys(payload, {"readings", "model", "noise"})
    times, fields = body.timed_vectors(payload, "readings", settings.max_rows, "field")
    noise = body.optional_noise(payload, settings.ingest_noise)
    try:
        check_readings(fields)
    except ReadingsError as exc:
        raise ApiError(422, f"'readings' {exc}") from None
    served = resolve(registry, body.optional_model(payload), request)

    # Time order, and one reading per time: a repeat inside the batch is skipped like a stored one.
    order = np.argsort(times, kind="stable")
    keep = np.ones(len(order), dtype=bool)
    keep[1:] = times[order][1:] != times[order][:-1]
    repeats = [{"t": float(t), "reason": "duplicate"} for t in times[order][~keep]]
    order = order[keep]
    t_sorted, m_sorted = times[order], fields[order]

    # A few batches at a time: eight concurrent ones on two cores fight over
    # the GIL (measured with the torch network then: 4,750 vs 6,280 readings/s).
    async with request.app.state.ingest_slots:
        fixes = await run_in_threadpool(served.localizer.localize, m_sorted, True, noise)
        bad = fixes.first_unanswerable()
        if bad is not None:
            raise ApiError(422, f"'readings' item {int(order[bad])} has no finite answer in float64")
        readings = [
            Reading(t, p, s, r, d, f)
            for t, p, s, r, d, f in zip(
                t_sorted.tolist(),
                fixes.positions.tolist(),
                fixes.std.tolist(),
                fixes.residual.tolist(),
                fixes.in_domain.tolist(),
                fixes.flags, strict=False,
            )
        ]

        def misfit(indices, positions):
            # Runs inside the store's transaction: raising here stores nothing.
            values = served.localizer.misfit(np.asarray(positions), m_sorted[indices])
            if not np.isfinite(values).all():  # found by fuzzing: a reading of ~1e-150 V/m
                bad = int(order[indices[int(np.argmin(np.isfinite(values)))]])
                raise ApiError(422, f"'readings' item {bad} has no finite residual in float64 at its filtered position")
            return values.tolist()

        result = await in_store(store.ingest, target_id, f"{served.name}@{served.version}", readings, misfit)
    result["skipped"] = repeats + result["skipped"]
    request.scope["efiln.rows"] = len(readings)
    return answer(result, status_code=201)


@router.get("/v1/targets", response_model=TargetList, responses=STORE_ERRORS, dependencies=[READ_KEY])
async def list_targets(store: StoreDep):
    """Every target with its newest fix and how old it is."""
    rows = await in_store(store.list_targets)
    now = time.time()
    for row in rows:
        row["age_s"] = now - row["last_fix"]["t"] if row["last_fix"] else None
    return answer({"targets": rows})


@router.get(
    "/v1/targets/{target_id}/latest",
    response_model=Fix,
    responses={304: {"description": "unchanged since the ETag given in If-None-Match"}, 404: ERRORS[404]}
    | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def latest(target_id: TargetId, request: Request, store: StoreDep, kind: Kind = "filtered"):
    """The newest fix, with an ETag: a poller sending If-None-Match gets 304 until it changes."""
    fix = await in_store(store.latest, target_id, kind)
    etag = f'"{kind}-{fix["seq"]}"'
    if etag in {tag.strip() for tag in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers={"ETag": etag})
    return answer(fix, headers={"ETag": etag, "Cache-Control": "no-cache"})


@router.get(
    "/v1/targets/{target_id}/track",
    response_model=Track,
    responses={404: ERRORS[404]} | STORE_ERRORS,
    dependencies=[READ_KEY],
)
async def track(
    target_id: TargetId,
    store: StoreDep,
    kind: Kind = "filtered",
    after: Annotated[
        int, Query(ge=0, le=2**63 - 1, description="cursor from a previous answer's next: only newer fixes")
    ] = 0,
    start: Annotated[float | None, Query(alias="from", allow_inf_nan=False, description="earliest t, s")] = None,
    end: Annotated[float | None, Query(alias="to", allow_inf_nan=False, description="latest t, s")] = None,
    limit: Annotated[int, Query(ge=1, le=10_000, description="most fixes in one answer")] = 1000,
):
    """A page of the track, oldest first; poll with after=next to get only what is new."""
    fixes, cursor = await in_store(store.track, target_id, kind, after, start, end, limit)
    return answer({"fixes": fixes, "next": cursor})
