"""The open inference protocol (KServe v2, also spoken by Triton) over HTTP/REST.

A model is a bundle name; its versions are the bundle versions. `infer` takes
the input tensor `fields` of shape [N, 3] (FP32 or FP64), and optionally `z`
of shape [N] (FP32 or FP64; NaN, or null in JSON, where a row has no depth:
depth aiding in the local frame, its std the parameter `z_std`), and the
vehicle's attitude, `ATTITUDE` [N, 3] ([roll, pitch, yaw] degrees) or
`ATTITUDE_Q` [N, 4] ([w, x, y, z]), NaN or null rows for layout-frame
readings, with `ATTITUDE_STD` [N, 3] or [1, 3] (degrees), as /v1/localize's
attitude, attitude_q and attitude_std; `SOURCE_SCALE` [N] or [1], the source's
measured over nominal current (/v1/localize's source_scale); and returns
`positions` [N, 3], `std` [N, 3], `residual` [N] (FP64), `in_domain` [N]
(BOOL), `flags` [N] (BYTES, comma-separated) and `valid` [N] (BOOL).
Request parameters `refine` (bool), `noise` and `noise_floor` (numbers) mean
what they mean on /v1/localize.

Tensor data may come as JSON (flat or nested, row-major) or in the binary
tensor extension (`Inference-Header-Content-Length`: a JSON header followed
by raw little-endian tensors); outputs are binary when the request asks
(`binary_data_output`, or `binary_data` on a requested output), JSON
otherwise. Errors are `{"error": message}`, as the protocol has them.
"""

from __future__ import annotations

import numpy as np
import orjson
from fastapi import APIRouter, Request, Response
from fastapi.routing import APIRoute

from efiln import __version__
from efiln.attitude import Attitude
from efiln.bundle import is_version
from efiln.service import attitude_input, body, pipeline
from efiln.service.body import ApiError, V2Error
from efiln.service.deps import ModelByName, ModelByVersion, RegistryDep, SettingsDep
from efiln.service.registry import Registry, Served
from efiln.service.schemas import (
    V2_DATATYPES,
    V2_ERRORS,
    VALIDATION_ERROR,
    V2InferRequest,
    V2InferResponse,
    V2Live,
    V2ModelMetadata,
    V2ModelReady,
    V2Ready,
    V2ServerMetadata,
    request_body,
)
from efiln.solver import Fixes


