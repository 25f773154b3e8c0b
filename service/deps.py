"""Dependencies as Annotated aliases, so routes say what they need by type.

They are `async def` on purpose: FastAPI runs a plain `def` dependency in a
worker thread, a hop that costs more than a batch-1 localization. The one
route that reads the app state directly is POST /v1/localize, where each
dependency's resolution (~20 us) is a measurable share of a batch-1 request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from efiln.service.registry import Registry
from efiln.service.settings import Settings
from efiln.service.store import Store


async def get_registry(request: Request) -> Registry:
    return request.app.state.registry


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    return request.app.state.store


RegistryDep = Annotated[Registry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
