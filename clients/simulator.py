"""`efiln simulate`: a synthetic vehicle that flies a path and posts its readings.

It asks the service for the default bundle's layout and domain, flies the
path at the given speed, reads the field at the given rate with the paper's
noise model, and posts the readings in batches to
/v1/targets/{target}/fixes, in real time unless --fast. Because it knows the
truth, it reports the raw and filtered per-axis errors of what the service
answered: the tracking figure end to end.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
import numpy as np

from efiln import physics, trajectories


def simulate(
    url: str,
    target: str,
    trajectory: str = "spiral",
    speed: float = 1.5,
    rate: float = 10.0,
    noise: float = 0.05,
    batch: int = 10,
    key: str | None = None,
    fast: bool = False,
    seed: int = 0,
    model: str | None = None,
    log=print,
) -> dict:
    if trajectory not in trajectories.TRAJECTORIES:
        raise ValueError(f"unknown trajectory {trajectory!r}; expected one of {sorted(trajectories.TRAJECTORIES)}")
    headers = {"X-API-Key": key} if key else {}
    with httpx.Client(base_url=url, headers=headers, timeout=30) as client:
        models = client.get("/v1/models").raise_for_status().json()["models"]
        info = next(m for m in models if (f"{m['name']}@{m['version']}" == model if model else m["default"]))
        layout = physics.Layout.from_dict(info["layout"])
        domain = physics.Domain.from_dict(info["domain"])
        times, truth = trajectories.fly(trajectories.TRAJECTORIES[trajectory], domain, speed, rate)
        readings = physics.add_noise(physics.field(layout, truth), noise, np.random.default_rng(seed))
        # Real time starts now; a fast replay is a flight that has just ended (no fix from the future).
        start = time.time() - (times[-1] if fast else 0.0)
        raw: dict[float, list[float]] = {}
        filtered: dict[float, list[float]] = {}
        log(
            f"{target}: flying {trajectory} at {speed} m/s, {len(times)} readings at {rate} Hz, {noise:.0%} "
            f"noise -> {url}"
        )
        for first in range(0, len(times), batch):
            chunk = slice(first, first + batch)
            if not fast:  # post each batch when its last reading has been taken
                time.sleep(max(0.0, start + times[chunk][-1] - time.time()))
            body = {
                "readings": [
                    {"t": start + t, "field": f}
                    for t, f in zip(times[chunk].tolist(), readings[chunk].tolist(), strict=False)
                ],
                "noise": noise,
            }
            if model:
                body["model"] = model
            answer = client.post(f"/v1/targets/{target}/fixes", json=body).raise_for_status().json()
            raw.update((f["t"], f["position"]) for f in answer["fixes"])
            filtered.update((f["t"], f["position"]) for f in answer["filtered"])
    stamps = start + times
    summary: dict[str, Any] = {"readings": len(times)}
    for name, fixes in (("raw", raw), ("filtered", filtered)):
        have = np.array([t in fixes for t in stamps.tolist()])
        got = np.array([fixes[t] for t in stamps[have].tolist()])
        summary[f"{name}_mae"] = np.abs(got - truth[have]).mean(axis=0).round(4).tolist() if have.any() else None
    log(
        f"{target}: posted {len(times)} readings; per-axis MAE raw {summary['raw_mae']} m, filtered "
        f"{summary['filtered_mae']} m"
    )
    return summary
