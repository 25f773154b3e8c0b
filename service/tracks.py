"""Ingest of one target's readings: localize, run the tracking filter, persist; and its smoothed track.

The readings are localized first (outside any transaction). The filter then
advances from the state the previous batch left, so it runs as the store's
plan (`Recording.plan`): two concurrent batches for one vehicle must not both
start from the same state, and sequence numbers are handed out there too. On
SQLite the store plans a stored target's batch ahead, in a read transaction,
and writes it only if nobody wrote the target since; otherwise, and on
PostgreSQL, the plan runs inside the write transaction, under the target's
lock (store.py). Nothing here knows HTTP: faults are domain exceptions, which
the route maps to answers; raised in a plan, they store nothing.

Out-of-order readings. A reading older than the filter's newest state but
within `reorder_s` of it is filtered in time order: the filter reruns from
the state stored with the filtered fix just before it, over it and every
stored raw fix after it, and those filtered fixes are replaced (the store
deletes them and inserts the rerun's with new sequence numbers). The filter
is deterministic and a stored state reloads bit for bit, so the track is the
one in-order posting would have made. Older than the window, a reading is
stored raw, flagged "late", and not filtered (nor is it by a later rerun).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from efiln.service.fixes import Fix, answers, raw_fixes
from efiln.service.registry import Served
from efiln.service.settings import Settings
from efiln.service.store import Batch, History, Plan, Store
from efiln.solver import DEFAULT_Z_STD, Localizer
from efiln.tracking import Estimate, Filtered, FilterParams, Reading, Readings, TrackFilter, TrackState, smooth
from efiln.uncertainty import fisher_covariance

# How far past a page's last fix the smoother reads ahead, s of track time. The smoothed
# estimate at a fix depends on the fixes after it with a weight that decays within seconds:
# on the spiral (10 Hz, the default FilterParams) cutting the look-ahead at 30 s moves it by
# 1e-8 m, at 60 s by 1e-14 m, at 120 s not at all. Without a bound, the first page of a long
# track would read every state to its end.
SMOOTH_HORIZON_S = 120.0

# The bundle that answers a stored fix's model ("name@version"), for residuals; None: not served.
LocalizerFor = Callable[[str], Localizer | None]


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


def fix_covariance(
    localizer: Localizer,
    positions: np.ndarray,
    std: np.ndarray,
    noise: float,
    noise_floor: float = 0.0,
    z_std: np.ndarray | None = None,
    crb_shape: np.ndarray | None = None,
) -> np.ndarray:
    """Each fix's 3x3 covariance (N, 3, 3): the Cramer-Rao covariance's correlations at the fix, scaled to
    the fix's own std (cov_ij = corr_ij std_i std_j).

    Why both: the solver answers a per-axis std only (the posterior's spread, what the client is told and
    what the domain bounds), but the error is not axis-aligned (near the midplane it lies along the
    azimuth, correlated in x and y), and the CRB at the fix, with the request's noise, floor and depth, has
    that shape. Its own scale is the linearization's, which overstates a direction the domain cuts off
    (~1e3 m on the midplane) and ignores the posterior; so the shape is the CRB's and the size the answer's.
    z_std (N,): a measured depth's std where a row has one, NaN where not. crb_shape: the solver's
    `Fixes.crb_shape`, used where it has a row (it has none with a floor or a depth); the rest is computed.
    """
    crb = np.full((len(positions), 3, 3), np.nan)
    if crb_shape is not None and noise_floor == 0 and z_std is None:
        crb[:] = crb_shape
    todo = ~np.isfinite(crb).all(axis=(1, 2))
    information = None if z_std is None else np.where(np.isfinite(z_std), 1.0 / (z_std * z_std), 0.0)
    with np.errstate(all="ignore"):
        if todo.any():
            rows = np.ascontiguousarray(positions[todo].T)
            crb[todo] = np.moveaxis(
                fisher_covariance(localizer.layout, rows, noise, localizer.floor, noise_floor,
                                  None if information is None else information[todo]),
                -1, 0,
            )  # fmt: skip
        scale = np.sqrt(np.einsum("nii->ni", crb))  # (N, 3); any positive scale: only the correlations are kept
        corr = crb / (scale[:, :, None] * scale[:, None, :])
    corr = np.where(np.isfinite(corr), corr, np.eye(3))  # a degenerate row: uncorrelated
    return corr * std[:, :, None] * std[:, None, :]


def residuals(fixes: Sequence[Fix], positions: Sequence[list[float]], localizer_for: LocalizerFor) -> list[float]:
    """|E(p) - m| / |m| of each position against its fix's stored reading, with the fix's own bundle
    (the stored residual where the reading or the bundle is gone: fixes from before revision 0002)."""
    out = [fix.residual for fix in fixes]
    by_model: dict[str, list[int]] = {}
    for i, fix in enumerate(fixes):
        if fix.reading is not None:
            by_model.setdefault(fix.model, []).append(i)
    for model, rows in by_model.items():
        localizer = localizer_for(model)
        if localizer is None:
            continue
        miss = localizer.misfit(np.array([positions[i] for i in rows]), np.array([fixes[i].reading for i in rows]))
        for i, value in zip(rows, miss.tolist(), strict=True):
            out[i] = value
    return out


def reading_of(fix: Fix, bundle: LocalizerFor) -> Reading | None:
    """What the filter updates a raw fix's track on: its reading with the noise stated, through the fix's own
    bundle; None (the filter takes the fix) where any is gone: rows from before revision 0003, a bundle no
    longer served."""
    if fix.reading is None or fix.stated is None:
        return None
    localizer = bundle(fix.model)
    if localizer is None:
        return None
    level, floor, z, z_std = fix.stated
    return Reading(localizer.layout, fix.reading, level, floor, z, z_std, localizer.floor)


def _smoothed(filtered: Fix, e: Estimate) -> Fix:
    """The smoother's estimate at a filtered fix, as a Fix with its seq and reading."""
    return Fix(
        "smoothed",
        float(e.t),
        list(e.position),
        list(e.std),
        filtered.residual,
        filtered.in_domain,
        tuple(e.flags),
        filtered.model,
        list(e.velocity),
        list(e.velocity_std),
        filtered.seq,
        e.cov,
        float(e.mode_probability),
        filtered.reading,
    )


