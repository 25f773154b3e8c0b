"""The small-request lane: PlainRoutes served past the framework's per-request path.

Before an endpoint runs, Starlette and FastAPI pass a request through about
ten layers: the error, telemetry and body-limit middleware, exception
handling, the exit stack, and every included router's match. For a
one-reading POST /v1/localize those layers cost as much CPU as the answer
itself, and for an ingest batch a share of it (docs/benchmarks.md). A
PlainRoute (body.py) uses none of them: it takes the Request, resolves no
dependencies, and answers a Response.

So the app hands a request for such a route straight to its endpoint, with
the same metrics middleware and the same exception handlers (errors.py) as
the full path: the answers, status codes, headers and metrics are the same
(tests/service/test_lane.py sends each request both ways). A fixed path is
found in a dict; a path with parameters (ingest's target id) by its route's
pattern, where no route ahead of it would take the request (`Lane`).
Anything else (another method, a mounted root path) takes the full path,
and so does every request of an app whose middleware or handlers the lane
would not run as the framework does (`open_lane` says which: CORS's
middleware, for one). The setting `lane` turns it off.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from starlette.routing import compile_path
from starlette.types import Receive, Scope, Send

from efiln.service.body import PlainRoute
from efiln.service.metrics import MetricsMiddleware


@dataclass(frozen=True)
class Lane:
    """A lane route as served (`served`: its pattern and convertors), and the patterns of the routes served
    ahead of it that take its method and could match some of its paths (`ahead`: the router hands a
    request to the first route that takes it; checked per request for a route with path parameters, once
    for a fixed path)."""

    route: PlainRoute
    served: Any
    ahead: tuple[Any, ...]

    def params(self, path: str) -> dict[str, Any] | None:
        """The path's parameters, converted as the router would; None where the route would not get it."""
        found = self.served.path_regex.match(path)
        if found is None or any(regex.match(path) for regex in self.ahead):
            return None
        convert = self.served.param_convertors
        return {name: convert[name].convert(value) for name, value in found.groupdict().items()}


class LaneApp(FastAPI):
    """FastAPI with the lane in front: `open_lane()` after the routes are included."""

    lanes: dict[tuple[str, str], PlainRoute] = {}  # by served path (a pattern's as written) and method
    _fixed: dict[tuple[str, str], PlainRoute] = {}  # none until open_lane
    _by_pattern: dict[str, list[Lane]] = {}  # by method
    _lane: MetricsMiddleware

    def open_lane(self) -> None:
        """The routes the lane serves as the framework would, by (path, method): PlainRoutes with an async
        endpoint, no dependencies and no body limit of their own, that the router would hand the request to.
        None at all unless the app's middleware is the metrics' alone (CORS's is not), its exception handlers
        are async and keyed by class, with a last resort for Exception, and debug is off.

        The candidates are found among the routes as the routers define them; each is then looked for as the
        router serves it, route by route up to its first match. FastAPI builds a router's served routes on
        first use (a pydantic model for every parameter and answer, tens of ms for all of this app's), so
        only the routers up to the lane's last route are built here; the others, on their first request."""
        self.lanes, self._fixed, self._by_pattern = {}, {}, {}
        handlers = self.exception_handlers
        plain_app = (
            not self.debug
            and [m.cls for m in self.user_middleware] == [MetricsMiddleware]
            and Exception in handlers
            and all(isinstance(key, type) and inspect.iscoroutinefunction(h) for key, h in handlers.items())
        )
        candidates = [(r, path) for r, path in defined_routes(self.router.routes) if _plain(r)] if plain_app else []
        for candidate, path in candidates:
            for method in candidate.methods:
                lane = _lane_at(served_routes(self.router.routes), candidate, path, method)
                if lane is not None and candidate.param_convertors:
                    self._by_pattern.setdefault(method, []).append(lane)
                    self.lanes[(path, method)] = candidate
                elif lane is not None and lane.params(path) is not None:  # no route ahead takes its one path
                    self.lanes[(path, method)] = self._fixed[(path, method)] = candidate
        self._lane = MetricsMiddleware(self._endpoint)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route, params = None, {}
        if scope["type"] == "http":
            route = self._fixed.get((scope["path"], scope["method"]))
            if route is None:
                for lane in self._by_pattern.get(scope["method"], ()):
                    if (found := lane.params(scope["path"])) is not None:
                        route, params = lane.route, found
                        break
        if route is None or scope.get("root_path") or self.root_path:
            return await super().__call__(scope, receive, send)
        scope["app"], scope["router"], scope["route"] = self, self.router, route
        scope["endpoint"], scope["path_params"] = route.endpoint, params
        await self._lane(scope, receive, send)

    async def _endpoint(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive, send)
        last_resort: Any = self.exception_handlers[Exception]  # errors.py's (open_lane checked it is async)
        try:
            response = await scope["endpoint"](request)  # a PlainRoute's endpoint answers itself
        except Exception as exc:
            handler = self._handler(exc)
            if handler is None:  # a fault: answered by the last resort, then raised for the server, as Starlette
                await (await last_resort(request, exc))(scope, receive, send)
                raise
            response = await handler(request, exc)
        try:
            await response(scope, receive, send)
        except Exception as exc:  # the answer had begun or the client had gone: logged, and raised, as Starlette
            await last_resort(request, exc)
            raise

    def _handler(self, exc: Exception):
        """The app's handler for `exc` below the last resort, as Starlette's ExceptionMiddleware looks it up:
        by the exception's classes, nearest first."""
        for cls in type(exc).__mro__:
            if cls is Exception:  # the last resort's
                return None
            if cls in self.exception_handlers:
                return self.exception_handlers[cls]
        return None


