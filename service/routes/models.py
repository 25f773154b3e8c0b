"""/v1/models...: what bundles are served and which is the default; reload and pin (admin)."""

from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter, FastAPI, Request
from starlette.concurrency import run_in_threadpool

from efiln.bundle import is_version
from efiln.service import body, pipeline
from efiln.service.auth import ADMIN_KEY
from efiln.service.body import ApiError, answer
from efiln.service.deps import RegistryDep, SettingsDep
from efiln.service.fit import FitMonitor
from efiln.service.registry import PinFailed, Registry, ReloadRefused, Served, UnknownModel, reload
from efiln.service.schemas import (
    ADMIN_ERRORS,
    ERRORS,
    VALIDATION_ERROR,
    ModelInfo,
    ModelList,
    ModelVersions,
    PinRequest,
    ReloadReport,
    request_body,
)
from efiln.service.settings import Settings

log = logging.getLogger("efiln.registry")

router = APIRouter(tags=["models"], responses=VALIDATION_ERROR)


def model_info(registry: Registry, served: Served, settings: Settings, fit: FitMonitor | None = None) -> dict:
    m = served.bundle.manifest
    t = m.training
    summary = {
        "preset": t.get("preset"),
        "sampling": t.get("sampling"),
        "grid_step": t.get("step") if t.get("sampling") == "grid" else None,
        "noise": t.get("noise"),
        "epochs": t.get("adam_steps_run", 0) + t.get("lbfgs_iters_run", 0),
    }
    info = {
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
    site = settings.site_for(m.name)
    if site is not None:
        info["site"] = site.to_dict()
    if m.calibration is not None:  # a version `efiln calibrate` wrote: the survey, the fit and its residuals
        info["calibration"] = m.calibration.model_dump(mode="json")
    if fit is not None:
        info["fit"] = fit.report(served)
    return info


def versions_of(registry: Registry, name: str) -> dict[int, Served]:
    versions = registry.models.get(name)
    if not versions:
        raise ApiError(404, f"no model named {name!r}; known: {sorted(registry.models)}")
    return versions


@router.get("/v1/models", response_model=ModelList, response_model_exclude_unset=True)
async def list_models(request: Request, registry: RegistryDep, settings: SettingsDep):
    """Every served version of every model."""
    fit = request.app.state.fit
    return {"models": [model_info(registry, s, settings, fit) for s in registry.served()]}


@router.get("/v1/models/{name}", response_model=ModelVersions, responses=ERRORS, response_model_exclude_unset=True)
async def model_versions(name: str, request: Request, registry: RegistryDep, settings: SettingsDep):
    """That name's versions, newest first, and which is the default."""
    versions, fit = versions_of(registry, name), request.app.state.fit
    return {
        "name": name,
        "default": str(registry.default_version(name)),
        "versions": [model_info(registry, versions[v], settings, fit) for v in sorted(versions, reverse=True)],
    }


@router.get(
    "/v1/models/{name}/versions/{version}",
    response_model=ModelInfo,
    responses=ERRORS,
    response_model_exclude_unset=True,
)
async def model_version(name: str, version: str, request: Request, registry: RegistryDep, settings: SettingsDep):
    """One version's ModelInfo."""
    versions_of(registry, name)
    try:
        return model_info(registry, registry.resolve(f"{name}@{version}"), settings, request.app.state.fit)
    except UnknownModel as exc:
        raise ApiError(404, str(exc)) from None


_reload_lock = asyncio.Lock()


async def reload_models(app: FastAPI) -> dict:
    """Rescan models/ off the event loop and swap the new registry in (one assignment).

    Requests in flight keep the registry they resolved against, so none is
    dropped; one reload runs at a time."""
    async with _reload_lock:
        fresh, report = await run_in_threadpool(reload, app.state.registry)
        app.state.registry = fresh
        app.state.fit.serve(fresh.served())  # a new version starts with an empty drift window
        return report


@router.post("/v1/models/reload", response_model=ReloadReport, responses=ADMIN_ERRORS, dependencies=[ADMIN_KEY])
async def reload_route(request: Request):
    """Rescan the models directory: verify and load new bundles, refuse bad ones with the reason."""
    try:
        return answer(await reload_models(request.app))
    except ReloadRefused as exc:
        log.error("%s", exc)
        raise ApiError(409, str(exc)) from None


@router.put(
    "/v1/models/{name}/default",
    response_model=ModelVersions,
    responses=ADMIN_ERRORS | ERRORS,
    openapi_extra=request_body(PinRequest),
    dependencies=[ADMIN_KEY],
)
async def pin_default(name: str, request: Request, settings: SettingsDep):
    """Pin the default version of a model (kept in models/<name>/DEFAULT): rollback is one call."""
    payload = await pipeline.read_json(request)
    body.unknown_keys(payload, {"version"})
    version = payload.get("version")
    if isinstance(version, bool) or not isinstance(version, (str, int)) or not is_version(str(version)):
        raise ApiError(422, "'version' must be a version number, e.g. \"2\"")
    async with _reload_lock:
        registry = request.app.state.registry
        versions_of(registry, name)
        try:
            registry = await run_in_threadpool(registry.pinned, name, int(version))
        except UnknownModel as exc:
            raise ApiError(404, str(exc)) from None
        except PinFailed as exc:
            raise ApiError(409, str(exc)) from None
        if name == registry.default_name:
            await run_in_threadpool(registry.warm)
        request.app.state.registry = registry
    log.info("default of %s pinned to version %s", name, version)
    return await model_versions(name, request, registry, settings)
