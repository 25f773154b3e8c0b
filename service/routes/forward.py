"""POST /v1/forward: positions to fields with the bundle's own layout (float64)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request

from efiln import physics
from efiln.service import body, pipeline
from efiln.service.body import ApiError, answer
from efiln.service.deps import ResolverDep, SettingsDep
from efiln.service.schemas import ERRORS, VALIDATION_ERROR, ForwardRequest, ForwardResponse, request_body

router = APIRouter(tags=["forward"], responses=VALIDATION_ERROR)


@router.post(
    "/v1/forward",
    response_model=ForwardResponse,
    responses=ERRORS,
    openapi_extra=request_body(ForwardRequest),
)
async def forward(request: Request, resolve: ResolverDep, settings: SettingsDep):
    """The field at each position by Coulomb's law (paper eq. 11-13)."""
    payload = await pipeline.read_json(request)
    body.unknown_keys(payload, {"positions", "model"})
    positions = body.vectors(payload, "positions", settings.max_rows)
    served = resolve(body.optional_model(payload))
    with np.errstate(all="ignore"):
        fields = physics.field(served.bundle.layout, positions)
    finite = np.isfinite(fields).all(axis=1)
    if not finite.all():
        raise ApiError(
            422, f"'positions' row {int(np.argmin(finite))} lies on an electrode: the field is infinite there"
        )
    request.scope["efiln.rows"] = len(positions)
    return answer({"model": pipeline.model_ref(served), "fields": fields})
