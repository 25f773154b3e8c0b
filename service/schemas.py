"""The shapes of the HTTP contract (docs/http-api.md) as pydantic models.

Metadata routes validate with them; the batch routes parse bodies by hand
(body.py) for speed and use these models only to document themselves in the
OpenAPI document, which therefore still describes every body exactly.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field
from pydantic.config import JsonDict

Vector = Annotated[list[float], Field(min_length=3, max_length=3)]

# Marks a batch: the app's OpenAPI document states its maxItems as the setting max_rows (see openapi_limits).
MAX_ROWS: JsonDict = {"x-efiln-max-rows": True}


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
    model_config = ConfigDict(extra="forbid")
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
    z_std: float | list[float] | None = Field(None, description="std of z, m: a number or one per reading (0.05)")
    depth: list[float | None] | None = Field(
        None, description="measured depth per reading, m below the surface (instead of z; needs a site)"
    )
    depth_std: float | list[float] | None = Field(None, description="std of depth, m: a number or one per reading")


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
    model_config = ConfigDict(extra="forbid")
    t: float = Field(description="time of the reading, s (Unix epoch seconds from the vehicle's clock)")
    field: Vector = Field(description="[Ex, Ey, Ez] in V/m")
    z: float | None = Field(None, description="measured local z, m")
    z_std: float | None = Field(None, gt=0, description="std of z, m (0.05)")
    depth: float | None = Field(None, description="measured depth, m below the surface (instead of z; needs a site)")
    depth_std: float | None = Field(None, gt=0, description="std of depth, m (0.05)")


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
        "filter was fed; absent on fixes stored before it was kept",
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


class V2ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class V2Live(BaseModel):
    live: bool


class V2Ready(BaseModel):
    ready: bool


class V2ModelReady(BaseModel):
    name: str
    version: str | None = None
    ready: bool


class V2TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMetadata]
    outputs: list[V2TensorMetadata]


V2Datatype = Literal["FP32", "FP64"]
V2_DATATYPES = get_args(V2Datatype)


class V2InputParameters(BaseModel):
    binary_data_size: int | None = Field(None, ge=0, description="bytes of this tensor in the binary tail")


class V2InputTensor(BaseModel):
    # The numbers come inline (data) or in the binary tail (parameters.binary_data_size): one of the two.
    model_config = ConfigDict(
        json_schema_extra={
            "anyOf": [
                {"required": ["data"], "properties": {"data": {"type": "array"}}},
                {
                    "required": ["parameters"],
                    "properties": {"parameters": {"type": "object", "required": ["binary_data_size"]}},
                },
            ]
        }
    )
    name: Literal["fields"] = Field(description="the readings")
    shape: Annotated[
        list[int],
        Field(
            min_length=2,
            max_length=2,
            description="[N, 3]",
            json_schema_extra={"prefixItems": [{"type": "integer", "minimum": 1, **MAX_ROWS}, {"const": 3}]},
        ),
    ]
    datatype: V2Datatype = Field(description="FP32 or FP64")
    parameters: V2InputParameters | None = Field(None, description="binary_data_size with the binary extension")
    data: list[float] | list[Vector] | None = Field(
        None, description="row-major numbers, flat or as [N][3] rows (absent with binary data)"
    )


class V2DepthTensor(BaseModel):
    """The optional second input: depth aiding, one local z per row of `fields` (null: none for that row)."""

    model_config = V2InputTensor.model_config
    name: Literal["z"] = Field(description="measured local z, m; its std the parameter z_std")
    shape: Annotated[
        list[int],
        Field(
            min_length=1,
            max_length=1,
            description="[N], N as in fields",
            json_schema_extra={"prefixItems": [{"type": "integer", "minimum": 1, **MAX_ROWS}]},
        ),
    ]
    datatype: V2Datatype = Field(description="FP32 or FP64")
    parameters: V2InputParameters | None = Field(None, description="binary_data_size with the binary extension")
    data: list[float | None] | None = Field(None, description="one z per row, null where none (absent with binary)")


V2OutputName = Literal["positions", "std", "residual", "in_domain", "flags", "valid"]


class V2OutputParameters(BaseModel):
    binary_data: bool = Field(False, description="this output as binary tensor data")


class V2RequestedOutput(BaseModel):
    name: V2OutputName
    parameters: V2OutputParameters | None = None


class V2Parameters(BaseModel):
    refine: bool = Field(True, description="as on /v1/localize")
    noise: float | None = Field(None, ge=0, le=1, description="as on /v1/localize; EFILN_DEFAULT_NOISE when absent")
    noise_floor: float | None = Field(None, ge=0, description="as on /v1/localize: absolute sensor noise, V/m")
    z_std: float | None = Field(None, gt=0, description="with the input z: its std, m (default 0.05)")
    binary_data_output: bool = Field(False, description="every output as binary tensor data")


def _fields_then_depth(schema: dict[str, Any]) -> None:
    """inputs' order in the schema: item 0 is the fields tensor, item 1 (optional) the z tensor."""
    inputs = schema["properties"]["inputs"]
    inputs["prefixItems"] = list(inputs["items"]["anyOf"])


class V2InferRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra=_fields_then_depth)
    id: str | None = None
    parameters: V2Parameters | None = None
    inputs: list[V2InputTensor | V2DepthTensor] = Field(
        min_length=1, max_length=2, description="fields first, then optionally z"
    )
    outputs: list[V2RequestedOutput] | None = None


class V2OutputTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = None


class V2InferResponse(BaseModel):
    model_config = ConfigDict(protected_namespaces=())
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[V2OutputTensor]


class V2ErrorBody(BaseModel):
    error: str


V2_ERRORS = {code: {"model": V2ErrorBody} for code in (400, 404, 413)}


class ErrorBody(BaseModel):
    detail: str


ERRORS = {code: {"model": ErrorBody} for code in (400, 404, 413, 422)}
STORE_ERRORS = {code: {"model": ErrorBody} for code in (401, 503)}
ADMIN_ERRORS = {code: {"model": ErrorBody} for code in (401, 403, 409, 422)}


def openapi_limits(node: Any, max_rows: int) -> Any:
    """The OpenAPI document with every batch marked MAX_ROWS bounded by the setting max_rows."""
    if isinstance(node, list):
        return [openapi_limits(v, max_rows) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: openapi_limits(v, max_rows) for k, v in node.items() if k != "x-efiln-max-rows"}
    if node.get("x-efiln-max-rows"):
        out["maxItems" if node.get("type") == "array" else "maximum"] = max_rows
    return out


def bound_batches(app, max_rows: int) -> None:
    """Have `app` serve its OpenAPI document with every batch bounded by max_rows."""
    build, cache = app.openapi, {}

    def openapi() -> dict:
        if "document" not in cache:
            cache["document"] = app.openapi_schema = openapi_limits(build(), max_rows)
        return cache["document"]

    app.openapi = openapi


def request_body(model: type[BaseModel]) -> dict:
    """openapi_extra for a route that parses `model`-shaped bodies itself.

    The model's nested definitions are inlined: a `#/$defs/...` reference
    would not resolve inside the OpenAPI document."""
    schema = model.model_json_schema()
    definitions = schema.pop("$defs", {})

    def inline(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(definitions[node["$ref"].rsplit("/", 1)[-1]])
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    return {"requestBody": {"required": True, "content": {"application/json": {"schema": inline(schema)}}}}


# Our validation errors are {"detail": "<message>"}, not FastAPI's default list.
VALIDATION_ERROR = {422: {"model": ErrorBody, "description": "the request is malformed: the detail says how"}}
