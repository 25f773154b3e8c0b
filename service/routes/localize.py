"""POST /v1/localize: field readings to positions, with std, residual and flags."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from efiln.solver import check_readings
from service import body
from service.body import ApiError, answer
from service.deps import BatcherDep, RegistryDep, SettingsDep
from service.registry import Served, UnknownModel
from service.schemas import ERRORS, VALIDATION_ERROR, LocalizeRequest, LocalizeResponse, request_body

router = APIRouter(tags=["localize"], responses=VALIDATION_ERROR)

# Batches up to this size join the micro-batcher and are computed on the
# event loop (about a millisecond a call); larger ones run in a worker thread,
# so health checks stay prompt.
INLINE_ROWS = 64
ALLOWED = {"fields", "model", "refine", "noise"}


def resolve(registry, selector: str | None, request: Request) -> Served:
    try:
        served = registry.resolve(selector)
    except UnknownModel as exc:
        raise ApiError(404, str(exc)) from None
    request.scope["efiln.model"] = f"{served.name}@{served.version}"
    return served


def model_ref(served: Served) -> dict:
    return {"name": served.name, "version": str(served.version)}


@router.post(
    "/v1/localize",
    response_model=LocalizeResponse,
    responses=ERRORS,
    openapi_extra=request_body(LocalizeRequest),
)
async def localize(request: Request, registry: RegistryDep, settings: SettingsDep, batcher: BatcherDep):
    """Positions for a batch of readings; see the HTTP contract."""
    payload = await body.read_json(request, settings.max_body_bytes)
    body.unknown_keys(payload, ALLOWED)
    fields = body.vectors(payload, "fields", settings.max_rows)
    refine = body.optional_bool(payload, "refine", True)
    noise = body.optional_noise(payload, settings.default_noise)
    try:  # here, not in the batcher: one bad request must not fail its batch-mates
        check_readings(fields)
    except ValueError as exc:
        raise ApiError(422, f"'fields' {exc}") from None
    served = resolve(registry, body.optional_model(payload), request)
    if len(fields) <= INLINE_ROWS:
        fixes = await batcher.localize(served.localizer, fields, refine, noise)
    else:
        fixes = await run_in_threadpool(served.localizer.localize, fields, refine, noise)
    unanswerable = ~(np.isfinite(fixes.positions).all(axis=1) & np.isfinite(fixes.std).all(axis=1) & np.isfinite(fixes.residual))
    if unanswerable.any():  # never answer null where the contract promises numbers
        raise ApiError(422, f"'fields' row {int(np.argmax(unanswerable))} has no finite answer in float64")
    request.scope["efiln.rows"] = len(fields)
    result = {
        "model": model_ref(served),
        "positions": fixes.positions,
        "residual": fixes.residual,
        "std": fixes.std,
        "in_domain": fixes.in_domain,
        "flags": fixes.flags,
    }
    return answer(result)
