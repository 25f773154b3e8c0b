"""API keys: `Authorization: Bearer KEY` or `X-API-Key: KEY`.

With EFILN_API_KEYS unset, nothing needs a key. With it set, writes need one,
and reads too when EFILN_PROTECT_READS is true. Admin routes (model reload,
default pin) always need one of EFILN_ADMIN_KEYS, and are off (403) while it
is unset. Keys are compared in constant time and never logged or echoed.
"""

from __future__ import annotations

import hmac

from fastapi import Depends, Request

from efiln.service.body import ApiError
from efiln.service.settings import Settings


def presented_key(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    return request.headers.get("x-api-key")


def key_is_valid(presented: str | None, keys: list[str]) -> bool:
    if presented is None:
        return False
    given = presented.encode()
    # Every key is compared (no early exit), each in constant time.
    matches = [hmac.compare_digest(given, key.encode()) for key in keys]
    return any(matches)


def _check(request: Request, keys: list[str]) -> None:
    presented = presented_key(request)
    if not key_is_valid(presented, keys):
        reason = "an API key is required" if presented is None else "the API key is not valid"
        raise ApiError(401, f"{reason} (Authorization: Bearer KEY or X-API-Key: KEY)", {"WWW-Authenticate": "Bearer"})


async def require_write_key(request: Request) -> None:
    settings: Settings = request.app.state.settings
    if settings.api_keys:
        _check(request, settings.api_keys)


async def require_read_key(request: Request) -> None:
    settings: Settings = request.app.state.settings
    if settings.api_keys and settings.protect_reads:
        _check(request, settings.api_keys)


async def require_admin_key(request: Request) -> None:
    settings: Settings = request.app.state.settings
    if not settings.admin_keys:
        raise ApiError(403, "admin routes are off: set EFILN_ADMIN_KEYS to use them")
    _check(request, settings.admin_keys)


READ_KEY = Depends(require_read_key)
ADMIN_KEY = Depends(require_admin_key)