def _plain(route) -> bool:
    """Whether a route (as defined, or as served) is one the lane may serve: a PlainRoute with an async
    endpoint, and no dependencies nor body limit of its own."""
    original = getattr(route, "original_route", route)
    return (
        isinstance(original, PlainRoute)
        and inspect.iscoroutinefunction(original.endpoint)
        and not getattr(route, "dependencies", None)
        and getattr(route, "max_body_size", None) is None
    )


def _lane_at(routes: Iterable, candidate: PlainRoute, path: str, method: str) -> Lane | None:
    """The lane of a route where it is served at `path` (its path or pattern, prefixed), with the routes
    ahead of it that take `method` and could take some of its requests: any with parameters or with no
    methods of its own (a mount), and a fixed path its pattern matches. None where it is not served there
    as the lane may, or a Host is ahead of it (it takes requests by their host, whatever the path)."""
    ahead: list[Any] = []
    served_pattern = compile_path(path)[0]
    for route in routes:
        if getattr(route, "original_route", route) is candidate and route.path == path:
            return Lane(candidate, route, tuple(ahead)) if _plain(route) else None
        matched = getattr(route, "starlette_route", None) or route  # a Route, Mount or Host served in a context
        regex, methods = getattr(matched, "path_regex", None), getattr(matched, "methods", None)
        if getattr(matched, "host_regex", None) is not None:
            return None
        if regex is None or (methods is not None and method not in methods):
            continue
        fixed = getattr(matched, "param_convertors", None) == {} and methods is not None
        if not fixed or served_pattern.match(matched.path):
            ahead.append(regex)
    return None


def served_routes(routes) -> Iterator:
    """Every route as the app serves it, in order, built as they are reached: an included router's own,
    however deeply included (FastAPI keeps an included router whole and serves its routes through contexts
    that carry the prefix)."""
    for route in routes:
        if hasattr(route, "effective_candidates"):
            yield from served_routes(route.effective_candidates())
        else:
            yield route


def defined_routes(routes, prefix: str = "") -> Iterator[tuple[Any, str]]:
    """Every route as its router defines it (an included router's as it was written), none built, with the
    path it is served at: the prefixes it is included under before its own (as FastAPI's include contexts
    join them)."""
    for route in routes:
        if hasattr(route, "original_router"):
            yield from defined_routes(route.original_router.routes, prefix + route.include_context.prefix)
        else:
            yield route, prefix + getattr(route, "path", "")
