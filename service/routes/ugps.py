"""The Water Linked Underwater GPS API of a target, under /ugps/{target_id}/api, for the targets listed in
EFILN_UGPS_TARGETS (any other: 404), so that Water Linked's BlueOS extension run with
`--ugps_host http://host:8000/ugps/<target>` works unchanged (docs/ugps.md).

The extension sends no key, so these routes take none, reads and PUTs alike: opting a target in is a choice
for a vehicle's private network. Every other route keeps its keys. The answers are efiln.service.ugps's.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Any

from fastapi import APIRouter, Depends

from efiln.geo import Site
from efiln.service import aiding, ugps
from efiln.service.body import ApiError
from efiln.service.deps import SettingsDep, StoreDep, TargetId, in_store, store_faults
from efiln.service.fixes import answers
from efiln.service.schemas.ugps import (
    NO_SITE,
    PUT_ERRORS,
    READ_ERRORS,
    About,
    AboutJSON,
    AcousticJSON,
    AcousticPosition,
    ApiVersion,
    ApiVersionJSON,
    Configuration,
    ConfigurationJSON,
    ExternalDepth,
    ExternalOrientation,
    Operation,
    OperationJSON,
    OrientationJSON,
    SatelliteJSON,
    SatellitePosition,
    VendorJSON,
)
from efiln.service.settings import Settings
from efiln.service.store import Store, UnknownTarget

router = APIRouter(prefix="/ugps/{target_id}/api", tags=["ugps"])
WITH_SITE = READ_ERRORS | {409: NO_SITE}
NO_SITE_DETAIL = "no site is set (EFILN_SITE_ORIGIN): the Underwater GPS API has no position on the Earth to give"


async def opted_in(target_id: TargetId, settings: SettingsDep) -> str:
    """The target, if EFILN_UGPS_TARGETS lists it; 404 otherwise."""
    if target_id not in settings.ugps_targets:
        why = "add it to EFILN_UGPS_TARGETS" if settings.ugps_targets else "EFILN_UGPS_TARGETS is empty: the API is off"
        raise ApiError(404, f"no Underwater GPS API for target {target_id!r}: {why}")
    return target_id


Target = Annotated[str, Depends(opted_in)]


def vendor(kind: type[VendorJSON], content: dict[str, Any]) -> VendorJSON:
    return kind(content)


def _latest(store: Store, target_id: str, kind: str):
    try:
        return store.latest(target_id, kind)
    except UnknownTarget:  # no target or no fix of the kind yet: no data, not an error
        return None


async def newest(store: Store, settings: Settings, target_id: str, kind: str) -> dict[str, Any] | None:
    """The target's newest fix of `kind` as /latest answers it (valid, geo), or None."""
    fix = await in_store(_latest, store, target_id, kind)
    return None if fix is None else answers([fix], settings)[0]


def site_of(settings: Settings, fix: dict[str, Any] | None) -> Site | None:
    """The site of the fix's model (no fix: the default model's), as the fix's geo used."""
    return settings.site_for(fix["model"] if fix else settings.default_model)


async def heading(store: Store, settings: Settings, target_id: str) -> float:
    """The heading of the target's newest aiding attitude, -1 if none is current."""
    rows = await in_store(store.read_aiding, target_id, math.inf, math.inf, True)  # the newest of each series
    return ugps.orientation(rows, time.time(), settings.ugps_max_age_s)


@router.get("/", response_model=ApiVersion, response_class=ApiVersionJSON, responses=READ_ERRORS)
async def api_version(target: Target):
    """The API versions served: v1."""
    return vendor(ApiVersionJSON, {"versions": ["v1"]})


@router.get("/v1/about", response_model=About, response_class=AboutJSON, responses=READ_ERRORS)
@router.get("/v1/about/", response_class=AboutJSON, include_in_schema=False)  # the extension's spelling
async def about(target: Target):
    """What serves the API: EFILN and its version."""
    return vendor(AboutJSON, ugps.about())


@router.get("/v1/config/generic", response_model=Configuration, response_class=ConfigurationJSON, responses=READ_ERRORS)
async def config_generic(target: Target, settings: SettingsDep):
    """A static topside: the site's origin and heading, the compass as EFILN_UGPS_COMPASS says."""
    site = settings.site_for(settings.default_model)
    return vendor(ConfigurationJSON, ugps.configuration(site, settings.ugps_compass))


