"""Dependencies as Annotated aliases, so routes say what they need by type.

They are `async def` on purpose: FastAPI runs a plain `def` dependency in a
worker thread, a hop that costs more than a small localization. POST
/v1/localize and target ingest resolve none (PlainRoutes): they call `resolve_model` themselves.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from typing import Annotated, Literal

from fastapi import Depends, Path, Query, Request
from starlette.concurrency import run_in_threadpool

from efiln.service import ingest, tracks
from efiln.service.body import ApiError
from efiln.service.registry import Registry, Served, UnknownModel
from efiln.service.settings import Settings
from efiln.service.store import Store, StoreUnavailable, UnknownTarget
from efiln.solver import Localizer


async def get_registry(request: Request) -> Registry:
    return request.app.state.registry


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    return request.app.state.store


def resolve_model(request: Request, selector: str | None) -> Served:
    """The bundle a request names ("name", "name@version", None: the default); 404 if none answers.

    The answer's model labels the request's metrics."""
    try:
        served = request.app.state.registry.resolve(selector)
    except UnknownModel as exc:
        raise ApiError(404, str(exc)) from None
    request.scope["efiln.model"] = served.model
    return served


class ModelResolver:
    """resolve_model bound to one request, for routes that find the selector in their body."""

    def __init__(self, request: Request) -> None:
        self.request = request

    def __call__(self, selector: str | None) -> Served:
        return resolve_model(self.request, selector)


async def get_resolver(request: Request) -> ModelResolver:
    return ModelResolver(request)


async def model_by_name(name: str, request: Request) -> Served:
    return resolve_model(request, name)


async def model_by_version(name: str, version: str, request: Request) -> Served:
    return resolve_model(request, f"{name}@{version}")


RegistryDep = Annotated[Registry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
ResolverDep = Annotated[ModelResolver, Depends(get_resolver)]
# The model a path names: /models/{name}/... (its default version) or /models/{name}/versions/{version}/...
ModelByName = Annotated[Served, Depends(model_by_name)]
ModelByVersion = Annotated[Served, Depends(model_by_version)]


# A target's id, as every target route takes it.
TARGET_ID, TARGET_ID_RULE = re.compile(r"^[A-Za-z0-9._:-]{1,128}$"), "letters, digits and . _ : -"
TargetId = Annotated[str, Path(pattern=TARGET_ID.pattern, description=TARGET_ID_RULE)]
# The track routes' kind (the track and its exports).
TrackKind = Annotated[
    Literal["raw", "filtered", "smoothed"],
    Query(description="raw fixes, the filtered track, or the filtered track smoothed (RTS) over the window"),
]
RETRY_AFTER_S = "5"  # s: a store fault's answer asks for a retry after this


@contextmanager
def store_faults():
    """The store's and the track's faults as answers: an unreachable store is a 503, never a 500."""
    try:
        yield
    except StoreUnavailable as exc:
        raise ApiError(503, f"the store is unavailable: {exc}", {"Retry-After": RETRY_AFTER_S}) from None
    except ingest.Contended as exc:
        raise ApiError(503, str(exc), {"Retry-After": RETRY_AFTER_S}) from None
    except UnknownTarget as exc:
        raise ApiError(404, str(exc)) from None
    except tracks.Unanswerable as exc:
        raise ApiError(422, str(exc)) from None


async def in_store(work, *args):
    """Run a store call off the event loop, its faults as answers."""
    with store_faults():
        return await run_in_threadpool(work, *args)


def localizers(registry: Registry):
    """The localizer of a stored fix's model ("name@version"; a version no longer served: the name's
    default, the same layout as a rule), for residuals; None when the name is not served either."""

    def localizer_for(model: str) -> Localizer | None:
        for selector in (model, model.rpartition("@")[0]):
            try:
                return registry.resolve(selector).localizer
            except UnknownModel:
                continue
        return None

    return localizer_for
