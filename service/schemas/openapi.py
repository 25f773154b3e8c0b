"""The OpenAPI document's plumbing: batch bounds from the settings, hand-parsed request bodies, and the
rules between fields that a model's own schema does not state."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from pydantic.config import JsonDict

# Marks a batch: the app's OpenAPI document states its maxItems as the setting max_rows (see openapi_limits).
MAX_ROWS: JsonDict = {"x-efiln-max-rows": True}
# Marks a schema that holds only where a model has a site (a depth below the surface): the app's document keeps
# it only when the settings give some model one.
NEEDS_SITE = "x-efiln-needs-site"


def depth_aiding(given: JsonDict) -> JsonDict:
    """What body.depth_aiding accepts of z, z_std, depth and depth_std, which no one field's schema states:
    `z` (local) or `depth` (below the surface), not both; each std only beside its own value, and not null
    only where that value is given (not null: `given`, a z's or a depth's own schema)."""
    no_z: JsonDict = {"z": False, "z_std": False}
    no_depth: JsonDict = {"depth": False, "depth_std": False}
    return {
        "anyOf": [
            {"properties": {**no_depth, "z_std": {"type": "null"}}},
            {"properties": {**no_depth, "z": given}, "required": ["z"]},
            {"properties": {**no_z, "depth": {"type": "null"}, "depth_std": {"type": "null"}}, "required": ["depth"]},
            {"properties": {**no_z, "depth": given}, "required": ["depth"], NEEDS_SITE: True},
        ]
    }


def openapi_limits(node: Any, max_rows: int, sites: bool = True) -> Any:
    """The OpenAPI document with every batch marked MAX_ROWS bounded by the setting max_rows, and every
    schema marked NEEDS_SITE left out where no model has a site (`sites` false)."""
    if isinstance(node, list):
        kept = [v for v in node if sites or not (isinstance(v, dict) and v.get(NEEDS_SITE))]
        return [openapi_limits(v, max_rows, sites) for v in kept]
    if not isinstance(node, dict):
        return node
    out = {k: openapi_limits(v, max_rows, sites) for k, v in node.items() if k not in ("x-efiln-max-rows", NEEDS_SITE)}
    if "itemSchema" in out:  # OpenAPI 3.2's streamed items (FastAPI's SSE), which a 3.1 document cannot hold:
        out["x-item-schema"] = out.pop("itemSchema")  # kept as an extension, the body a plain text stream
        out.setdefault("schema", {"type": "string"})
    if node.get("x-efiln-max-rows"):
        out["maxItems" if node.get("type") == "array" else "maximum"] = max_rows
    return out


def bound_batches(app, max_rows: int, sites: bool = True) -> None:
    """Have `app` serve its OpenAPI document with every batch bounded by max_rows, and depths below the
    surface only where some model has a site (`sites`)."""
    build, cache = app.openapi, {}

    def openapi() -> dict:
        if "document" not in cache:
            cache["document"] = app.openapi_schema = openapi_limits(build(), max_rows, sites)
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
