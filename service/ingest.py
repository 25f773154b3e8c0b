"""Ingest of one target's readings, top to bottom: decode -> solve -> plan -> commit -> encode.

    decode   the body into a job of readings in time order, one a time (`decode`)
    solve    pipeline.solve, as every route that localizes (the batcher included)
    plan     tracks.triage and tracks.plan: from what the store holds of the target (`Store.head`, and
             `Store.since` where the batch reaches back into the track) to the rows to write and the
             filter's state after them; a function of its inputs
    commit   Store.commit(batch, expected): written whole only if the target's last_seq is still the one
             the plan started from; else read again and plan again (`record`, one loop)
    encode   the stored fixes as the answer, 201 once the commit is on disk

A body up to the setting ingest_inline_bytes goes through on the event loop,
and only its commit leaves it, for SQLite's writer thread, which commits
every write queued at once: Python spread over many threads spends its time
handing the GIL between them. A larger body runs each step in a worker
thread: its decode, plan and store reads a few at a time (ingest_concurrency),
its solve under the solver's own bound (localize_concurrency, as every route
that localizes), and the building of its commit's rows.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi import Request, Response
from starlette.concurrency import run_in_threadpool

from efiln.service import aiding, attitude_input, body, pipeline, tracks
from efiln.service.admission import Turn
from efiln.service.body import ApiError, answer
from efiln.service.fixtable import answers
from efiln.service.metrics import REPLANS
from efiln.service.registry import Served
from efiln.service.settings import Settings, TrackSettings
from efiln.service.store import Batch, Store, TargetMoved
from efiln.solver import DEFAULT_Z_STD, check_readings

AIDING = frozenset({"z", "z_std", "depth", "depth_std"})  # what a reading may carry besides t and field
OPTIONAL = AIDING | attitude_input.READING_KEYS  # ... and its frame: attitude, attitude_q, attitude_std, frame
OPTIONAL |= {"source_scale"}  # ... and its source's measured over nominal current
# Commits a batch tries before its answer is a 503: each one lost means another writer's batch of the
# target was committed meanwhile (replicas posting one target at once, where two replicas that are both
# busy with it each win about half the time).
COMMIT_ATTEMPTS = 32


class Contended(RuntimeError):
    """Other writers kept storing the target between this batch's plan and its commit (503, retry later)."""


@dataclass
class IngestJob(pipeline.Job):
    """A batch of readings to localize, in time order, one a time."""

    t: np.ndarray = field(default_factory=lambda: np.empty(0))  # (n,) s
    order: list[int] = field(default_factory=list)  # each reading's item in the request
    repeats: list[dict] = field(default_factory=list)  # readings whose time the batch repeats, skipped
    frames: attitude_input.Stated | None = None  # each reading's own attitude and frame; None: all layout-frame

    def item(self, row: int) -> str:
        return f"'readings' item {self.order[row]}"


def reading_depths(readings: list[dict], site, keys: set[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Each reading's own z or depth (NaN where it has none) and std; (None, None) when none has one (keys:
    every key of every reading)."""
    if AIDING.isdisjoint(keys):
        return None, None
    z, std = np.full(len(readings), np.nan), np.full(len(readings), DEFAULT_Z_STD)
    for i, item in enumerate(readings):
        try:
            one = {k: [v] if k in ("z", "depth") and v is not None else v for k, v in item.items() if k in AIDING}
            value, spread = body.depth_aiding(one, 1, site)
        except ApiError as exc:
            raise ApiError(exc.status, f"'readings' item {i}: {exc.detail}") from None
        if value is not None:
            z[i] = value[0]
            if spread is not None:
                std[i] = float(np.asarray(spread).reshape(-1)[0])
    return z, std


def reading_scales(payload: dict, default: float | None, keys: set[str]) -> float | np.ndarray | None:
    """The batch's source scales: each reading's own, else the request's, else `default` (the model's
    setting; None: nominal); a number for all, or (n,) in the request's order where a reading states one."""
    request = payload.get("source_scale")
    if isinstance(request, list):
        raise ApiError(422, f"'source_scale' must be {body.SCALE} for the batch (each reading may state its own)")
    scale = body.source_scale(request, "source_scale", 1, default)
    if "source_scale" not in keys:
        return scale
    readings = payload["readings"]
    own = [item.get("source_scale") for item in readings]
    return body.source_scale(own, "readings[].source_scale", len(own), None if scale is None else float(scale))


