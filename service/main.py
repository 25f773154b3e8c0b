"""The app factory: settings, bundles, middleware and routes, assembled."""

from __future__ import annotations

import asyncio
import gc
import logging
import signal
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.staticfiles import StaticFiles
from threadpoolctl import threadpool_limits

from efiln import __version__
from efiln.service import errors
from efiln.service.batcher import Batcher
from efiln.service.metrics import MetricsMiddleware
from efiln.service.registry import Registry, ReloadRefused
from efiln.service.routes import dashboard, forward, health, localize, models, targets, v2
from efiln.service.settings import Settings, get_settings
from efiln.service.store import Store, StoreUnavailable

log = logging.getLogger("efiln.service")


async def reload_on_signal(app: FastAPI) -> None:
    """SIGHUP: the same rescan as POST /v1/models/reload; the outcome goes to the log."""
    try:
        await models.reload_models(app)
    except ReloadRefused as exc:
        log.error("%s", exc)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # One BLAS thread per call: large requests are solved two at a time in
        # worker threads, and each ran faster on its own core than both on a
        # shared pool of two (batch 10,000, "refine": false: 59.2 against
        # 48.2 req/s).
        blas_limit = threadpool_limits(1, user_api="blas")
        registry = Registry.scan(settings.models_dir, settings.default_model)
        if registry.ready:
            registry.warm()
        else:
            log.error("default model %r not found under %s", settings.default_model, settings.models_dir)
        app.state.registry = registry
        try:  # an unreachable store must not keep localization down: ingest retries it
            app.state.store.ensure_schema()
        except StoreUnavailable:
            log.error(
                "store %s unreachable at start; localization serves, ingest answers 503 until it returns",
                settings.database_url.split("@")[-1],
            )
        # Everything loaded so far lives as long as the process: keep the
        # cyclic collector from rescanning it on every full collection, and
        # let it run less often (a 10,000-row body parses into 40,000 lists
        # and floats, which would trigger a collection every 700
        # allocations). Measured: both together more than doubled large-batch
        # throughput (bench/service.py).
        gc.freeze()
        gc.set_threshold(50_000, 20, 20)
        loop = asyncio.get_running_loop()
        try:  # only the main thread's loop can take signals (not so in some embedders)
            loop.add_signal_handler(signal.SIGHUP, lambda: loop.create_task(reload_on_signal(app)))
        except (RuntimeError, ValueError, NotImplementedError):
            log.warning("SIGHUP reload unavailable here; POST /v1/models/reload still works")
        yield
        blas_limit.restore_original_limits()
        loop.remove_signal_handler(signal.SIGHUP)
        app.state.store.dispose()

    app = FastAPI(title="EFILN localization service", version=__version__, lifespan=lifespan)
    app.state.settings = settings
    app.state.batcher = Batcher(settings.batch_window_ms / 1000)
    app.state.registry = Registry(settings.default_model, settings.models_dir)  # empty until the lifespan has loaded
    app.state.store = Store(settings.database_url, settings.filter_params)  # connects on first use
    app.state.ingest_slots = asyncio.Semaphore(settings.ingest_concurrency)
    app.state.localize_slots = asyncio.Semaphore(settings.localize_concurrency)
    errors.install(app)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"], allow_headers=["*"]
        )
    app.add_middleware(MetricsMiddleware)
    for module in (localize, health, models, forward, targets, v2, dashboard):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC), name="static")
    return app
