"""The small-request lane: fixed-path PlainRoutes served past the framework's per-request path.

Before an endpoint runs, Starlette and FastAPI pass a request through about
ten layers: the error, telemetry and body-limit middleware, exception
handling, the exit stack, and every included router's match. For a
one-reading POST /v1/localize those layers cost as much CPU as the answer
itself (docs/benchmarks.md). A PlainRoute (body.py) uses none of them: it
takes the Request, resolves no dependencies, and answers a Response.

So the app hands a request for such a route straight to its endpoint, with
the same metrics middleware and the same exception handlers (errors.py) as
the full path: the answers, status codes, headers and metrics are the same
(tests/service/test_lane.py sends each request both ways). Anything else (a
path with parameters, another method, a mounted root path) takes the full
path, and so does every request while CORS is configured, whose headers
only the framework's middleware writes. The setting `lane` turns it off.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI, Request
from starlette.types import Receive, Scope, Send

from efiln.service.body import PlainRoute
from efiln.service.metrics import MetricsMiddleware


class LaneApp(FastAPI):
    """FastAPI with the lane in front: `open_lane()` after the routes are included."""

    lanes: dict[tuple[str, str], Any] = {}  # none until open_lane
    _lane: MetricsMiddleware

    def open_lane(self) -> None:
        """Every PlainRoute with a fixed path and no dependencies (its router's included), by (path, method)."""
        self.lanes = {
            (route.path, method): route
            for route in served_routes(self.router.routes)
            if isinstance(getattr(route, "original_route", route), PlainRoute)
            and not route.param_convertors
            and not getattr(route, "dependencies", None)
            for method in route.methods
        }
        self._lane = MetricsMiddleware(self._endpoint)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route = self.lanes.get((scope["path"], scope["method"])) if scope["type"] == "http" else None
        if route is None or scope.get("root_path"):
            return await super().__call__(scope, receive, send)
        scope["app"], scope["router"], scope["route"] = self, self.router, route
        await self._lane(scope, receive, send)

    async def _endpoint(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive, send)
        try:
            response = await scope["route"].endpoint(request)  # a PlainRoute's endpoint answers itself
        except Exception as exc:
            handler = self._handler(exc)
            if handler is not None:
                response = await handler(request, exc)
            else:  # a fault: answered by the app's last resort, then raised for the server, as Starlette does
                last_resort: Any = self.exception_handlers[Exception]  # errors.py's: async, as all of them
                await (await last_resort(request, exc))(scope, receive, send)
                raise
        await response(scope, receive, send)

    def _handler(self, exc: Exception):
        """The app's handler for `exc` below the last resort, as Starlette's ExceptionMiddleware looks it up:
        by the exception's classes, nearest first."""
        for cls in type(exc).__mro__:
            if cls is Exception:  # the last resort's
                return None
            if cls in self.exception_handlers:
                return self.exception_handlers[cls]
        return None


def served_routes(routes) -> Iterator:
    """Every route as the app serves it: an included router's own, however deeply included (FastAPI
    keeps an included router whole and serves its routes through contexts that carry the prefix)."""
    for route in routes:
        if hasattr(route, "effective_candidates"):
            yield from served_routes(route.effective_candidates())
        else:
            yield route