class V2Route(APIRoute):
    """A route of this protocol: every ApiError, wherever raised (shared decoders,
    model resolution, body limits), answers in the protocol's shape, {"error": ...}."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def v2_handler(request: Request) -> Response:
            try:
                return await handler(request)
            except V2Error:
                raise
            except ApiError as exc:
                raise V2Error(exc.status, exc.detail, exc.headers) from None

        return v2_handler


router = APIRouter(prefix="/v2", tags=["open inference protocol (v2)"], responses=VALIDATION_ERROR, route_class=V2Route)

HEADER_LENGTH = "inference-header-content-length"
INPUT_DTYPES = {"FP32": np.float32, "FP64": np.float64}
assert set(INPUT_DTYPES) == set(V2_DATATYPES)
# name -> (datatype, per-row shape), in the order the protocol's metadata lists them
OUTPUTS = {
    "positions": ("FP64", [3]),
    "std": ("FP64", [3]),
    "residual": ("FP64", []),
    "in_domain": ("BOOL", []),
    "flags": ("BYTES", []),
    "valid": ("BOOL", []),
}
assert set(OUTPUTS) == set(pipeline.OUTPUT_FIELDS)
INVALID = 400  # this protocol answers every refused request 400
# input name -> columns of its [N, columns] shape (None: [N]), fields first and then the optional ones
INPUTS = {"fields": 3, "z": None, "ATTITUDE": 3, "ATTITUDE_Q": 4, "ATTITUDE_STD": 3, "SOURCE_SCALE": None}
ONE_FOR_ALL = frozenset({"ATTITUDE_STD", "SOURCE_SCALE"})  # may hold one row for every row of fields
NULLABLE = frozenset({"z", "ATTITUDE", "ATTITUDE_Q"})  # null (NaN) for a row with no value
OPTIONAL = [(name, columns) for name, columns in INPUTS.items() if name != "fields"]


@router.get("", response_model=V2ServerMetadata)
async def server_metadata():
    """Server metadata."""
    return {"name": "efiln", "version": __version__, "extensions": ["binary_tensor_data"]}


@router.get("/health/live", response_model=V2Live)
async def live():
    return {"live": True}


@router.get("/health/ready", response_model=V2Ready, responses={503: {"model": V2Ready}})
async def ready(registry: RegistryDep):
    if not registry.ready:
        return Response(orjson.dumps({"ready": False}), status_code=503, media_type="application/json")
    return {"ready": True}


def _metadata(registry: Registry, served: Served) -> dict:
    versions = sorted(registry.models[served.name], reverse=True)
    return {
        "name": served.name,
        "versions": [str(v) for v in versions],
        "platform": "efiln",
        "inputs": [{"name": "fields", "datatype": "FP64", "shape": [-1, 3]}]
        + [
            {"name": n, "datatype": "FP64", "shape": [-1] if c is None else [-1, c], "optional": True}
            for n, c in OPTIONAL
        ],
        "outputs": [{"name": n, "datatype": d, "shape": [-1, *s]} for n, (d, s) in OUTPUTS.items()],
    }


METADATA = {"response_model": V2ModelMetadata, "responses": V2_ERRORS, "response_model_exclude_none": True}


@router.get("/models/{name}", **METADATA)
async def model_metadata(served: ModelByName, registry: RegistryDep):
    return _metadata(registry, served)


@router.get("/models/{name}/versions/{version}", **METADATA)
async def model_version_metadata(served: ModelByVersion, registry: RegistryDep):
    return _metadata(registry, served)


@router.get("/models/{name}/ready", response_model=V2ModelReady, responses=V2_ERRORS)
async def model_ready(name: str, served: ModelByName):
    return {"name": name, "ready": True}


@router.get("/models/{name}/versions/{version}/ready", response_model=V2ModelReady, responses=V2_ERRORS)
async def model_version_ready(name: str, version: str, served: ModelByVersion):
    return {"name": name, "version": version, "ready": True}


INFER = {
    "response_model": V2InferResponse,
    "responses": V2_ERRORS | {200: {"content": {"application/octet-stream": {}}}},
    "openapi_extra": request_body(V2InferRequest),
}


@router.post("/models/{name}/infer", **INFER)
async def infer(request: Request, served: ModelByName, settings: SettingsDep):
    return await _infer(request, served, settings)


@router.post("/models/{name}/versions/{version}/infer", **INFER)
async def infer_version(request: Request, served: ModelByVersion, settings: SettingsDep):
    return await _infer(request, served, settings)


async def _infer(request: Request, served: Served, settings) -> Response:
    header_length = request.headers.get(HEADER_LENGTH)

    def decode(raw: bytes) -> pipeline.Job:
        request_json, tail = _split_body(raw, header_length)
        values = _inputs(request_json, tail, settings.max_rows)
        fields, z = values["fields"], values.get("z")
        attitude = _attitude(values, settings, served)
        refine, noise = _parameters(request_json, settings.default_noise)
        params = _object(request_json, "parameters", "'parameters'")
        try:
            floor = body.optional_floor(params)
        except ApiError as exc:
            raise V2Error(400, f"parameter {exc.detail}") from None
        z_std = params.get("z_std")
        if z_std is not None and not (type(z_std) in body.NUMBER_TYPES and 0 < z_std < float("inf")):
            raise V2Error(400, "parameter 'z_std' must be a number above 0 (m)")
        if z_std is not None and z is None:
            raise V2Error(400, "parameter 'z_std' needs the input 'z'")
        asked = _requested(request_json)
        extra = {"asked": asked, "id": request_json.get("id")}
        scale = _source_scale(values.get("SOURCE_SCALE"), settings.source_scale_for(served.name))
        return pipeline.Job(
            served, fields, refine, noise, extra, noise_floor=floor, z=z, z_std=z_std, attitude=attitude,
            source_scale=scale,
        )  # fmt: skip

    def encode(job: pipeline.Job, fixes: Fixes) -> Response:
        values, rows = pipeline.outputs(fixes), len(job.fields)
        tensors = [_tensor(name, values[name], rows, binary) for name, binary in job.extra["asked"]]
        header = {"model_name": served.name, "model_version": str(served.version), "outputs": [t for t, _ in tensors]}
        if isinstance(job.extra["id"], str):
            header["id"] = job.extra["id"]
        head = orjson.dumps(header)
        tail_out = b"".join(raw for _, raw in tensors)
        if not tail_out:
            return Response(head, media_type="application/json")
        return Response(
            head + tail_out,
            media_type="application/octet-stream",
            headers={"Inference-Header-Content-Length": str(len(head))},
        )

    return await pipeline.localize(request, await pipeline.read_body(request), decode, encode, status=INVALID)


def _split_body(raw: bytes, header_length: str | None) -> tuple[dict, bytes]:
    """The JSON header and the binary tail (empty without the binary extension)."""
    if header_length is None:
        size = len(raw)
    elif is_version(header_length) and int(header_length) <= len(raw):
        size = int(header_length)
    else:
        raise V2Error(400, f"Inference-Header-Content-Length {header_length!r} is not a length within the body")
    return body.parse_json_object(raw[:size]), raw[size:]


def _inputs(request_json: dict, tail: bytes, max_rows: int) -> dict[str, np.ndarray]:
    """The input tensors by name: `fields` (N, 3), and the optional ones of INPUTS, each (N, columns) or (N,)
    (ATTITUDE_STD (1, 3) too); binary data lies in the tail in input order."""
    inputs = request_json.get("inputs")
    if (
        not isinstance(inputs, list)
        or not 1 <= len(inputs) <= len(INPUTS)
        or not all(isinstance(t, dict) for t in inputs)
    ):
        raise V2Error(
            400, f"'inputs' must hold the tensor 'fields', and optionally {', '.join(repr(n) for n, _ in OPTIONAL)}"
        )
    names = [t.get("name") for t in inputs]
    unknown = [n for n in names if n not in INPUTS]
    if unknown or len(set(names)) != len(names) or "fields" not in names:
        raise V2Error(400, f"inputs {names!r}: 'fields' once, and optionally each of {list(INPUTS)[1:]} once")
    values, offset = {}, 0
    for tensor in inputs:
        name, columns = tensor["name"], INPUTS[tensor["name"]]
        array, used = _tensor_values(tensor, tail[offset:], max_rows, columns, name in NULLABLE)
        values[name] = array if columns is None else array.reshape(-1, columns)
        offset += used
    rows = len(values["fields"])
    for name, array in values.items():
        if len(array) != rows and not (name in ONE_FOR_ALL and len(array) == 1):
            raise V2Error(400, f"{name!r} has {len(array)} rows; 'fields' has {rows}")
    return values


def _attitude(values: dict[str, np.ndarray], settings, served: Served) -> Attitude | None:
    """The batch's attitude of ATTITUDE or ATTITUDE_Q, with ATTITUDE_STD; None without either."""
    if "ATTITUDE" in values and "ATTITUDE_Q" in values:
        raise V2Error(400, "give the input 'ATTITUDE' or 'ATTITUDE_Q', not both")
    if "ATTITUDE" not in values and "ATTITUDE_Q" not in values:
        if "ATTITUDE_STD" in values:
            raise V2Error(400, "'ATTITUDE_STD' needs the input 'ATTITUDE' or 'ATTITUDE_Q'")
        return None
    try:
        stated = attitude_input.tensor_attitude(
            values.get("ATTITUDE"), values.get("ATTITUDE_Q"), values.get("ATTITUDE_STD"), len(values["fields"])
        )
        return attitude_input.attitude_for(settings, served.name, stated)
    except ApiError as exc:
        raise V2Error(400, exc.detail) from None


