"""GET /: the fleet dashboard, one page that polls the API (no CDN, no build step).

The page, its script and its style live in service/static/. Security headers
forbid framing and any script or connection that is not this origin's.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from efiln.service.deps import SettingsDep
from efiln.service.schemas import VALIDATION_ERROR

router = APIRouter(tags=["dashboard"], responses=VALIDATION_ERROR)

STATIC = Path(__file__).resolve().parents[1] / "static"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
}


@lru_cache
def page_template() -> str:
    return (STATIC / "dashboard.html").read_text()


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
async def dashboard(settings: SettingsDep):
    html = page_template().replace("{{STALE_AFTER_S}}", f"{settings.stale_after_s:g}")
    return HTMLResponse(html, headers=SECURITY_HEADERS)
