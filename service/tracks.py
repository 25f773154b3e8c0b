"""A target's track: a localized batch planned onto it, and its smoothed track.

The plan is a function of its inputs: what the store holds of the target
(`store.Head`, and `store.Since` when the batch reaches back into the track)
and the new readings, localized; it gives the rows to write and the filter's
state after them (`store.Batch`). Nothing here reads or writes the store or
knows HTTP: faults are domain exceptions, which the route maps to answers.

Out-of-order readings. A reading older than the filter's newest state but
within `reorder_s` of it is filtered in time order: the filter reruns from
the state stored with the filtered fix just before it, over it and every
stored raw fix after it, and those filtered fixes are replaced (deleted, and
the rerun's inserted with new sequence numbers). The filter is deterministic
and a stored state reloads bit for bit, so the track is the one in-order
posting would have made. Older than the window, a reading is stored raw,
flagged "late", and not filtered (nor is it by a later rerun).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from efiln.attitude import Attitude
from efiln.service.fixes import Fix
from efiln.service.fixtable import FixTable
from efiln.service.registry import Served
from efiln.service.store import Batch, Head, Since, Store
from efiln.solver import Fixes, Localizer
from efiln.solver.readings import corrected
from efiln.tracking import Estimate, Filtered, FilterParams, Reading, Readings, TrackFilter, TrackState, smooth
from efiln.uncertainty import fisher_covariance

# How far past a page's last fix the smoother reads ahead, s of track time. The smoothed
# estimate at a fix depends on the fixes after it with a weight that decays within seconds,
# and without a bound the first page of a long track would read every state to its end.
SMOOTH_HORIZON_S = 120.0

# The bundle that answers a stored fix's model ("name@version"); None: not served.
LocalizerFor = Callable[[str], Localizer | None]


# What a new reading lacks when its filtered position has no finite residual (both paths of `plan`).
FILTERED_RESIDUAL = "residual in float64 at its filtered position"


class Unanswerable(ValueError):
    """A reading with no finite answer in float64 (the request's fault, not the server's)."""

    def __init__(self, item: int, what: str) -> None:
        super().__init__(f"'readings' item {item} has no finite {what}")
        self.item = item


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
    `Fixes.crb_shape`, used wherever it has a finite row (a body-frame reading's, whose noise the attitude
    error makes full, and the amortized head's); the rest is computed.
    """
    crb = np.full((len(positions), 3, 3), np.nan)
    if crb_shape is not None:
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
    """|E(p) - m| / |m| of each position against its fix's stored reading, with the fix's own bundle (the
    stored residual where there is none: a fix localized from no reading, a bundle no longer served)."""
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
    """What the filter updates a stored raw fix's track on: its reading with the noise stated, through the
    fix's own bundle; None (the filter takes the fix) for a fix localized from no reading, or a bundle no
    longer served."""
    if fix.reading is None:
        return None
    localizer = bundle(fix.model)
    if localizer is None:
        return None
    assert fix.stated is not None, "a stored reading has its noise stated"
    level, floor, z, z_std = fix.stated
    sensor = localizer.layout.sensor  # the filter's physics is the field itself (see `nominal`)
    field = fix.reading if sensor.identity else sensor.correct(np.asarray(fix.reading)).tolist()
    return Reading(localizer.layout, field, level, floor, z, z_std, localizer.floor)


def bundles(served: Served, localizer_for: LocalizerFor) -> LocalizerFor:
    """The bundle of a fix's model: the batch's own, else the registry's; one lookup a model."""

    @functools.cache  # a rerun asks for each of its fixes
    def bundle(name: str) -> Localizer | None:
        return served.localizer if name == served.model else localizer_for(name)

    return bundle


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


def nominal(
    localizer: Localizer, fields: np.ndarray, scale: float | np.ndarray | None, attitude: Attitude | None
) -> tuple[np.ndarray, np.ndarray]:
    """A batch's readings as the filter updates on them and as they are stored: the field the layout's
    nominal sources give behind each (the sensor's gains and offsets undone and divided by its source
    scale, as the solver does), in the layout frame; and that field as the layout's sensor would read it,
    which is what a stored reading is (a rerun's residual corrects it by the sensor, `Localizer.misfit`).
    A reading at nominal current, in the layout frame, through an identity sensor is stored as it came."""
    scales = None if scale is None else np.broadcast_to(np.asarray(scale, dtype=np.float64), len(fields))
    field = corrected(fields, localizer.layout.sensor, scales)
    if attitude is not None:
        field = attitude.to_layout(field)
    sensor = localizer.layout.sensor
    return field, field if sensor.identity else sensor.measure(field)


