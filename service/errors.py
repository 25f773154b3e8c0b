"""Every error is JSON `{"detail": "<what is wrong>"}` (`{"error": ...}` on the
open inference protocol's /v2 routes), never a stack trace."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from efiln.service.body import ApiError, answer

log = logging.getLogger("efiln.service")


def _location(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"


def allowed_methods(app: FastAPI, request: Request) -> list[str]:
    """Every method some route answers on this path (an included router's routes are looked into)."""
    path = request.scope["path"]
    methods: set[str] = set()
    for route in app.router.routes:
        for candidate in getattr(route, "_effective_candidates", None) or [route]:
            regex = getattr(candidate, "path_regex", None)
            if regex is not None and regex.match(path):
                methods |= getattr(candidate, "methods", None) or set()
    return sorted(methods)


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, exc: ApiError):
        return answer({exc.key: exc.detail}, status_code=exc.status, headers=exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        headers = exc.headers
        if exc.status_code == 405:  # Starlette names only the first route whose path matched
            headers = {**(headers or {}), "Allow": ", ".join(allowed_methods(app, request))}
        return answer({"detail": str(exc.detail)}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError):
        problems = [f"{_location(e['loc'])}: {e['msg']}" for e in exc.errors()]
        return answer({"detail": "; ".join(problems)}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return answer({"detail": "internal error; it has been logged"}, status_code=500)
