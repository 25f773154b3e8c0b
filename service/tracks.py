"""Ingest of one target's readings: localize, run the tracking filter, persist.

The readings are localized first (outside any transaction). The filter then
runs inside the store's write transaction, under the target's lock, because
it advances from the state the previous batch left: two concurrent batches
for one vehicle must not both start from the same state, and sequence numbers
are handed out there too. Nothing here knows HTTP: faults are domain
exceptions, which the route maps to answers; raised inside the transaction,
they store nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.service.fixes import Fix, answers, raw_fixes
from efiln.service.registry import Served
from efiln.service.settings import Settings
from efiln.service.store import Batch, Store
from efiln.tracking import ConstantVelocityFilter, FilterParams, TrackState


class Unanswerable(ValueError):
    """A reading with no finite answer in float64 (the request's fault, not the server's)."""

    def __init__(self, item: int, what: str) -> None:
        super().__init__(f"'readings' item {item} has no finite {what}")
        self.item = item


@dataclass
class Ingested:
    target_id: str
    readings: int  # of the batch, repeats within it left out
    batch: Batch
    skipped: list[dict]

    def to_json(self, settings: Settings) -> dict:
        return {
            "target_id": self.target_id,
            "fixes": answers(self.batch.raw, settings),
            "filtered": answers(self.batch.filtered, settings),
            "skipped": self.skipped,
        }


def ingest(
    store: Store,
    params: FilterParams,
    target_id: str,
    served: Served,
    times: np.ndarray,
    fields: np.ndarray,
    noise: float,
    noise_floor: float = 0.0,
    z: np.ndarray | None = None,
    z_std: np.ndarray | None = None,
) -> Ingested:
    """Localize one batch (checked readings, any order), filter it onto the target's track and store both."""
    # Time order, and one reading per time: a repeat inside the batch is skipped like a stored one.
    order = np.argsort(times, kind="stable")
    keep = np.ones(len(order), dtype=bool)
    keep[1:] = times[order][1:] != times[order][:-1]
    repeats = [{"t": float(t), "reason": "duplicate"} for t in times[order][~keep]]
    order = order[keep]
    t_sorted, m_sorted = times[order], fields[order]

    z_sorted = None if z is None else z[order]
    std_sorted = None if z_std is None else z_std[order]
    fixes = served.localizer.localize(m_sorted, True, noise, noise_floor, z_sorted, std_sorted)
    bad = fixes.first_unanswerable()
    if bad is not None:
        raise Unanswerable(int(order[bad]), "answer in float64")
    model = f"{served.name}@{served.version}"
    raw = raw_fixes(t_sorted.tolist(), fixes, model)
    stored: list[dict] = []  # readings whose time is already stored (a resent batch)

    def plan(filter_state: dict | None, stored_times: set[float]) -> Batch:
        stored[:] = [{"t": fix.t, "reason": "duplicate"} for fix in raw if fix.t in stored_times]
        state = TrackState.from_dict(filter_state) if filter_state else TrackState()
        track = ConstantVelocityFilter(params, state)
        fresh, filtered_at, estimates = [], [], []
        for i, fix in enumerate(raw):
            if fix.t in stored_times:
                continue
            late = state.t is not None and fix.t <= state.t
            if late:  # the filter does not run backwards: stored raw, flagged
                fix.flags = (*fix.flags, "late")
            else:
                filtered_at.append(i)
                estimates.append(track.update(fix.t, fix.position, fix.std))
            fresh.append(fix)
        filtered = []
        if estimates:
            residuals = served.localizer.misfit(np.asarray([e.position for e in estimates]), m_sorted[filtered_at])
            if not np.isfinite(residuals).all():  # found by fuzzing: a reading of ~1e-150 V/m
                item = int(order[filtered_at[int(np.argmin(np.isfinite(residuals)))]])
                raise Unanswerable(item, "residual in float64 at its filtered position")
            for i, e, residual in zip(filtered_at, estimates, residuals.tolist(), strict=True):
                filtered.append(
                    Fix(
                        "filtered",
                        float(e.t),
                        list(e.position),
                        list(e.std),
                        float(residual),
                        raw[i].in_domain,
                        tuple(e.flags),
                        model,
                        list(e.velocity),
                        list(e.velocity_std),
                    )
                )
        return Batch(fresh, filtered, track.state.to_dict())

    batch = store.ingest(target_id, float(t_sorted[0]), float(t_sorted[-1]), plan)
    return Ingested(target_id, len(raw), batch, repeats + stored)