def filtered_fixes(inputs: Sequence[Fix], run: Filtered, misses: list[float]) -> list[Fix]:
    """The filter's estimate at each raw fix of `inputs` as a filtered Fix, with the state after it, packed
    (what `run.estimates()` holds, each part read from the run's arrays at once)."""
    sd = run.std()
    return [
        Fix("filtered", t, p, s, miss, raw.in_domain, flags, raw.model, v, sv, 0, cov, mode, None, state)
        for raw, t, p, s, v, sv, flags, cov, mode, miss, state in zip(
            inputs, run.t.tolist(), run.mean[:, :3].tolist(), sd[:, :3].tolist(), run.mean[:, 3:].tolist(),
            sd[:, 3:].tolist(), run.named_flags(), run.cov[:, :3, :3].tolist(), run.mode_probability.tolist(),
            misses, run.states(), strict=True,
        )
    ]  # fmt: skip


@dataclass
class Localized:
    """One batch localized, before its transaction: its raw fixes in time order, repeats left out, and
    what they hold as arrays, row for row (for the filter to take a batch that is all new in one go)."""

    served: Served
    raw: list[Fix]
    order: list[int]  # each raw fix's item in the request (the request's own numbering)
    repeats: list[dict]  # readings whose time the batch repeats, skipped
    t: np.ndarray  # (n,)
    positions: np.ndarray  # (n, 3)
    cov: np.ndarray  # (n, 3, 3)
    readings: Readings


def localize(
    served: Served,
    times: np.ndarray,
    fields: np.ndarray,
    noise: float,
    noise_floor: float = 0.0,
    z: np.ndarray | None = None,
    z_std: np.ndarray | None = None,
) -> Localized:
    """A batch's raw fixes (checked readings, any order): each with its covariance, reading and stated noise."""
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
    depth_std = None
    if z_sorted is not None:
        depth_std = np.where(np.isfinite(z_sorted), DEFAULT_Z_STD if std_sorted is None else std_sorted, np.nan)
    cov = fix_covariance(served.localizer, fixes.positions, fixes.std, noise, noise_floor, depth_std, fixes.crb_shape)
    stated = np.empty((len(t_sorted), 4))
    stated[:, 0], stated[:, 1] = noise, noise_floor
    stated[:, 2] = np.nan if z_sorted is None else z_sorted
    stated[:, 3] = np.nan if depth_std is None else depth_std
    raw = raw_fixes(t_sorted.tolist(), fixes, served.model, cov, m_sorted, stated)
    level, floor, z_stated, z_std_stated = stated.T
    readings = Readings(served.localizer.layout, m_sorted, level, floor, z_stated, z_std_stated, served.localizer.floor)
    return Localized(served, raw, order.tolist(), repeats, t_sorted, fixes.positions, cov, readings)


@dataclass
class Recording:
    """A localized batch on its way into the store: the plan that filters it onto the target's track from
    what is stored (run by `Store.plan_ahead` in a read transaction, or by `Store.write` inside its own),
    and what the stored batch answers (`ingested`)."""

    first_t: float
    last_t: float
    plan: Plan
    ingested: Callable[[Batch], Ingested]


