"""Prometheus metrics, recorded by a plain ASGI middleware (cheap per request).

Routes label their answers with the model they used by setting
scope["efiln.model"]; the middleware reads it when the answer is sent.
"""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import Counter, Gauge, Histogram

REQUESTS = Counter("efiln_requests_total", "HTTP requests", ["route", "method", "status", "model"])
LATENCY = Histogram(
    "efiln_request_seconds",
    "HTTP request latency",
    ["route", "method"],
    buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
)
ROWS = Counter("efiln_rows_total", "Readings localized or positions forwarded", ["route", "model"])
# How many writes (ingest batches) each SQLite commit carried: the store's group commit, under load.
GROUP_COMMIT = Histogram(
    "efiln_store_group_writes", "Writes committed together by one SQLite commit", buckets=(1, 2, 4, 8, 16, 32, 64)
)
# Ingest batches read and planned again because their commit found the target stored by another writer
# since (replicas posting one target at once).
REPLANS = Counter("efiln_ingest_replans", "Ingest batches planned again after another writer stored their target")
# Admission (admission.py): batches waiting for a turn, and those answered 429 after waiting too long.
INGEST_WAITING = Gauge("efiln_ingest_waiting", "Ingest batches waiting for a turn in the pipeline")
INGEST_REFUSED = Counter("efiln_ingest_refused", "Ingest batches answered 429: still waiting after ingest_queue_s")

# Drift (fit.py): each served bundle's window of the chi-square of readings a depth over-determines.
FIT_READINGS = Gauge("efiln_fit_readings", "Readings with a depth in the drift window", ["model", "version"])
FIT_CHI2_PER_DOF = Gauge(
    "efiln_fit_chi2_per_dof", "Mean winsorized chi-square of the drift window (about 1 on a true layout)",
    ["model", "version"],
)  # fmt: skip
FIT_DRIFT = Gauge(
    "efiln_fit_drift", "1 when the readings' or the tracks' drift window is past its quantile", ["model", "version"]
)  # fmt: skip
FIT_TRACK_NIS = Gauge(
    "efiln_fit_track_nis_per_dof", "Mean winsorized innovation squared per dof of the tracks' updates with a depth",
    ["model", "version"],
)  # fmt: skip


class MetricsMiddleware:
    def __init__(self, app):
        self.app = app
        # Each label set's children, found once: labels() validates and locks on every call, a share of a
        # small request's time. As many entries as the metrics have series.
        self._children: dict[tuple, tuple] = {}
        self._rows: dict[tuple, Any] = {}  # the rows counter's children, made on a route's first rows

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500

        async def send_and_record(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            key = (route, scope["method"], status, scope.get("efiln.model", ""))
            requests, latency = self._children.get(key) or self._children.setdefault(key, _children(*key))
            requests.inc()
            latency.observe(time.perf_counter() - start)
            rows = scope.get("efiln.rows")
            if rows:
                counted = (route, key[3])
                (self._rows.get(counted) or self._rows.setdefault(counted, ROWS.labels(*counted))).inc(rows)


def _children(route: str, method: str, status: int, model: str) -> tuple:
    """The series a request with these labels counts in: requests and latency."""
    return REQUESTS.labels(route, method, str(status), model), LATENCY.labels(route, method)
