"""The one per-fix record: what the store persists and a Fix answer encodes.

The solver hands a batch as `efiln.solver.Fixes` (arrays); a fix on its way
into the store and out of it as JSON is a `Fix`. `schemas.Fix` only
describes it in the OpenAPI document (a test holds the two to the same fields).

A stored fix is what the solver and the filter said; its answer adds what
follows from that and the settings in force: `valid` (efiln.solver.valid on
the stored in_domain, flags and std) and, where the fix's model has a site,
`geo` {lat, lon, depth}. `answers` adds both to a whole page at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np

from efiln.geo import Site
from efiln.service.settings import Settings
from efiln.solver import valid


@dataclass(slots=True)
class Fix:
    kind: str  # "raw" (the localizer's), "filtered" (the tracking filter's) or "smoothed" (its RTS smoother's)
    t: float
    position: list[float]
    std: list[float]
    residual: float
    in_domain: bool
    flags: tuple[str, ...]
    model: str  # name@version of the bundle that localized it
    velocity: list[float] | None = None  # filtered and smoothed fixes only
    velocity_std: list[float] | None = None
    seq: int = 0  # the target's sequence number, handed out by the store
    cov: list[list[float]] | None = None  # 3x3 position covariance, m^2 (raw: the one the filter was fed)
    mode_probability: float | None = None  # filtered and smoothed: the manoeuvre model's probability
    reading: list[float] | None = None  # raw: the field it was localized from, V/m (stored, not answered)
    state: bytes | None = None  # filtered: the TrackState after it, packed (stored, not answered)
    # raw: the reading's noise and depth as stated, [noise, noise_floor, z, z_std] (NaN: no depth), for the filter
    stated: list[float] | None = None

    def to_json(self) -> dict[str, Any]:
        fix = {
            "seq": self.seq,
            "t": self.t,
            "position": self.position,
            "std": self.std,
            "residual": self.residual,
            "in_domain": self.in_domain,
            "flags": list(self.flags),
            "model": self.model,
        }
        if self.kind != "raw":
            fix["velocity"] = self.velocity
            fix["velocity_std"] = self.velocity_std
            fix["mode_probability"] = self.mode_probability
        fix["cov"] = self.cov
        return fix

    @classmethod
    def from_json(cls, fix: dict[str, Any]) -> Fix:
        kind = "filtered" if "velocity" in fix else "raw"
        values = {**fix, "flags": tuple(fix["flags"])}
        return cls(kind=kind, **values)


# What an answer adds to the stored record (schemas.Fix describes both), and
# what of the record it leaves out.
ANSWERED = ("valid", "geo")
UNANSWERED = ("kind", "reading", "state", "stated")


def answers(fixes: Sequence[Fix], settings: Settings) -> list[dict[str, Any]]:
    """The fixes as JSON answers: each stored record with `valid`, and `geo` where its model has a site."""
    out = [fix.to_json() for fix in fixes]
    if not fixes:
        return out
    n = len(fixes)
    ok = valid(
        np.array([f.in_domain for f in fixes], dtype=bool),
        [f.flags for f in fixes],
        np.fromiter(chain.from_iterable([f.std for f in fixes]), dtype=np.float64, count=3 * n).reshape(n, 3),
        settings.valid_max_std,
    )
    for answer, is_valid in zip(out, ok.tolist(), strict=True):
        answer["valid"] = is_valid
    # A page holds a model or two: their sites looked up once (most have none: no geo at all).
    sites = {model: settings.site_for(model) for model in {f.model for f in fixes}}
    for model, site in sites.items():
        if site is None:
            continue
        rows = [i for i, fix in enumerate(fixes) if fix.model == model]
        add_geo([out[i] for i in rows], np.array([fixes[i].position for i in rows], dtype=np.float64), site)
    return out


def add_geo(answers: Sequence[dict[str, Any]], positions: np.ndarray, site: Site) -> None:
    """Each answer's `geo` {lat, lon, depth}: its position (N, 3) on the Earth, by the site of its model."""
    if not len(answers):
        return
    for answer, (lat, lon, depth) in zip(answers, site.to_geodetic(positions).tolist(), strict=True):
        answer["geo"] = {"lat": lat, "lon": lon, "depth": depth}