@dataclass
class Localized:
    """One batch localized: its raw fixes in time order, one a time, as a table (fixtable.py), and what the
    filter takes of them as arrays, row for row (a batch that is all new goes in one go)."""

    target_id: str
    served: Served
    raw: FixTable
    order: list[int]  # each raw fix's item in the request (the request's own numbering)
    t: np.ndarray  # (n,)
    positions: np.ndarray  # (n, 3)
    cov: np.ndarray  # (n, 3, 3)
    readings: Readings


def localized(
    target_id: str,
    served: Served,
    order: list[int],
    t: np.ndarray,
    fields: np.ndarray,
    fixes: Fixes,
    noise: float,
    noise_floor: float = 0.0,
    z: np.ndarray | None = None,
    z_std: np.ndarray | float | None = None,
    attitude: Attitude | None = None,
    source_scale: float | np.ndarray | None = None,
) -> Localized:
    """A batch's raw fixes from the solver's answers to its readings (in time order, one a time; z (n,):
    a measured depth, NaN where none, and its std): each with its covariance, reading and stated noise.

    A body-frame reading (attitude.stated) is stored turned into the layout frame, with no noise stated:
    the filter updates on its fix and the fix's covariance (the solver's, which carries the attitude
    error), and a rerun's residual reads the layout-frame reading as any other. A reading with a source
    scale is stored as its nominal sources would have made it (`nominal`), its floor divided alike: the
    store keeps no scale, and a rerun needs none."""
    depth_std = None if z is None else np.where(np.isfinite(z), np.asarray(z_std, dtype=np.float64), np.nan)
    cov = fix_covariance(served.localizer, fixes.positions, fixes.std, noise, noise_floor, depth_std, fixes.crb_shape)
    field, stored = nominal(served.localizer, fields, source_scale, attitude)
    stated = np.empty((len(t), 4))
    stated[:, 0] = noise
    stated[:, 1] = noise_floor if source_scale is None else noise_floor / np.asarray(source_scale, dtype=np.float64)
    if attitude is not None:
        stated[attitude.stated, :2] = 0.0
    stated[:, 2] = np.nan if z is None else z
    stated[:, 3] = np.nan if depth_std is None else depth_std
    raw = FixTable(
        "raw", served.model, t, fixes.positions, fixes.std, fixes.residual, fixes.in_domain, fixes.flags, cov,
        reading=stored, stated=stated,
    )  # fmt: skip
    level, floor, z_stated, z_std_stated = stated.T
    readings = Readings(served.localizer.layout, field, level, floor, z_stated, z_std_stated, served.localizer.floor)
    return Localized(target_id, served, raw, order, t, fixes.positions, cov, readings)


@dataclass
class Triage:
    """A batch's raw fixes against the target's stored track: `fresh` are to be stored (those behind the
    filter beyond the window flagged late), and `window` filtered by a rerun from before the first of them."""

    fresh: Sequence[Fix]
    duplicates: list[dict]  # readings whose time is already stored (a resent batch), skipped
    window: list[Fix]
    state: TrackState  # the filter's newest
    all_new: bool = False  # fresh is the whole batch, every reading after the filter's newest

    @property
    def rerun_from(self) -> float | None:
        """Where the stored track must be read from (`Store.since`) to plan the batch; None: no rerun."""
        return self.window[0].t if self.window else None


def triage(head: Head, batch: Localized, reorder_s: float) -> Triage:
    """Which of a batch's readings are stored already, which are new, and which of the new ones are behind
    the filter's newest state, within the window (refiltered) or beyond it (late)."""
    state = TrackState() if head.state is None else TrackState.from_bytes(head.state)
    newest = -math.inf if state.t is None else state.t
    after = not len(batch.t) or batch.t[0] > newest
    if after and (not head.taken or head.taken.isdisjoint(batch.t.tolist())):  # as a fleet posts: tables
        return Triage(batch.raw, [], [], state, all_new=True)
    duplicates = [{"t": fix.t, "reason": "duplicate"} for fix in batch.raw if fix.t in head.taken]
    fresh, window = [], []
    for fix in batch.raw:
        if fix.t in head.taken:
            continue
        if fix.t < newest:
            if newest - fix.t > reorder_s:  # beyond the window: stored raw, flagged, never filtered
                fix = dataclasses.replace(fix, flags=(*fix.flags, "late"))
            else:
                window.append(fix)
        fresh.append(fix)
    return Triage(fresh, duplicates, window, state)


@dataclass
class Plan:
    batch: Batch
    skipped: list[dict]
    # the filter's normalized innovations squared of the batch's own new updates that a depth
    # over-determines (4 degrees of freedom: a reading and its depth), the track's drift evidence
    innovations: np.ndarray = dataclasses.field(default_factory=lambda: np.empty(0))


