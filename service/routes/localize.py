"""POST /v1/localize: field readings to positions, with std, residual and flags."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from efiln.service import body
from efiln.service.batcher import solve
from efiln.service.body import ApiError, answer
from efiln.service.registry import Served, UnknownModel
from efiln.service.schemas import ERRORS, VALIDATION_ERROR, LocalizeRequest, LocalizeResponse, request_body
from efiln.solver import Fixes, ReadingsError

router = APIRouter(tags=["localize"], responses=VALIDATION_ERROR, route_class=body.PlainRoute)

# Bodies up to this size (a few dozen readings) are parsed on the event
# loop and solved by batcher.solve (batched there, or in a worker thread
# past INLINE_ROWS readings). Larger ones are parsed, solved and serialized
# whole in a worker thread, a few at a time (EFILN_LOCALIZE_CONCURRENCY): the
# event loop stays free for health checks and small requests, and eight big
# bodies parsing at once would only fight over the GIL with each other's
# solvers.
INLINE_BYTES = 4096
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


@dataclass
class Job:
    """A parsed request: what to localize, and how."""

    served: Served
    fields: np.ndarray
    refine: bool
    noise: float


def parse(raw: bytes, state, request: Request) -> Job:
    payload = body.parse_json_object(raw)
    body.unknown_keys(payload, ALLOWED)
    fields = body.vectors(payload, "fields", state.settings.max_rows)
    refine = body.optional_bool(payload, "refine", True)
    noise = body.optional_noise(payload, state.settings.default_noise)
    return Job(resolve(state.registry, body.optional_model(payload), request), fields, refine, noise)


def respond(job: Job, fixes: Fixes, request: Request) -> Response:
    bad = fixes.first_unanswerable()
    if bad is not None:  # never answer null where the contract promises numbers
        raise ApiError(422, f"'fields' row {bad} has no finite answer in float64")
    request.scope["efiln.rows"] = len(job.fields)
    return answer(
        {
            "model": model_ref(job.served),
            "positions": fixes.positions,
            "residual": fixes.residual,
            "std": fixes.std,
            "in_domain": fixes.in_domain,
            "flags": fixes.flags,
        }
    )


@contextmanager
def readings_refused():
    """The Localizer's ReadingsError as the contract's 422; any other fault stays a logged 500."""
    try:
        yield
    except ReadingsError as exc:
        raise ApiError(422, f"'fields' {exc}") from None


def localize_whole(raw: bytes, state, request: Request) -> Response:
    """Parse, solve and serialize in the calling thread: for bodies too large for the event loop."""
    job = parse(raw, state, request)
    with readings_refused():
        fixes = job.served.localizer.localize(job.fields, job.refine, job.noise)
    return respond(job, fixes, request)


@router.post(
    "/v1/localize",
    response_model=LocalizeResponse,
    responses=ERRORS,
    openapi_extra=request_body(LocalizeRequest),
)
async def localize(request: Request):
    """Positions for a batch of readings; see the HTTP contract."""
    # A PlainRoute resolves no dependencies: the app's state directly.
    state = request.app.state
    raw = await body.read_body(request, state.settings.max_body_bytes)
    if len(raw) > INLINE_BYTES:
        async with state.localize_slots:
            return await run_in_threadpool(localize_whole, raw, state, request)
    job = parse(raw, state, request)
    with readings_refused():  # if a batch fails, the batcher finds whose readings they were
        fixes = await solve(state, job.served.localizer, job.fields, job.refine, job.noise)
    return respond(job, fixes, request)
