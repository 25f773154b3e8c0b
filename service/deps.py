"""Dependencies as Annotated aliases, so routes say what they need by type.

They are `async def` on purpose: FastAPI runs a plain `def` dependency in a
worker thread, a hop that costs more than a small localization. POST
/v1/localize and target ingest resolve none (PlainRoutes): they call `resolve_model` themselves.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from efiln.service.body import ApiError
from efiln.service.registry import Registry, Served, UnknownModel
from efiln.service.settings import Settings
from efiln.service.store import Store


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
