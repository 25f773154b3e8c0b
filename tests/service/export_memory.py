"""`python -m tests.service.export_memory FORMAT [N]`: one export writer over N fixes (default 100,000) in a
fresh process; prints, as JSON, how far the process's peak resident memory rose while it wrote, the bytes
written, and how many pages the writer ever held ahead of its output.

Run as a process of its own (tests/service/test_exports.py) so the peak is the writer's alone, measured as
the kernel counts it (VmHWM, reset through /proc/self/clear_refs; Linux) rather than through tracemalloc,
which slows every allocation of these writers several times over. `--hold` keeps every page the writer is
handed, the failure the test guards against, so the test can show its bound would catch it.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import orjson

from efiln.service import exports, mcap_export
from efiln.service.settings import Settings

T0 = 1_765_600_000.0
WRITERS = {"gpx": exports.gpx, "kml": exports.kml, "geojson": exports.geojson_, "csv": exports.csv_}


def fake_pages(n: int, pulled: list[int], page: int = exports.PAGE) -> Iterator[list[dict]]:
    """n fixes as the track answers them, made a page at a time (the store's pages, without a store);
    `pulled` counts the pages taken."""
    for first in range(0, n, page):
        pulled[0] += 1
        yield [
            {
                "seq": i + 1,
                "t": T0 + i / 10,
                "position": [40.0 + i * 1e-3, 30.0, 70.0],
                "std": [0.1, 0.2, 0.3],
                "residual": 1e-3,
                "in_domain": True,
                "flags": [],
                "model": "efiln@2",
                "velocity": [0.1, 0.0, 0.0],
                "velocity_std": [0.01, 0.01, 0.01],
                "mode_probability": 0.9,
                "cov": [[0.01, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.09]],
                "valid": True,
                "geo": {"lat": 59.91 + i * 1e-8, "lon": 10.75, "depth": 35.0 - 70.0},
            }
            for i in range(first, min(n, first + page))
        ]


def _held(pages: Iterator[list[dict]], kept: list) -> Iterator[list[dict]]:
    for page in pages:
        kept.append(page)
        yield page


def _status(key: str) -> int:
    """A /proc/self/status memory line in bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{key}:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {key} in /proc/self/status")


def measure(fmt: str, n: int, hold: bool = False) -> dict:
    writer = WRITERS.get(fmt, mcap_export.mcap)
    pulled, kept = [0], []
    pages = fake_pages(n, pulled)
    settings = Settings(site_origin="59.91,10.75,35")
    track = exports.Track("auv-1", "filtered", _held(pages, kept) if hold else pages, settings)
    size, chunks, ahead = 0, 0, 0
    Path("/proc/self/clear_refs").write_text("5")  # the peak (VmHWM) starts again from what is resident now
    base = _status("VmRSS")
    for chunk in writer(track):
        size, chunks = size + len(chunk), chunks + 1
        ahead = max(ahead, pulled[0] - chunks)
    return {"rise": _status("VmHWM") - base, "size": size, "pulled": pulled[0], "ahead": ahead}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--hold"]
    result = measure(args[0], int(args[1]) if len(args) > 1 else 100_000, hold="--hold" in sys.argv)
    sys.stdout.write(orjson.dumps(result).decode() + "\n")
