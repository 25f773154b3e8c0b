"""Fast, strict request bodies: one orjson parse, vectorized checks, numpy out.

Large batches must not pay per-element pydantic validation. The OpenAPI
document still describes every body: see the package schemas.
"""

from __future__ import annotations

import inspect
import math
from itertools import chain

import numpy as np
import orjson
from fastapi import Request, Response
from fastapi.routing import APIRoute

from efiln.solver import first_false

NUMBER_TYPES = {int, float}
SMALL_VALUES = 24  # up to this many numbers (8 readings) a body's finiteness is checked in Python


class ApiError(Exception):
    """An answer other than 2xx, with its status and a message for people."""

    key = "detail"  # the error body is {key: message}

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status, self.detail, self.headers = status, detail, headers


class V2Error(ApiError):
    """An error on the open inference protocol's routes: {"error": message}."""

    key = "error"


def answer(content, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A JSON response by orjson, numpy arrays included."""
    return Response(
        orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY),
        status_code=status_code,
        headers=headers,
        media_type="application/json",
    )


class PlainRoute(APIRoute):
    """A route whose endpoint is handed the Request and returns a Response,
    as a Starlette endpoint is.

    FastAPI's own handler (dependencies, body, response validation) costs a
    measurable share of a small request to an endpoint that takes only the
    Request. The route's arguments (response_model, responses, openapi_extra)
    still write the OpenAPI document; the endpoint parses and answers itself,
    and dependencies would be ignored, so the route refuses any.
    """

    def __init__(self, path: str, endpoint, **kwargs):
        super().__init__(path, endpoint, **kwargs)
        if self.dependencies or len(inspect.signature(endpoint).parameters) != 1:
            raise TypeError(f"{path}: a PlainRoute endpoint takes the Request alone, with no dependencies")

    def get_route_handler(self):
        return self.endpoint


async def read_body(request: Request, max_bytes: int) -> bytes:
    """The body; 413 past `max_bytes` without reading the rest.

    Read from the ASGI scope and messages directly, which costs less a request
    than request.headers and request.stream() (a small body is one message)."""
    declared = next((v.decode("latin-1") for k, v in request.scope["headers"] if k == b"content-length"), None)
    if declared is not None and declared.isascii() and declared.isdigit() and int(declared) > max_bytes:
        raise ApiError(413, f"body of {declared} bytes is over the limit of {max_bytes}")
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":  # nobody is left to answer; not a server error
            raise ApiError(400, "client disconnected before sending the whole body")
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > max_bytes:
            raise ApiError(413, f"body is over the limit of {max_bytes} bytes")
        if not message.get("more_body", False):
            return b"".join((*chunks, chunk)) if chunks else chunk
        chunks.append(chunk)


def parse_json_object(raw: bytes) -> dict:
    try:
        body = orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        if "infinity" in str(exc):  # valid JSON, but a number beyond float64
            raise ApiError(422, f"body holds a number that is not finite in float64: {exc}") from None
        raise ApiError(400, f"body is not valid JSON: {exc}") from None
    if not isinstance(body, dict):
        raise ApiError(422, "body must be a JSON object")
    return body


def _rows(body: dict, key: str, max_rows: int, what: str) -> list:
    """body[key] as a list of 1 to max_rows rows (422 if not a non-empty list, 413 if too long)."""
    value = body.get(key)
    if not isinstance(value, list) or not value:
        raise ApiError(422, f"{key!r} must be a non-empty list of {what}")
    if len(value) > max_rows:
        raise ApiError(413, f"{len(value)} rows in {key!r} is over the limit of {max_rows}")
    return value


def vectors(body: dict, key: str, max_rows: int) -> np.ndarray:
    """body[key] as an (N, 3) float64 array of finite numbers, 1 <= N <= max_rows."""
    return _as_vectors(_rows(body, key, max_rows, "[x, y, z] rows"), key)


def timed_vectors(
    body: dict, key: str, max_rows: int, vector_key: str, optional: frozenset[str] = frozenset()
) -> tuple[np.ndarray, np.ndarray]:
    """body[key] as a list of {"t": seconds, vector_key: [a, b, c]} (and any of `optional`):
    (N,) times and (N, 3) vectors."""
    value = _rows(body, key, max_rows, f'{{"t": ..., "{vector_key}": [x, y, z]}} objects')
    expected, allowed = {"t", vector_key}, {"t", vector_key} | optional
    # Judged once for each set of keys the items have (a fleet's batch has one or two), item by item only
    # to name the first one refused.
    if set(map(type, value)) != {dict} or not all(expected <= keys <= allowed for keys in set(map(frozenset, value))):
        for i, item in enumerate(value):
            if not isinstance(item, dict) or not expected <= item.keys() <= allowed:
                also = f" (and optionally {', '.join(map(repr, sorted(optional)))})" if optional else ""
                raise ApiError(422, f"{key!r} item {i} must be an object with the keys 't' and {vector_key!r}{also}")
    times = [item["t"] for item in value]
    kinds = set(map(type, times))
    if not kinds <= NUMBER_TYPES:
        raise ApiError(
            422,
            f"every 't' in {key!r} must be a number (seconds); found "
            f"{', '.join(sorted(k.__name__ for k in kinds - NUMBER_TYPES))}",
        )
    try:
        t = np.array(times, dtype=np.float64)
    except OverflowError:
        t = np.array([np.inf])
    finite = np.isfinite(t)
    if not finite.all():
        raise ApiError(422, f"{key!r} item {int(np.argmin(finite))} has a 't' that is not finite")
    return t, _as_vectors([item[vector_key] for item in value], f"{key}[].{vector_key}")


def _as_vectors(value: list, key: str) -> np.ndarray:
    if set(map(type, value)) != {list}:
        raise ApiError(422, f"every row of {key!r} must be a list of 3 numbers")
    if set(map(len, value)) != {3}:
        bad = next(i for i, row in enumerate(value) if len(row) != 3)
        raise ApiError(422, f"every row of {key!r} must have 3 numbers; row {bad} does not")
    # Flattened first: numpy converts a flat list of floats several times
    # faster than nested rows.
    flat = list(chain.from_iterable(value))
    kinds = set(map(type, flat))
    if not kinds <= NUMBER_TYPES:  # bool is not int here: type(True) is bool
        raise ApiError(
            422, f"{key!r} holds non-numeric values ({', '.join(sorted(k.__name__ for k in kinds - NUMBER_TYPES))})"
        )
    try:
        array = np.array(flat, dtype=np.float64).reshape(-1, 3)
    except OverflowError:
        raise ApiError(422, f"{key!r} holds an integer beyond float64") from None
    if len(flat) <= SMALL_VALUES and all(map(math.isfinite, flat)):  # cheaper than numpy's two calls there
        return array
    first = first_false(np.isfinite(array))
    if first is not None:
        raise ApiError(422, f"{key!r} row {first // 3} is not finite")
    return array


def optional_model(body: dict) -> str | None:
    """The request's model as a registry selector: "name", "name@version", or
    the {"name", "version"} object that answers carry; None for the default."""
    model = body.get("model")
    if model is None or isinstance(model, str):
        return model
    if isinstance(model, dict) and isinstance(model.get("name"), str) and set(model) <= {"name", "version"}:
        version = model.get("version")
        if version is None:
            return model["name"]
        if isinstance(version, str) or type(version) is int:
            return f"{model['name']}@{version}"
    raise ApiError(422, "'model' must be 'name', 'name@version' or an object {\"name\": ..., \"version\": ...}")


def optional_bool(body: dict, key: str, default: bool) -> bool:
    value = body.get(key, default)
    if not isinstance(value, bool):
        raise ApiError(422, f"{key!r} must be true or false")
    return value


def optional_noise(body: dict, default: float) -> float:
    value = body.get("noise", default)
    if value is None:
        return default
    if type(value) not in NUMBER_TYPES or not (0 <= value <= 1):
        raise ApiError(422, "'noise' must be a number from 0 to 1 (relative noise, 0.05 = 5 %)")
    return float(value)


def optional_floor(body: dict) -> float:
    """The sensor's absolute noise floor in V/m, 0 when absent."""
    value = body.get("noise_floor", 0.0)
    if value is None:
        return 0.0
    if type(value) not in NUMBER_TYPES or not (0 <= value < float("inf")):
        raise ApiError(422, "'noise_floor' must be a finite number >= 0 (V/m)")
    return float(value)


def _numbers(value, key: str, count: int, nullable: bool) -> np.ndarray:
    """A list of `count` numbers (null: NaN, where `nullable`) as float64."""
    if not isinstance(value, list) or len(value) != count:
        raise ApiError(422, f"{key!r} must be a list of {count} numbers, one per reading")
    allowed = NUMBER_TYPES | ({type(None)} if nullable else set())
    if not set(map(type, value)) <= allowed:
        raise ApiError(422, f"{key!r} must hold numbers{' or null (no value for that row)' if nullable else ''}")
    try:
        array = np.array([np.nan if v is None else v for v in value], dtype=np.float64)
    except OverflowError:
        raise ApiError(422, f"{key!r} holds an integer beyond float64") from None
    if np.isinf(array).any():
        raise ApiError(422, f"{key!r} row {int(np.argmax(np.isinf(array)))} is not finite")
    return array


def _std(value, key: str, count: int) -> float | np.ndarray:
    """A std in m: a number, or a list of one per reading; every one finite and > 0."""
    std = float(value) if type(value) in NUMBER_TYPES else _numbers(value, key, count, nullable=False)
    if not np.all(np.isfinite(std) & (np.asarray(std) > 0)):
        raise ApiError(422, f"{key!r} must be finite and > 0 (m)")
    return std


SCALE = "a number > 0 (the source's measured over its nominal current)"


def source_scale(value, key: str, count: int, default: float | None) -> float | np.ndarray | None:
    """A source scale: a number for every reading, or a list of `count` (null: `default` for that row);
    `default` (the model's setting; None: nominal) where absent. Each finite and > 0, else a 422."""
    if value is None:
        return default
    if type(value) in NUMBER_TYPES:
        scale: float | np.ndarray = float(value) if abs(value) < 1e308 else np.inf  # float(10**400) overflows
    elif isinstance(value, list) and len(value) == count:
        scale = _numbers(value, key, count, nullable=True)
        scale[np.isnan(scale)] = 1.0 if default is None else default
    else:
        raise ApiError(422, f"{key!r} must be {SCALE}, or a list of {count} of them (one per reading, null: none)")
    bad = ~(np.isfinite(scale) & (np.asarray(scale) > 0))
    if np.any(bad):
        where = f" row {int(np.argmax(bad))}" if np.ndim(scale) else ""
        raise ApiError(422, f"{key!r}{where} must be {SCALE}")
    return scale


def depth_key(body: dict) -> str:
    """Which of `z` (local) and `depth` (below the surface) a body or item states ("z" when neither), its std
    named to match: ApiError for both, or for the other's std."""
    if "z" in body and "depth" in body:
        raise ApiError(422, "give 'z' (local) or 'depth' (below the surface), not both")
    key = "depth" if "depth" in body else "z"
    other = "z_std" if key == "depth" else "depth_std"
    if other in body:
        raise ApiError(422, f"{other!r} goes with {other.removesuffix('_std')!r}, not {key!r}")
    return key


def depth_aiding(body: dict, count: int, site) -> tuple[np.ndarray | None, float | np.ndarray | None]:
    """`z` (local, m) or `depth` (m below the surface, through `site`) aligned with the readings, with
    `z_std` / `depth_std` (a number or one per reading): (z with NaN where a row has none, its std),
    or (None, None) when the body states neither."""
    key = depth_key(body)
    if body.get(key) is None:
        if body.get(f"{key}_std") is not None:
            raise ApiError(422, f"'{key}_std' needs {key!r}")
        return None, None
    if key == "depth" and site is None:
        raise ApiError(422, "'depth' needs a site (EFILN_SITE_ORIGIN) to become a local z; send 'z' instead")
    values = _numbers(body[key], key, count, nullable=True)
    std = body.get(f"{key}_std")
    std = None if std is None else _std(std, f"{key}_std", count)
    return (site.z_of_depth(values) if key == "depth" else values), std


def unknown_keys(body: dict, allowed: set[str]) -> None:
    extra = set(body) - allowed
    if extra:
        raise ApiError(422, f"unknown fields: {sorted(extra)}; allowed: {sorted(allowed)}")
