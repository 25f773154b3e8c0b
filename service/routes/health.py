"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from efiln.service.body import answer
from efiln.service.deps import RegistryDep, StoreDep
from efiln.service.schemas import VALIDATION_ERROR, Readiness, Status

router = APIRouter(tags=["health"], responses=VALIDATION_ERROR)


@router.get("/healthz", response_model=Status)
async def healthz():
    """200 while the process lives."""
    return answer({"status": "ok"})


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
async def readyz(registry: RegistryDep, store: StoreDep):
    """200 once the default bundle is loaded and warmed; 503 otherwise.

    The store is reported, not required: localization is ready without it."""
    store_up = await run_in_threadpool(store.healthy)
    body = {
        "default_model": registry.default_name,
        "refused_bundles": registry.refused,
        "store": "up" if store_up else f"down: {store.last_error}",
    }
    if registry.ready:
        return answer({"status": "ready", **body})
    return answer({"status": "not ready: default model not loaded", **body}, status_code=503)


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics():
    """Prometheus text format."""
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