async def _acoustic(target_id: str, kind: str, store: Store, settings: Settings) -> VendorJSON:
    fix = await newest(store, settings, target_id, kind)
    answer = ugps.acoustic(fix, site_of(settings, fix), time.time(), settings.ugps_max_age_s)
    return vendor(AcousticJSON, answer)


@router.get(
    "/v1/position/acoustic/filtered",
    response_model=AcousticPosition,
    response_class=AcousticJSON,
    responses=READ_ERRORS,
)
async def acoustic_filtered(target: Target, store: StoreDep, settings: SettingsDep):
    """The newest filtered fix in the acoustic frame."""
    return await _acoustic(target, "filtered", store, settings)


@router.get(
    "/v1/position/acoustic/raw", response_model=AcousticPosition, response_class=AcousticJSON, responses=READ_ERRORS
)
async def acoustic_raw(target: Target, store: StoreDep, settings: SettingsDep):
    """The newest raw fix (the localizer's, unfiltered) in the acoustic frame."""
    return await _acoustic(target, "raw", store, settings)


@router.get("/v1/position/global", response_model=SatellitePosition, response_class=SatelliteJSON, responses=WITH_SITE)
async def position_global(target: Target, store: StoreDep, settings: SettingsDep):
    """The newest filtered fix's lat/lon, the vehicle's heading as last PUT, course and speed from the
    filter's velocity; 409 without a site."""
    fix = await newest(store, settings, target, "filtered")
    site = site_of(settings, fix)
    if site is None:
        raise ApiError(409, NO_SITE_DETAIL)
    answer = ugps.satellite(fix, site, await heading(store, settings, target), time.time(), settings.ugps_max_age_s)
    return vendor(SatelliteJSON, answer)


@router.get("/v1/position/master", response_model=SatellitePosition, response_class=SatelliteJSON, responses=WITH_SITE)
async def position_master(target: Target, store: StoreDep, settings: SettingsDep):
    """The topside: the site's origin and heading; 409 without a site."""
    site = site_of(settings, await newest(store, settings, target, "filtered"))
    if site is None:
        raise ApiError(409, NO_SITE_DETAIL)
    return vendor(SatelliteJSON, ugps.master(site))


@router.put(
    "/v1/external/depth", response_model=Operation, response_class=OperationJSON, responses=PUT_ERRORS | {409: NO_SITE}
)
async def put_depth(target: Target, payload: ExternalDepth, store: StoreDep, settings: SettingsDep):
    """The vehicle's depth, stored as an aiding sample at the time it arrived (the site's local z); the
    temperature is checked and not kept. 409 without a site (a depth needs one to become a z)."""
    site = settings.site_for(settings.default_model)
    if site is None:
        raise ApiError(409, NO_SITE_DETAIL)
    samples = ugps.depth_samples(time.time(), payload.depth, site)
    with store_faults():
        await aiding.store_samples(store, target, samples, settings, off_loop=False)
    return vendor(OperationJSON, {"success": True})


@router.put("/v1/external/orientation", response_model=Operation, response_class=OperationJSON, responses=PUT_ERRORS)
async def put_orientation(target: Target, payload: ExternalOrientation, store: StoreDep, settings: SettingsDep):
    """The vehicle's heading, stored as an aiding attitude at the time it arrived (roll and pitch 0 with
    EFILN_UGPS_LEVEL_STD_DEG as their std); -1 (no heading) stores nothing."""
    samples = ugps.heading_samples(time.time(), payload.orientation, settings.ugps_level_std_deg)
    if samples is not None:
        with store_faults():
            await aiding.store_samples(store, target, samples, settings, off_loop=False)
    return vendor(OperationJSON, {"success": True})


@router.get(
    "/v1/external/orientation",
    response_model=ExternalOrientation,
    response_class=OrientationJSON,
    responses=READ_ERRORS,
)
async def get_orientation(target: Target, store: StoreDep, settings: SettingsDep):
    """The heading as last reported (the newest aiding attitude's yaw), -1 if none is current."""
    return vendor(OrientationJSON, {"orientation": await heading(store, settings, target)})
