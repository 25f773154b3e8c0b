"""The one request path of the routes that localize: decode -> solve -> encode.

POST /v1/localize, the v2 infer routes and target ingest share it: how the
body is read, when it leaves the event loop, how a batch is solved, which
outputs a fix has, and how the solver's faults become answers (ingest puts
its plan and commit between solve and encode: ingest.py).

Small bodies are decoded on the event loop, and small batches are solved
there too, together with whatever else reached the solver in the same turn
(batcher.py). A body over the setting `inline_bytes` is decoded, solved and
encoded whole in a worker thread, a few at a time (`localize_concurrency`),
so the loop stays free for health checks and small requests, and many large
bodies parsing at once do not fight over the GIL with each other's solvers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi import Request, Response
from starlette.concurrency import run_in_threadpool

from efiln.attitude import Attitude
from efiln.service import body
from efiln.service.body import ApiError
from efiln.service.registry import Served
from efiln.solver import Fixes, ReadingsError

# What a fix is made of, as the solver's Fixes carries it, in the order v1 answers
# list them (`valid`: the one rule, efiln.solver.valid, at the setting valid_max_std,
# which the registry gives every Localizer).
OUTPUT_FIELDS = ("positions", "residual", "std", "in_domain", "flags", "valid")


def outputs(fixes: Fixes) -> dict[str, Any]:
    """The fixes' outputs by name."""
    return {name: getattr(fixes, name) for name in OUTPUT_FIELDS}


def model_ref(served: Served) -> dict:
    """The model as answers carry it (and requests may name it)."""
    return {"name": served.name, "version": str(served.version)}


async def read_body(request: Request) -> bytes:
    settings = request.app.state.settings
    return await body.read_body(request, settings.max_body_bytes)


async def read_json(request: Request) -> dict:
    return body.parse_json_object(await read_body(request))


def is_large(raw: bytes, request: Request) -> bool:
    """Whether a body is decoded off the event loop."""
    return len(raw) > request.app.state.settings.inline_bytes


class refused:
    """The solver's ReadingsError as an answer `status`; any other fault stays a logged 500. A class, not
    @contextmanager, whose generator costs a share of a small request's time."""

    __slots__ = ("key", "status")

    def __init__(self, key: str, status: int) -> None:
        self.key, self.status = key, status

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, traceback) -> None:
        if kind is not None and issubclass(kind, ReadingsError):
            raise ApiError(self.status, f"{self.key!r} {exc}") from None


def require_answers(fixes: Fixes, status: int, row: Callable[[int], str]) -> None:
    """Never answer null where the contract promises numbers: the first row with no finite answer is refused."""
    bad = fixes.first_unanswerable()
    if bad is not None:
        raise ApiError(status, f"{row(bad)} has no finite answer in float64")


@dataclass
class Job:
    """A decoded request: what to localize, how, and what the encoder needs besides."""

    served: Served
    fields: np.ndarray
    refine: bool
    noise: float
    extra: dict[str, Any] = field(default_factory=dict)
    noise_floor: float = 0.0  # V/m, the sensor's absolute noise
    z: np.ndarray | None = None  # (N,) measured local z, NaN where a row has none
    z_std: float | np.ndarray | None = None
    attitude: Attitude | None = None  # body-frame rows (attitude.stated): sensor-frame readings, their attitude
    source_scale: float | np.ndarray | None = None  # the source's measured over nominal current; None: nominal

    @property
    def plain(self) -> bool:
        """Neither a floor, a depth nor an attitude: the batcher may share the solver call with others (a
        source scale it takes row by row)."""
        return self.z is None and self.noise_floor == 0 and self.attitude is None

    def localize(self) -> Fixes:
        """The solver's call for this job, in the calling thread."""
        return self.served.localizer.localize(
            self.fields, self.refine, self.noise, self.noise_floor, self.z, self.z_std, attitude=self.attitude,
            source_scale=self.source_scale,
        )  # fmt: skip


Decode = Callable[[bytes], Job]
Encode = Callable[[Job, Fixes], Response]


async def solve(request: Request, job: Job, inline: bool | None = None, observe: bool = True) -> Fixes:
    """Fixes for one job on the event loop when small (`inline`; None: up to the setting inline_rows
    readings), batched with others when plain; else in a worker thread, a few at a time (shared by every
    route that localizes). Every answer is shown to the drift monitor (fit.py) here, or in `_whole`;
    `observe` False leaves that to the caller (ingest, which shows what it stored)."""
    state = request.app.state
    if len(job.fields) <= state.settings.inline_rows if inline is None else inline:
        if job.plain:
            fixes = await state.batcher.localize(
                job.served.localizer, job.fields, job.refine, job.noise, job.source_scale
            )
        else:
            fixes = job.localize()
    else:
        async with state.localize_slots:
            fixes = await run_in_threadpool(job.localize)
    if observe:
        state.fit.observe(job.served, fixes.fit_chi2)
    return fixes


async def localize(request: Request, raw: bytes, decode: Decode, encode: Encode, status: int) -> Response:
    """decode -> solve -> encode for one body; `status` answers readings the solver refuses."""
    if is_large(raw, request):
        async with request.app.state.localize_slots:
            return await run_in_threadpool(_whole, request, raw, decode, encode, status)
    job = decode(raw)
    with refused("fields", status):  # if a batch fails, the batcher finds whose readings they were
        fixes = await solve(request, job)
    return _encode(request, job, fixes, encode, status)


def _whole(request: Request, raw: bytes, decode: Decode, encode: Encode, status: int) -> Response:
    """Decode, solve and encode in the calling thread: for bodies too large for the event loop."""
    job = decode(raw)
    with refused("fields", status):
        fixes = job.localize()
    request.app.state.fit.observe(job.served, fixes.fit_chi2)
    return _encode(request, job, fixes, encode, status)


def _encode(request: Request, job: Job, fixes: Fixes, encode: Encode, status: int) -> Response:
    require_answers(fixes, status, lambda row: f"'fields' row {row}")
    request.scope["efiln.rows"] = len(job.fields)
    return encode(job, fixes)