def decode(raw: bytes, settings: Settings, resolve: Callable[[str | None], Served]) -> IngestJob:
    payload = body.parse_json_object(raw)
    body.unknown_keys(payload, {"readings", "model", "noise", "noise_floor", "source_scale"})
    times, fields = body.timed_vectors(payload, "readings", settings.max_rows, "field", OPTIONAL)
    noise = body.optional_noise(payload, settings.ingest_noise)
    with pipeline.refused("readings", 422):
        check_readings(fields)
    served = resolve(body.optional_model(payload))
    floor = body.optional_floor(payload)
    keys = set().union(*payload["readings"])  # every key of every reading, in one pass
    z, z_std = reading_depths(payload["readings"], settings.site_for(served.name), keys)
    frames = attitude_input.reading_attitudes(payload["readings"], keys)
    scale = reading_scales(payload, settings.source_scale_for(served.name), keys)
    # Time order, and one reading per time: a repeat inside the batch is skipped like a stored one.
    order = np.argsort(times, kind="stable")
    keep = np.ones(len(order), dtype=bool)
    keep[1:] = times[order][1:] != times[order][:-1]
    repeats = [{"t": float(t), "reason": "duplicate"} for t in times[order][~keep]]
    order = order[keep]
    return IngestJob(
        served, fields[order], True, noise, noise_floor=floor,
        z=None if z is None else z[order], z_std=None if z_std is None else z_std[order],
        t=times[order], order=order.tolist(), repeats=repeats, frames=None if frames is None else frames.rows(order),
        source_scale=scale[order] if isinstance(scale, np.ndarray) else scale,
    )  # fmt: skip


async def aid(job: IngestJob, store: Store, target_id: str, settings: Settings, off_loop: bool) -> None:
    """The batch's attitude (job.attitude): body-frame readings without an attitude (or a z or depth) of their
    own take the target's aiding at their t; a 422 naming the first with no attitude in reach, before
    anything is solved or stored."""
    frames = job.frames
    if frames is None or frames.body is None or not frames.body.any():
        return
    need_attitude = frames.body & np.isnan(frames.degrees).any(axis=1)
    need_z = frames.body & (True if job.z is None else np.isnan(job.z))
    rows = np.flatnonzero(need_attitude | need_z)
    if rows.size:
        aided = await aiding.lookup(store, target_id, job.t[rows], settings, off_loop)
        take = need_attitude[rows]
        frames.degrees[rows[take]] = aided.attitude_deg[take]
        own_std = ~np.isnan(frames.std[rows[take]])  # a reading's own std wins over the aiding's
        frames.std[rows[take]] = np.where(own_std, frames.std[rows[take]], aided.attitude_std_deg[take])
        missing = need_attitude & np.isnan(frames.degrees).any(axis=1)
        if missing.any():
            raise ApiError(
                422, f"{job.item(int(np.argmax(missing)))} is body-frame and has no attitude: none of its own, and "
                f"no aiding of target {target_id!r} within {settings.aiding_max_gap_s} s of its t",
            )  # fmt: skip
        depth = need_z[rows] & np.isfinite(aided.z)
        if depth.any():
            if job.z is None:
                job.z, job.z_std = np.full(len(job.t), np.nan), np.full(len(job.t), DEFAULT_Z_STD)
            assert isinstance(job.z_std, np.ndarray), "a batch's depths have a std each"
            job.z[rows[depth]], job.z_std[rows[depth]] = aided.z[depth], aided.z_std[depth]
    job.attitude = attitude_input.attitude_for(settings, job.served.name, frames)


Step = Callable[..., Any]


def steps(inline: bool, slots) -> Step:
    """How a step of the pipeline runs: on the event loop (`inline`), or in a worker thread, one of `slots`."""

    async def on_loop(work, *args):
        await asyncio.sleep(0)  # a turn of the loop between steps: a health check waits for one step, not a batch
        return work(*args)

    async def in_thread(work, *args):
        async with slots:
            return await run_in_threadpool(work, *args)

    return on_loop if inline else in_thread


