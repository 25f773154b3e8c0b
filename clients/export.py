"""`efiln export`: a target's track from a running service as a file (GPX, KML, GeoJSON, CSV, MCAP).

It asks /v1/targets/{target}/track.{format} and streams the answer to the file as it arrives, so a
long track needs no more memory here than on the service.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import httpx

FORMATS = ("gpx", "kml", "geojson", "csv", "mcap")


def export(
    target: str,
    format: str,
    url: str = "http://127.0.0.1:8000",
    kind: str = "filtered",
    start: float | None = None,
    end: float | None = None,
    out: str | None = None,
    api_key: str | None = None,
    transport: httpx.BaseTransport | None = None,
) -> Path:
    """Write the export to `out` (default: <target>-<kind>.<format>, as the service names it) and return its
    path. A refusal (404, 409, ...) raises ValueError with the service's reason; no file is left."""
    if format not in FORMATS:
        raise ValueError(f"unknown format {format!r}; expected one of {', '.join(FORMATS)}")
    path = Path(out or f"{target}-{kind}.{format}")
    params: dict[str, str | float] = {"kind": kind}
    if start is not None:
        params["from"] = start
    if end is not None:
        params["to"] = end
    headers = {"X-API-Key": api_key} if api_key else {}
    # No read timeout: a long track streams as fast as the service pages its store, a chunk per page.
    timeout = httpx.Timeout(30.0, read=None)
    with httpx.Client(base_url=url, headers=headers, timeout=timeout, transport=transport) as client:
        with client.stream("GET", f"/v1/targets/{target}/track.{format}", params=params) as answer:
            if answer.status_code != 200:
                raise ValueError(f"{answer.status_code} from {url}: {reason(answer.read())}")
            partial = path.with_name(path.name + ".part")  # the file appears only once it is whole
            try:
                with partial.open("wb") as file:
                    for chunk in answer.iter_bytes():
                        file.write(chunk)
                os.replace(partial, path)
            finally:
                partial.unlink(missing_ok=True)
    return path


def reason(body: bytes) -> str:
    """The service's error detail, or the body as it is."""
    try:
        return str(json.loads(body)["detail"])
    except (ValueError, KeyError, TypeError):
        return body.decode(errors="replace")[:500]
