"""Every error is JSON `{"detail": "<what is wrong>"}` (`{"error": ...}` on the
open inference protocol's /v2 routes), never a stack trace."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from efiln.service.body import ApiError, answer
from efiln.service.lane import served_routes

log = logging.getLogger("efiln.service")


def _location(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"


def allowed_methods(app: FastAPI, request: Request) -> list[str]:
    """The methods of the path the request names: of the routes whose path template matches it, those with
    the fewest parameters (so /v1/models/reload is its own path, not a name under /v1/models/{name})."""
    path, served = request.scope["path"], dict[int, set[str]]()
    for route in served_routes(app.router.routes):
        regex, methods = getattr(route, "path_regex", None), getattr(route, "methods", None)
        if regex is not None and methods and regex.match(path):  # a mount (no methods) answers its own 405
            served.setdefault(len(route.param_convertors), set()).update(methods)
    return sorted(served[min(served)]) if served else []


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, exc: ApiError):
        return answer({exc.key: exc.detail}, status_code=exc.status, headers=exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        headers = exc.headers
        allowed = allowed_methods(app, request) if exc.status_code == 405 else []
        if allowed:  # Starlette names the methods of the first route whose path matched
            headers = {**(headers or {}), "Allow": ", ".join(allowed)}
        return answer({"detail": str(exc.detail)}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError):
        problems = [f"{_location(e['loc'])}: {e['msg']}" for e in exc.errors()]
        return answer({"detail": "; ".join(problems)}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return answer({"detail": "internal error; it has been logged"}, status_code=500)
