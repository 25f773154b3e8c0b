"""POST /v1/localize: field readings to positions, with std, residual and flags."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from efiln.service import attitude_input, body, pipeline
from efiln.service.body import answer
from efiln.service.deps import resolve_model
from efiln.service.schemas import ERRORS, VALIDATION_ERROR, LocalizeRequest, LocalizeResponse, request_body
from efiln.solver import Fixes

router = APIRouter(tags=["localize"], responses=VALIDATION_ERROR, route_class=body.PlainRoute)

ALLOWED = {"fields", "model", "refine", "noise", "noise_floor", "z", "z_std", "depth", "depth_std"}
ALLOWED |= {"attitude", "attitude_q", "attitude_std", "source_scale"}


@router.post(
    "/v1/localize",
    response_model=LocalizeResponse,
    responses=ERRORS,
    openapi_extra=request_body(LocalizeRequest),
)
async def localize(request: Request):
    """Positions for a batch of readings; see the HTTP contract."""
    settings = request.app.state.settings  # a PlainRoute resolves no dependencies

    def decode(raw: bytes) -> pipeline.Job:
        payload = body.parse_json_object(raw)
        body.unknown_keys(payload, ALLOWED)
        fields = body.vectors(payload, "fields", settings.max_rows)
        refine = body.optional_bool(payload, "refine", True)
        noise = body.optional_noise(payload, settings.default_noise)
        served = resolve_model(request, body.optional_model(payload))
        site = settings.site_for(served.name)
        z, z_std = body.depth_aiding(payload, len(fields), site)
        floor = body.optional_floor(payload)
        stated = attitude_input.request_attitude(payload, len(fields))
        attitude = attitude_input.attitude_for(settings, served.name, stated)
        scale = body.source_scale(
            payload.get("source_scale"), "source_scale", len(fields), settings.source_scale_for(served.name)
        )
        return pipeline.Job(
            served,
            fields,
            refine,
            noise,
            {"site": site},
            noise_floor=floor,
            z=z,
            z_std=z_std,
            attitude=attitude,
            source_scale=scale,
        )

    def encode(job: pipeline.Job, fixes: Fixes) -> Response:
        content = {"model": pipeline.model_ref(job.served), **pipeline.outputs(fixes)}
        content["posterior_path"] = fixes.posterior  # how each answer was made (efiln.solver.POSTERIOR_PATHS)
        site = job.extra["site"]  # the served bundle's, found in decode
        if site is not None:
            content["geo"] = site.to_geodetic(fixes.positions)
        return answer(content)

    return await pipeline.localize(request, await pipeline.read_body(request), decode, encode, status=422)