def _source_scale(tensor: np.ndarray | None, default: float | None) -> float | np.ndarray | None:
    """SOURCE_SCALE, [N] or [1] (one for all), each finite and > 0; the model's setting without it."""
    if tensor is None:
        return default
    bad = ~(np.isfinite(tensor) & (tensor > 0))
    if bad.any():
        raise V2Error(400, f"'SOURCE_SCALE' row {int(np.argmax(bad))} must be {body.SCALE}")
    return float(tensor[0]) if len(tensor) == 1 else tensor


def _tensor_values(
    tensor: dict, tail: bytes, max_rows: int, columns: int | None, nullable: bool = False
) -> tuple[np.ndarray, int]:
    """One input's numbers as float64 (flat) and the binary bytes it used; shape [N, columns] or [N]
    (`nullable`: null in JSON is NaN, no value for that row)."""
    name, datatype, shape = tensor["name"], tensor.get("datatype"), tensor.get("shape")
    if datatype not in INPUT_DTYPES:
        raise V2Error(400, f"{name!r} datatype must be FP32 or FP64, not {datatype!r}")
    want = f"[N, {columns}]" if columns else "[N]"
    if not (
        isinstance(shape, list)
        and len(shape) == (2 if columns else 1)
        and all(type(d) is int for d in shape)
        and (not columns or shape[1] == columns)
        and shape[0] >= 1
    ):
        raise V2Error(400, f"{name!r} shape must be {want} with N >= 1, not {shape!r}")
    if shape[0] > max_rows:
        raise V2Error(413, f"{shape[0]} rows is over the limit of {max_rows}")
    count = shape[0] * (columns or 1)
    binary_size = _object(tensor, "parameters", f"{name!r} parameters").get("binary_data_size")
    if binary_size is not None:
        itemsize = np.dtype(INPUT_DTYPES[datatype]).itemsize
        if type(binary_size) is not int or binary_size != count * itemsize or len(tail) < binary_size:
            raise V2Error(400, f"binary {name!r} must be {count * itemsize} bytes for shape {shape}")
        values = np.frombuffer(tail[:binary_size], dtype=np.dtype(INPUT_DTYPES[datatype]).newbyteorder("<"))
        return values.astype(np.float64), binary_size
    data = tensor.get("data")
    if not isinstance(data, list):
        raise V2Error(400, f"{name!r} needs 'data' (or binary data)")
    kinds = body.NUMBER_TYPES | ({type(None)} if nullable else set())
    if columns:
        flat = data if all(type(v) in kinds for v in data) else _flatten(data, name, kinds)
    elif all(type(v) in kinds for v in data):
        flat = data
    else:
        raise V2Error(400, f"{name!r} data must be numbers{' or null' if nullable else ''}")
    if nullable:
        flat = [np.nan if v is None else v for v in flat]  # null: no value for that row
    if len(flat) != count:
        raise V2Error(400, f"{name!r} data has {len(flat)} numbers; shape {shape} needs {count}")
    return np.array(flat, dtype=np.float64), 0