def plan(params: FilterParams, batch: Localized, triaged: Triage, since: Since | None, bundle: LocalizerFor) -> Plan:
    """The rows a batch writes onto the target's stored track, and the filter's state after them (since:
    the track from `triaged.rerun_from` on, where it has one). Raises Unanswerable for a new reading whose
    filtered residual is not finite."""
    if triaged.all_new:
        return _all_new(params, batch, triaged)
    fresh, state, replace_after = triaged.fresh, triaged.state, None
    if triaged.window:
        assert since is not None and since.after < triaged.window[0].t, "a rerun starts before its readings"
        state = TrackState() if since.state is None else TrackState.from_bytes(since.state)
        again = [fix for fix in since.raw if "late" not in fix.flags]
        inputs = sorted(again + [f for f in fresh if "late" not in f.flags], key=lambda f: f.t)
        replace_after = since.after
    else:
        newest = -math.inf if state.t is None else state.t
        inputs = [fix for fix in fresh if fix.t > newest]
    track = TrackFilter(params, state)
    run = track.run(  # fix by fix: a rerun takes stored fixes, maybe of other bundles
        [f.t for f in inputs], [f.position for f in inputs], [f.cov for f in inputs],
        [reading_of(f, bundle) for f in inputs],
    )  # fmt: skip
    misses = residuals(inputs, run.mean[:, :3].tolist(), bundle)
    if not all(map(math.isfinite, misses)):  # found by fuzzing: a reading of ~1e-150 V/m
        item = {id(fix): i for fix, i in zip(batch.raw, batch.order, strict=True)}
        for fix, miss in zip(inputs, misses, strict=True):
            # (a stored fix's was finite when stored, so its bundle changed since: kept)
            if not math.isfinite(miss) and id(fix) in item:
                raise Unanswerable(item[id(fix)], FILTERED_RESIDUAL)
    filtered = filtered_fixes(inputs, run, misses)
    new = {id(fix) for fix in fresh}  # a rerun's stored fixes were counted when they came
    own = np.fromiter((id(fix) in new for fix in inputs), dtype=bool, count=len(inputs))
    innovations = run.nis[own & (run.nis_dof == 4)]
    batch_out = Batch(batch.target_id, fresh, filtered, track.state.to_bytes(), replace_after, state_t=track.state.t)
    return Plan(batch_out, triaged.duplicates, innovations)


def _all_new(params: FilterParams, batch: Localized, triaged: Triage) -> Plan:
    """`plan` of a batch that is all new: the filter fed the batch's arrays, its fixes kept as tables."""
    track = TrackFilter(params, triaged.state)
    run = track.run(batch.t, batch.positions, batch.cov, batch.readings)
    sensor, fields = batch.served.localizer.layout.sensor, batch.readings.fields  # the field, corrected
    misses = batch.served.localizer.misfit(run.mean[:, :3], fields if sensor.identity else sensor.measure(fields))
    unanswerable = ~np.isfinite(misses)
    if unanswerable.any():  # found by fuzzing: a reading of ~1e-150 V/m
        raise Unanswerable(batch.order[int(np.argmax(unanswerable))], FILTERED_RESIDUAL)
    sd, raw = run.std(), batch.raw
    filtered = FixTable(
        "filtered", raw.model, run.t, run.mean[:, :3], sd[:, :3], misses, raw.in_domain, run.named_flags(),
        run.cov[:, :3, :3], run.mean[:, 3:], sd[:, 3:], run.mode_probability, state=run.packed,
    )  # fmt: skip
    out = Batch(batch.target_id, raw, filtered, track.state.to_bytes(), state_t=track.state.t)
    return Plan(out, triaged.duplicates, run.nis[run.nis_dof == 4])


def _smoothed(filtered: Fix, e: Estimate) -> Fix:
    """The smoother's estimate at a filtered fix, as a Fix with its seq and reading."""
    return Fix(
        "smoothed", float(e.t), list(e.position), list(e.std), filtered.residual, filtered.in_domain,
        tuple(e.flags), filtered.model, list(e.velocity), list(e.velocity_std), filtered.seq, e.cov,
        float(e.mode_probability), filtered.reading,
    )  # fmt: skip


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
    `to`, at most SMOOTH_HORIZON_S past its last)."""
    page, states, cursor = store.smoothing_window(target_id, after, start, end, limit, SMOOTH_HORIZON_S)
    estimates = {e.t: e for e in smooth([state for _, state in states], params)}
    out = [_smoothed(fix, estimates[fix.t]) for fix in page]
    for fix, miss in zip(out, residuals(out, [fix.position for fix in out], localizer_for), strict=True):
        fix.residual = miss
    return out, cursor
