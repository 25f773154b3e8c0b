"""The /v1 contract (docs/http-api.md) as pydantic models.

Metadata routes validate with them; the batch routes parse bodies by hand
(body.py) for speed and use these models only to document themselves in the
OpenAPI document, which therefore still describes every body exactly.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic.config import JsonDict

from efiln.service.schemas.openapi import MAX_ROWS, depth_aiding

Vector = Annotated[list[float], Field(min_length=3, max_length=3)]
Std = Annotated[float, Field(gt=0)]
Quaternion = Annotated[list[float], Field(min_length=4, max_length=4)]
AngleStd = Annotated[float, Field(ge=0)]
AngleStds = Annotated[list[AngleStd], Field(min_length=3, max_length=3)]
ATTITUDE = "[roll, pitch, yaw] in degrees, Tait-Bryan ZYX from NED to the body (yaw clockwise from true north)"
QUATERNION = "[w, x, y, z], the same rotation (MAVLink's ATTITUDE_QUATERNION)"
ATTITUDE_STD = "the attitude's error, degrees: [roll, pitch, yaw] std, or one number for all three"
SOURCE_SCALE = "the source's measured over its nominal current (0.9: 90 %), > 0; EFILN_SOURCE_SCALE when absent"
Scale = Annotated[float, Field(gt=0)]


def attitude_or_quaternion(schema: JsonDict) -> JsonDict:
    """`schema` and the rule no field states: not both an attitude and a quaternion (null is neither)."""
    given: JsonDict = {"not": {"type": "null"}}
    both: JsonDict = {"required": ["attitude", "attitude_q"], "properties": {"attitude": given, "attitude_q": given}}
    return {**schema, "not": both}


class ModelRef(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    version: str


ModelSelector = Annotated[
    str | ModelRef | None,
    Field(
        description="'name', 'name@version', or {\"name\", \"version\"} as answers carry it; "
        "the default bundle otherwise"
    ),
]


class LocalizeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=attitude_or_quaternion(depth_aiding({"type": "array"})))
    fields: list[Vector] = Field(
        min_length=1, description="readings [Ex, Ey, Ez] in V/m, finite numbers", json_schema_extra=MAX_ROWS
    )
    model: ModelSelector = None
    refine: bool = Field(True, description="physics refinement on the forward model; false: the network's own answer")
    noise: float | None = Field(None, ge=0, le=1, description="relative noise of the readings (0.05 = 5 %), for std")
    noise_floor: float | None = Field(
        None, ge=0, description="absolute sensor noise, V/m: sigma_i^2 = (noise |E_i|)^2 + noise_floor^2"
    )
    z: list[float | None] | None = Field(
        None, description="measured local z per reading, m (null: none for that row); aligned with fields"
    )
    z_std: Std | list[Std] | None = Field(None, description="std of z, m: a number or one per reading (0.05)")
    depth: list[float | None] | None = Field(
        None, description="measured depth per reading, m below the surface (instead of z; needs a site)"
    )
    depth_std: Std | list[Std] | None = Field(None, description="std of depth, m: a number or one per reading")
    attitude: Vector | list[Vector | None] | None = Field(
        None,
        description=f"the vehicle's attitude, {ATTITUDE}: one row for every reading, or a list aligned with fields "
        "(null: a layout-frame reading); the fields of a row with one are in the sensor's frame (the body's FRD "
        "axes turned by EFILN_SENSOR_MOUNT), and its answer in the layout frame, as every answer",
    )
    attitude_q: Quaternion | list[Quaternion | None] | None = Field(
        None, description=f"instead of attitude: {QUATERNION}; one row for all, or aligned with fields (null: none)"
    )
    attitude_std: AngleStd | AngleStds | list[AngleStd | AngleStds | None] | None = Field(
        None,
        description=f"with attitude or attitude_q: {ATTITUDE_STD}; or a list of them aligned with fields (null: "
        "the default); EFILN_ATTITUDE_STD_DEG when absent. A list of three numbers is [roll, pitch, yaw]",
    )
    source_scale: Scale | list[Scale | None] | None = Field(
        None, description=f"{SOURCE_SCALE}: a number for every reading, or one per reading (null: the setting's)"
    )


class LocalizeResponse(BaseModel):
    model: ModelRef
    positions: list[Vector] = Field(description="[x, y, z] in m, same order and count as fields")
    residual: list[float] = Field(description="|E(p) - E| / |E| at the answer")
    std: list[Vector] = Field(description="1-sigma uncertainty per axis, m")
    in_domain: list[bool] = Field(description="answer inside the bundle's training domain")
    flags: list[list[str]] = Field(description="per-row quality warnings")
    valid: list[bool] = Field(
        description="usable by an autopilot: in the domain, converged, consistent and std within EFILN_VALID_MAX_STD"
    )
    posterior_path: list[Literal["network", "root", "sampled", "amortized"]] = Field(
        description="how each answer was made: the network alone (refine false), the root (noise-free, or no "
        "posterior explains the reading), the sampled posterior median, or the bundle's amortized head's"
    )
    geo: list[Vector] | None = Field(
        None, description="[lat, lon, depth] per row (degrees WGS84, m below the surface); only when a site is set"
    )


class ForwardRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    positions: list[Vector] = Field(min_length=1, description="[x, y, z] in m", json_schema_extra=MAX_ROWS)
    model: ModelSelector = None


class ForwardResponse(BaseModel):
    model: ModelRef
    fields: list[Vector] = Field(description="[Ex, Ey, Ez] in V/m, by Coulomb's law with the bundle's layout")


class Domain(BaseModel):
    min: Vector
    max: Vector


class Site(BaseModel):
    lat: float = Field(description="latitude of the local origin, degrees WGS84")
    lon: float = Field(description="longitude of the local origin, degrees WGS84")
    depth: float = Field(description="depth of the local origin, m below the surface")
    heading_deg: float = Field(description="bearing of the local x axis, degrees clockwise from true north")


class TrackFit(BaseModel):
    """The tracking filter's evidence: its updates on a reading and its depth (4 degrees of freedom)."""

    updates: int = Field(description="ingest's filter updates in the window that a depth over-determines")
    nis_per_dof: float | None = Field(
        description="their mean normalized innovation squared per degree of freedom, each winsorized at 36 "
        "(about 1 while the layout explains the field); null with none"
    )
    drift: bool = Field(description="the tracks' window is past its quantile at `confidence`")