def _flatten(data: list, name: str, kinds: set[type]) -> list:
    flat = []
    for row in data:
        if not isinstance(row, list) or not all(type(v) in kinds for v in row):
            raise V2Error(400, f"{name!r} data must be numbers, flat or as rows")
        flat.extend(row)
    return flat


def _parameters(request_json: dict, default_noise: float) -> tuple[bool, float]:
    params = _object(request_json, "parameters", "'parameters'")
    refine, noise = _flag(params, "refine", True), params.get("noise")
    noise = default_noise if noise is None else noise
    if type(noise) not in body.NUMBER_TYPES or not 0 <= noise <= 1:
        raise V2Error(400, "parameter 'noise' must be a number from 0 to 1")
    return refine, float(noise)


def _object(container: dict, key: str, what: str) -> dict:
    """container[key] as a dict ({} when absent); anything else is a 400."""
    value = container.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise V2Error(400, f"{what} must be an object")
    return value


def _flag(params: dict, key: str, default: bool) -> bool:
    value = params.get(key, default)
    if not isinstance(value, bool):
        raise V2Error(400, f"parameter {key!r} must be true or false")
    return value


def _requested(request_json: dict) -> list[tuple[str, bool]]:
    """(output name, binary?) in the order asked; all outputs when none is named."""
    binary_default = _flag(_object(request_json, "parameters", "'parameters'"), "binary_data_output", False)
    outputs = request_json.get("outputs")
    if outputs is None:
        return [(name, binary_default) for name in OUTPUTS]
    if not isinstance(outputs, list) or not all(isinstance(o, dict) for o in outputs):
        raise V2Error(400, "'outputs' must be a list of {\"name\": ...}")
    asked = []
    for output in outputs:
        if output.get("name") not in OUTPUTS:
            raise V2Error(400, f"unknown output {output.get('name')!r}; known: {sorted(OUTPUTS)}")
        asked.append(
            (
                output["name"],
                _flag(_object(output, "parameters", "an output's parameters"), "binary_data", binary_default),
            )
        )
    return asked


def _tensor(name: str, values, rows: int, binary: bool) -> tuple[dict, bytes]:
    datatype, per_row = OUTPUTS[name]
    out = {"name": name, "datatype": datatype, "shape": [rows, *per_row]}
    if datatype == "BYTES":
        strings = [",".join(flags).encode() for flags in values]
        if not binary:
            return out | {"data": [s.decode() for s in strings]}, b""
        raw = b"".join(len(s).to_bytes(4, "little") + s for s in strings)
    else:
        array = np.ascontiguousarray(values, dtype=np.float64 if datatype == "FP64" else np.bool_)
        if not binary:
            return out | {"data": array.reshape(-1).tolist()}, b""
        raw = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    return out | {"parameters": {"binary_data_size": len(raw)}}, raw
