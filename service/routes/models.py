"""GET /v1/models...: what bundles are served, and which is the default."""

from __future__ import annotations

from fastapi import APIRouter

from service.body import ApiError
from service.deps import RegistryDep
from service.registry import Registry, Served, UnknownModel
from service.schemas import ERRORS, ModelInfo, ModelList, ModelVersions

router = APIRouter(tags=["models"])


def model_info(registry: Registry, served: Served) -> dict:
    m = served.bundle.manifest
    t = m.training
    summary = {
        "preset": t.get("preset"),
        "sampling": t.get("sampling"),
        "grid_step": t.get("step") if t.get("sampling") == "grid" else None,
        "noise": t.get("noise"),
        "epochs": t.get("adam_steps_run", 0) + t.get("lbfgs_iters_run", 0),
    }
    return {
        "name": m.name,
        "version": str(m.version),
        "default": registry.default_version(m.name) == m.version,
        "created": m.created,
        "layout": m.layout,
        "domain": m.domain.model_dump(),
        "training": {**summary, "settings": t},
        "metrics": m.metrics,
        "sha256": m.sha256,
        "architecture": m.architecture.model_dump(),
        "code_version": m.code_version,
    }


def versions_of(registry: Registry, name: str) -> dict[int, Served]:
    versions = registry.models.get(name)
    if not versions:
        raise ApiError(404, f"no model named {name!r}; known: {sorted(registry.models)}")
    return versions


@router.get("/v1/models", response_model=ModelList)
async def list_models(registry: RegistryDep):
    """Every served version of every model."""
    return {"models": [model_info(registry, s) for versions in registry.models.values() for s in versions.values()]}


@router.get("/v1/models/{name}", response_model=ModelVersions, responses=ERRORS)
async def model_versions(name: str, registry: RegistryDep):
    """That name's versions, newest first, and which is the default."""
    versions = versions_of(registry, name)
    return {
        "name": name,
        "default": str(registry.default_version(name)),
        "versions": [model_info(registry, versions[v]) for v in sorted(versions, reverse=True)],
    }


@router.get("/v1/models/{name}/versions/{version}", response_model=ModelInfo, responses=ERRORS)
async def model_version(name: str, version: str, registry: RegistryDep):
    """One version's ModelInfo."""
    versions_of(registry, name)
    try:
        return model_info(registry, registry.resolve(f"{name}@{version}"))
    except UnknownModel as exc:
        raise ApiError(404, str(exc)) from None