class Fit(BaseModel):
    """How well the layout explains what this version answered: the drift monitor's window (per process)."""

    readings: int = Field(description="readings in the window: those with a depth (z) and a noise stated")
    chi2_per_dof: float | None = Field(
        description="their mean chi-square, each winsorized at 25 (about 1 while the layout explains the field); "
        "null with no reading"
    )
    drift: bool = Field(
        description="the readings' window (or the tracks') is past its quantile at `confidence` (and holds at "
        "least EFILN_FIT_MIN_READINGS): the field has drifted from the layout, a calibration is due"
    )
    confidence: float = Field(description="EFILN_DRIFT_CONFIDENCE")
    window: int = Field(description="the most readings held, the newest (EFILN_FIT_WINDOW)")
    tracks: TrackFit | None = Field(None, description="the tracking filter's innovations, a second window")


class ModelInfo(BaseModel):
    name: str
    version: str
    default: bool
    created: datetime
    layout: dict[str, Any]
    domain: Domain
    training: dict[str, Any]
    metrics: dict[str, Any]
    sha256: str
    architecture: dict[str, Any]
    code_version: str
    site: Site | None = Field(None, description="where the local frame lies on the Earth; only when a site is set")
    calibration: dict[str, Any] | None = Field(
        None,
        description="only on a version `efiln calibrate` wrote: the version it was based on, the survey's sha256 "
        "and readings, each fitted parameter (planned, fitted, std), chi-square before and after, what the survey "
        "could not separate (docs/calibration.md)",
    )
    fit: Fit | None = Field(None, description="drift: the chi-square of the readings a depth over-determines")


class ModelList(BaseModel):
    models: list[ModelInfo]


class ModelVersions(BaseModel):
    name: str
    default: str
    versions: list[ModelInfo] = Field(description="newest first")


class Status(BaseModel):
    status: str


class Readiness(BaseModel):
    status: str
    default_model: str | None = None
    refused_bundles: dict[str, str] = Field(default_factory=dict)
    store: str = Field("up", description="'up', or 'down: <why>' (ingest answers 503 meanwhile)")


class TimedReading(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra=attitude_or_quaternion(depth_aiding({"type": "number"}))
    )
    t: float = Field(description="time of the reading, s (Unix epoch seconds from the vehicle's clock)")
    field: Vector = Field(description="[Ex, Ey, Ez] in V/m")
    z: float | None = Field(None, description="measured local z, m")
    z_std: float | None = Field(None, gt=0, description="std of z, m (0.05)")
    depth: float | None = Field(None, description="measured depth, m below the surface (instead of z; needs a site)")
    depth_std: float | None = Field(None, gt=0, description="std of depth, m (0.05)")
    attitude: Vector | None = Field(
        None, description=f"the vehicle's attitude, {ATTITUDE}: field is then in the sensor's frame (body-frame)"
    )
    attitude_q: Quaternion | None = Field(None, description=f"instead of attitude: {QUATERNION}")
    attitude_std: AngleStd | AngleStds | None = Field(
        None, description=f"{ATTITUDE_STD}; EFILN_ATTITUDE_STD_DEG (or the aiding's) when absent"
    )
    source_scale: Scale | None = Field(None, description=f"{SOURCE_SCALE} (or the batch's)")
    frame: Literal["layout", "body"] | None = Field(
        None,
        description="'layout' (default): field in the layout frame; 'body': in the sensor's frame, and without an "
        "attitude (or z, depth) of its own it takes the target's aiding at t (refused if no attitude is in reach); "
        "a reading with an attitude is 'body'",
    )


class IngestRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    readings: list[TimedReading] = Field(
        min_length=1, description="any order; repeated times are skipped", json_schema_extra=MAX_ROWS
    )
    model: ModelSelector = None
    noise: float | None = Field(
        None, ge=0, le=1, description="relative noise of the readings; EFILN_INGEST_NOISE otherwise"
    )
    noise_floor: float | None = Field(None, ge=0, description="absolute sensor noise, V/m (as on /v1/localize)")
    source_scale: Scale | None = Field(None, description=f"{SOURCE_SCALE}, for every reading stating none")


class GeoPoint(BaseModel):
    lat: float = Field(description="degrees WGS84")
    lon: float = Field(description="degrees WGS84")
    depth: float = Field(description="m below the surface")


class Fix(BaseModel):
    seq: int = Field(description="storage sequence number: the cursor just after this fix")
    t: float
    position: Vector = Field(description="[x, y, z] in m")
    std: Vector = Field(description="1-sigma per axis, m")
    residual: float = Field(description="|E(p) - E| / |E| of the position against its reading")
    in_domain: bool
    flags: list[str] = Field(
        description="localizer flags; 'late' on a raw fix older than the reorder window, never filtered; 'gated' "
        "or 'reset' on a filtered or smoothed fix"
    )
    model: str = Field(description="name@version of the bundle that localized it")
    velocity: Vector | None = Field(None, description="filtered and smoothed fixes only: [vx, vy, vz] in m/s")
    velocity_std: Vector | None = Field(None, description="filtered and smoothed fixes only: 1-sigma per axis, m/s")
    cov: list[Vector] | None = Field(
        None,
        description="3x3 position covariance, m^2 (std is the root of its diagonal); on a raw fix the one the "
        "filter is fed",
    )
    mode_probability: float | None = Field(
        None, description="filtered and smoothed fixes only: the manoeuvre model's probability (the filter's)"
    )
    valid: bool = Field(description="the validity rule on in_domain, flags and std (as on /v1/localize)")
    geo: GeoPoint | None = Field(None, description="the position on the Earth; only when the model has a site")


class Skipped(BaseModel):
    t: float
    reason: str


class IngestResponse(BaseModel):
    target_id: str
    fixes: list[Fix] = Field(description="the raw fixes stored, in time order")
    filtered: list[Fix] = Field(
        description="the filtered fixes stored, in time order: the batch's, and after an out-of-order reading "
        "the refiltered ones that replace those after it"
    )
    skipped: list[Skipped] = Field(description="readings not stored (duplicate times)")


class TargetSummary(BaseModel):
    id: str
    last_fix: Fix | None = Field(description="the newest filtered fix (the raw one before any is filtered)")
    age_s: float | None = Field(description="server time minus last_fix.t, s")
    count: int = Field(description="raw fixes stored")


class TargetList(BaseModel):
    targets: list[TargetSummary]


class Track(BaseModel):
    fixes: list[Fix] = Field(
        description="oldest first (in storage order); a filtered fix whose t a poller already has replaces it"
    )
    next: int = Field(description="cursor: pass as after= to get only what is newer")


class ReloadReport(BaseModel):
    loaded: list[str] = Field(description="name@version newly served")
    removed: list[str] = Field(description="name@version no longer on disk, no longer served")
    unchanged: list[str]
    refused: dict[str, str] = Field(
        description="bundle path -> why it was refused (a served version refused on disk keeps serving from memory)"
    )
    defaults: dict[str, str] = Field(description="name -> default version after the reload")


class PinRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: str = Field(pattern=r"^[0-9]{1,18}$", description='the version to make the default, e.g. "2"')


class ErrorBody(BaseModel):
    detail: str


ERRORS = {code: {"model": ErrorBody} for code in (400, 404, 413, 422)}
STORE_ERRORS = {code: {"model": ErrorBody} for code in (401, 503)}
ADMIN_ERRORS = {code: {"model": ErrorBody} for code in (401, 403, 409, 422)}

# Our validation errors are {"detail": "<message>"}, not FastAPI's default list.
VALIDATION_ERROR = {422: {"model": ErrorBody, "description": "the request is malformed: the detail says how"}}