def recording(
    params: FilterParams,
    target_id: str,
    localized: Localized,
    reorder_s: float = 0.0,
    localizer_for: LocalizerFor | None = None,
) -> Recording:
    """How a localized batch is filtered onto the target's track and stored, raw and filtered fixes in one
    write (see Recording)."""
    served, raw = localized.served, localized.raw
    stored: list[dict] = []  # readings whose time is already stored (a resent batch)

    @functools.cache  # one resolution per model a batch: a rerun asks for each of its fixes
    def bundle(name: str) -> Localizer | None:
        if name == served.model:
            return served.localizer
        return localizer_for(name) if localizer_for else None

    flags = [fix.flags for fix in raw]

    def plan(history: History) -> Batch:
        # The store may plan twice (another process wrote the target between the two): start afresh.
        for fix, own in zip(raw, flags, strict=True):
            fix.flags = own
        stored[:] = [{"t": fix.t, "reason": "duplicate"} for fix in raw if fix.t in history.stored_times]
        fresh = [fix for fix in raw if fix.t not in history.stored_times]
        state = TrackState.from_dict(history.filter_state) if history.filter_state else TrackState()
        newest = -math.inf if state.t is None else state.t
        behind = [fix for fix in fresh if fix.t < newest]
        rerun = None
        if behind and newest - behind[-1].t <= reorder_s:
            window = [fix for fix in behind if newest - fix.t <= reorder_s]
            rerun = history.rerun_from(window[0].t)
            # A rerun needs what revision 0002 stores: without it, these readings stay late.
            if rerun is not None and any(f.cov is None for f in rerun.raw if "late" not in f.flags):
                rerun = None
        reordered = set() if rerun is None else {id(f) for f in behind if newest - f.t <= reorder_s}
        for fix in behind:
            if id(fix) not in reordered:  # beyond the window: stored raw, flagged, never filtered
                fix.flags = (*fix.flags, "late")
        if rerun is None:
            inputs = [fix for fix in fresh if fix.t > newest]
        else:
            state = TrackState() if rerun.state is None else TrackState.load(rerun.state)
            again = [fix for fix in rerun.raw if "late" not in fix.flags]
            inputs = sorted(again + [f for f in fresh if "late" not in f.flags], key=lambda f: f.t)
        track = TrackFilter(params, state)
        if rerun is None and len(inputs) == len(raw):  # the batch, all of it new (as a fleet posts): its arrays
            run = track.run(localized.t, localized.positions, localized.cov, localized.readings)
            misses = served.localizer.misfit(run.mean[:, :3], localized.readings.fields).tolist()
        else:  # fix by fix: a rerun takes stored fixes, maybe of other bundles
            run = track.run(
                [f.t for f in inputs],
                [f.position for f in inputs],
                [f.cov for f in inputs],
                [reading_of(f, bundle) for f in inputs],
            )
            misses = residuals(inputs, run.mean[:, :3].tolist(), bundle)
        if not all(map(math.isfinite, misses)):  # found by fuzzing: a reading of ~1e-150 V/m
            item = {id(fix): i for fix, i in zip(raw, localized.order, strict=True)}
            for fix, miss in zip(inputs, misses, strict=True):
                if not math.isfinite(miss):
                    if id(fix) not in item:
                        continue  # a stored fix's: it was finite when stored, so the bundle changed; keep it
                    raise Unanswerable(item[id(fix)], "residual in float64 at its filtered position")
        filtered = filtered_fixes(inputs, run, misses)
        return Batch(fresh, filtered, track.state.to_dict(), None if rerun is None else rerun.after)

    def ingested(batch: Batch) -> Ingested:
        return Ingested(target_id, len(raw), batch, localized.repeats + stored)

    return Recording(raw[0].t, raw[-1].t, plan, ingested)


def smoothed_track(
    store: Store,
    params: FilterParams,
    target_id: str,
    after: int,
    start: float | None,
    end: float | None,
    limit: int,
    localizer_for: LocalizerFor,
) -> tuple[list[Fix], int]:
    """The page of the filtered track that `after`, `from`, `to` and `limit` select, each fix replaced by its
    Rauch-Tung-Striebel smoothed estimate over the stored states of the window (from the page's first fix to
    `to`, at most SMOOTH_HORIZON_S past its last); fixes stored with no state (before revision 0002) as filtered."""
    page, states, cursor = store.smoothing_window(target_id, after, start, end, limit, SMOOTH_HORIZON_S)
    estimates: dict[float, Estimate] = {}
    run: list[dict] = []
    for _, state in [*states, (math.nan, None)]:  # a missing state ends a run; so does the end
        if state is not None:
            run.append(state)
            continue
        estimates.update((e.t, e) for e in smooth(run, params))
        run = []
    out = [_smoothed(fix, estimates[fix.t]) if fix.t in estimates else fix for fix in page]
    moved = [i for i, (fix, source) in enumerate(zip(out, page, strict=True)) if fix is not source]
    misses = residuals([out[i] for i in moved], [out[i].position for i in moved], localizer_for)
    for i, miss in zip(moved, misses, strict=True):
        out[i].residual = miss
    return out, cursor
