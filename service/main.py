"""The app factory: settings, state, middleware and routes, assembled."""

from __future__ import annotations

import asyncio

from fastapi.middleware.cors import CORSMiddleware
from fastapi.staticfiles import StaticFiles

from efiln import __version__
from efiln.service import errors, schemas, streams
from efiln.service.admission import Admission
from efiln.service.batcher import Batcher
from efiln.service.fit import FitMonitor
from efiln.service.lane import LaneApp
from efiln.service.lifespan import lifespan
from efiln.service.metrics import MetricsMiddleware
from efiln.service.registry import Registry
from efiln.service.routes import aiding, dashboard, exports, forward, health, localize, models, targets, ugps, v2
from efiln.service.routes import streams as stream_routes
from efiln.service.settings import Settings, get_settings
from efiln.service.stats import Stats
from efiln.service.store import Store


def create_app(settings: Settings | None = None) -> LaneApp:
    settings = settings or get_settings()
    # FastAPI's own OpenTelemetry hooks off: /metrics is Prometheus, and asking for a provider on every
    # request is a share of a small request's time.
    app = LaneApp(
        title="EFILN localization service",
        version=__version__,
        lifespan=lifespan,
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    app.state.settings = settings
    app.state.batcher = Batcher(settings.batch_window_ms / 1000)
    app.state.registry = Registry(settings.default_model, settings.models_dir)  # empty until the lifespan has loaded
    # connects on first use; one worker is the store's only writer (a second process on it is caught at commit)
    app.state.store = Store(settings.database_url, settings.migrate_on_start, sole_writer=settings.workers == 1)
    app.state.admission = Admission(settings.ingest_active, settings.ingest_queue_s)
    app.state.ingest_slots = asyncio.Semaphore(settings.ingest_concurrency)
    app.state.ingest_turns = targets.Turns()
    app.state.streams = streams.Hub(app.state.store, settings.stream_poll_s, settings.max_streams)
    app.state.localize_slots = asyncio.Semaphore(settings.localize_concurrency)
    app.state.stats = Stats()  # the v2 statistics extension's counts, both transports'
    app.state.fit = FitMonitor(settings.fit_window, settings.fit_min_readings, settings.drift_confidence)
    errors.install(app)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"], allow_headers=["*"]
        )
    app.add_middleware(MetricsMiddleware)
    for module in (localize, health, models, forward, targets, stream_routes, exports, aiding, ugps, v2, dashboard):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC), name="static")
    schemas.bound_batches(app, settings.max_rows, settings.has_sites)
    if settings.lane:  # off by itself where other middleware (CORS's) must see every request
        app.open_lane()
    return app
