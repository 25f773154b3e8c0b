"""The aiding stream's shapes: POST and GET /v1/targets/{id}/aiding (efiln.service.aiding decodes the POST
itself; these write the OpenAPI document, with the rules between fields that no one field's schema states)."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field
from pydantic.config import JsonDict

from efiln.service.schemas.openapi import MAX_ROWS, NEEDS_SITE, depth_aiding

Angles = Annotated[list[float], Field(min_length=3, max_length=3)]
AngleStd = Annotated[float, Field(ge=0)]


def _given(key: str, kind: str) -> JsonDict:
    return {"properties": {key: {"type": kind}}, "required": [key]}


ATTITUDE_GIVEN = [_given("attitude", "array"), _given("attitude_q", "array")]
# What a sample must state: an attitude, a depth, or both (a depth below the surface only where a site is).
STATES_SOMETHING: JsonDict = {
    "anyOf": [*ATTITUDE_GIVEN, _given("z", "number"), _given("depth", "number") | {NEEDS_SITE: True}]
}
SAMPLE_RULES: JsonDict = {
    "allOf": [
        depth_aiding({"type": "number"}),
        STATES_SOMETHING,
        {"not": {"required": ["attitude", "attitude_q"]}},  # one form, not both keys
        # a std only beside an attitude
        {"anyOf": [{"properties": {"attitude_std": {"type": "null"}}}, *ATTITUDE_GIVEN]},
    ]
}
NOT_ZERO: JsonDict = {"not": {"items": {"const": 0}}}


class AidingSample(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=SAMPLE_RULES)
    t: float = Field(description="time of the sample, s (the clock the target's readings use)")
    attitude: Angles | None = Field(
        None, description="[roll, pitch, yaw] degrees, Tait-Bryan ZYX from NED to body (yaw clockwise from true north)"
    )
    attitude_q: Annotated[list[float], Field(min_length=4, max_length=4, json_schema_extra=NOT_ZERO)] | None = Field(
        None, description="[w, x, y, z], the same rotation as a quaternion (MAVLink's ATTITUDE_QUATERNION); not zero"
    )
    attitude_std: AngleStd | Annotated[list[AngleStd], Field(min_length=3, max_length=3)] | None = Field(
        None, description="the attitude's error: [roll, pitch, yaw] std in degrees, or one for all three "
        "(EFILN_ATTITUDE_STD_DEG otherwise)"
    )  # fmt: skip
    z: float | None = Field(None, description="local z, m")
    z_std: float | None = Field(None, gt=0, description="std of z, m (0.05)")
    depth: float | None = Field(None, description="depth, m below the surface (instead of z; needs a site)")
    depth_std: float | None = Field(None, gt=0, description="std of depth, m (0.05)")


class AidingRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    samples: list[AidingSample] = Field(
        min_length=1,
        description="any order; a later sample at a stored t replaces that one, whole",
        json_schema_extra=MAX_ROWS,
    )


class AidingResponse(BaseModel):
    target_id: str
    stored: int = Field(
        description="samples written, one a t (a t repeated in the body: the later sample); those older than the "
        "reorder window and the aiding reach behind the target's newest are pruned in the same commit"
    )


class StoredSample(BaseModel):
    t: float
    attitude_q: list[float] | None = Field(description="[w, x, y, z], normalized; null: the sample states none")
    attitude: list[float] | None = Field(description="the same rotation as [roll, pitch, yaw], degrees")
    attitude_std: list[float] | None = Field(description="[roll, pitch, yaw] std, degrees; null: the default")
    z: float | None = Field(description="local z, m; null: no depth")
    z_std: float | None = Field(description="m; null: the default (0.05)")


class AidingList(BaseModel):
    target_id: str
    samples: list[StoredSample] = Field(description="in time order")
