"""The one per-fix record: what the store persists and a Fix answer encodes.

The solver hands a batch as `efiln.solver.Fixes` (arrays); a fix on its way
into the store and out of it as JSON is a `Fix`. `schemas.Fix` only
describes it in the OpenAPI document (a test holds the two to the same fields).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from efiln.solver import Fixes


@dataclass(slots=True)
class Fix:
    kind: str  # "raw" (the localizer's) or "filtered" (the tracking filter's)
    t: float
    position: list[float]
    std: list[float]
    residual: float
    in_domain: bool
    flags: tuple[str, ...]
    model: str  # name@version of the bundle that localized it
    velocity: list[float] | None = None  # filtered fixes only
    velocity_std: list[float] | None = None
    seq: int = 0  # the target's sequence number, handed out by the store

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
        if self.kind == "filtered":
            fix["velocity"] = self.velocity
            fix["velocity_std"] = self.velocity_std
        return fix

    @classmethod
    def from_json(cls, fix: dict[str, Any]) -> Fix:
        kind = "filtered" if "velocity" in fix else "raw"
        values = {**fix, "flags": tuple(fix["flags"])}
        return cls(kind=kind, **values)


def raw_fixes(times: list[float], fixes: Fixes, model: str) -> list[Fix]:
    """The solver's batch as one raw Fix per reading."""
    return [
        Fix("raw", t, p, s, r, d, f, model)
        for t, p, s, r, d, f in zip(
            times,
            fixes.positions.tolist(),
            fixes.std.tolist(),
            fixes.residual.tolist(),
            fixes.in_domain.tolist(),
            fixes.flags,
            strict=True,
        )
    ]