async def record(
    store: Store,
    batch: tracks.Localized,
    track: TrackSettings,
    bundle,
    step: Step,
    large: bool = False,
    turn: Turn | None = None,
) -> tracks.Plan:
    """Plan the batch onto the target's stored track and commit it; if another writer stored the target in
    between, read it again and plan again. The plan, its fixes numbered, once committed. `large`: the
    commit's rows are built off the event loop. `turn`: the batch's admission, released once its commit is
    queued."""
    for _ in range(COMMIT_ATTEMPTS):
        head = await step(store.head, batch.target_id, float(batch.t[0]), float(batch.t[-1]))
        triaged = tracks.triage(head, batch, track.reorder_s)
        since = None if triaged.rerun_from is None else await step(store.since, batch.target_id, triaged.rerun_from)
        plan = await step(tracks.plan, track, batch, triaged, since, bundle)
        try:
            await store.commit(
                plan.batch, expected=head.last_seq, off_loop=large, queued=None if turn is None else turn.release
            )
        except TargetMoved:
            REPLANS.inc()
            continue
        return plan
    raise Contended(f"target {batch.target_id!r} was stored by others {COMMIT_ATTEMPTS} times in a row; retry")


def stored_only(chi2: np.ndarray | None, t: np.ndarray, skipped: list[dict]) -> np.ndarray | None:
    """The chi-square of the readings a batch stored (chi2 and t row for row, `skipped` the plan's): a
    reading stored before (a batch sent again after a lost answer) was shown to the drift monitor then.
    A batch refused after its solve (a 429 while it waited for its target, a 422 or 503 from its plan or
    commit) shows nothing, and its readings once when it is sent again."""
    if chi2 is None or not skipped:
        return chi2
    stored_before = {item["t"] for item in skipped}
    return chi2[np.fromiter((ti not in stored_before for ti in t.tolist()), dtype=bool, count=len(t))]


def encode(written: Batch, skipped: list[dict], settings: Settings) -> Response:
    content = {
        "target_id": written.target_id,
        "fixes": answers(written.raw, settings),
        "filtered": answers(written.filtered, settings),
        "skipped": skipped,
    }
    return answer(content, status_code=201)


async def ingest(
    request: Request,
    raw: bytes,
    target_id: str,
    resolve: Callable[[str | None], Served],
    bundles,
    turn: Turn | None = None,
) -> Response:
    """A batch of one target's readings (the body `raw`) localized, filtered onto its track and stored; the
    stored fixes. bundles: the registry's localizer of a stored fix's model (a rerun's residuals). turn: its
    admission (admission.py), released once its commit is queued."""
    state = request.app.state
    settings, store = state.settings, state.store
    inline = len(raw) <= settings.ingest_inline_bytes
    step = steps(inline, state.ingest_slots)
    job = await step(decode, raw, settings, resolve)
    await aid(job, store, target_id, settings, off_loop=not (inline and store.local))
    with pipeline.refused("readings", 422):
        fixes = await pipeline.solve(request, job, inline, observe=False)  # shown to the drift monitor once stored
    pipeline.require_answers(fixes, 422, job.item)
    batch = await step(
        tracks.localized, target_id, job.served, job.order, job.t, job.fields, fixes, job.noise, job.noise_floor,
        job.z, job.z_std, job.attitude, job.source_scale,
    )  # fmt: skip
    read = steps(inline and store.local, state.ingest_slots)  # a store over the network is read off the loop
    one_at_a_time = state.ingest_turns(target_id)  # this process's batches of the target, from plan to commit
    if one_at_a_time.locked() and turn is not None:
        await turn.wait_for(one_at_a_time)  # its previous batch is committing: the next batch need not wait too
    else:
        await one_at_a_time.acquire()
    try:
        plan = await record(store, batch, settings.track, tracks.bundles(job.served, bundles), read, not inline, turn)
    finally:
        one_at_a_time.release()
    if plan.batch.raw or plan.batch.filtered:  # this replica's streams of the target read now, not at their next poll
        state.streams.committed(target_id, plan.batch.last_seq)
    state.fit.observe(job.served, stored_only(fixes.fit_chi2, job.t, plan.skipped))
    state.fit.observe_track(job.served, plan.innovations)
    request.scope["efiln.rows"] = len(batch.raw)
    return encode(plan.batch, job.repeats + plan.skipped, settings)
