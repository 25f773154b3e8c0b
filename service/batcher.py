"""Micro-batching: concurrent small requests share one Localizer call.

A small request costs little to parse, but the solver's fixed cost per call
is about the same at 1 reading as at 8, and dwarfs its one row. Requests
that arrive within `window` seconds of the first (same bundle, `refine` and
`noise`) are queued, solved as one batch, and each handed its slice.

The default window (the setting batch_window_ms) is 0: the flush runs on the
event loop's next turn, so a batch is every request that reached the solver
in the current one. Under load that is most of the requests in flight, and a
lone request waits for nothing; a timed window would leave the loop idle
while the last requests of a burst wait out their timer.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

import numpy as np

from efiln.solver import Fixes, ReadingsError, check_readings


@dataclass
class _Waiting:
    fields: np.ndarray
    future: asyncio.Future
    scale: float | np.ndarray | None = None  # the source scale, a number or one per reading; None: nominal

    def scales(self) -> np.ndarray:
        """(n,) each reading's source scale (1: nominal)."""
        return np.broadcast_to(
            np.asarray(1.0 if self.scale is None else self.scale, dtype=np.float64), len(self.fields)
        )


class Batcher:
    def __init__(self, window: float) -> None:
        self.window = window
        self._pending: dict[tuple, tuple[object, list[_Waiting]]] = {}
        self._scheduled = False

    async def localize(
        self, localizer, fields: np.ndarray, refine: bool, noise: float, scale: float | np.ndarray | None = None
    ) -> Fixes:
        loop = asyncio.get_running_loop()
        waiting = _Waiting(fields, loop.create_future(), scale)
        key = (id(localizer), refine, noise)
        self._pending.setdefault(key, (localizer, []))[1].append(waiting)
        if not self._scheduled:
            self._scheduled = True
            if self.window > 0:
                loop.call_later(self.window, self._flush)
            else:  # the next turn, as call_later(0) would run it, without a timer's heap
                loop.call_soon(self._flush)
        return await waiting.future

    def _flush(self) -> None:
        self._scheduled = False
        pending, self._pending = self._pending, {}
        for (_, refine, noise), (localizer, group) in pending.items():
            live = [w for w in group if not w.future.done()]  # a client that hung up has cancelled its future
            if live:
                self._solve(localizer, live, refine, noise)

    def _solve(self, localizer, group: list[_Waiting], refine: bool, noise: float) -> None:
        # A source scale divides its own rows (no floor here, so the solver keeps them in one call).
        scales = None if all(w.scale is None for w in group) else np.concatenate([w.scales() for w in group])
        try:
            fields = np.concatenate([w.fields for w in group])
            fixes = localizer.localize(fields, refine=refine, noise=noise, source_scale=scales)
        except Exception:
            # One bad request must not fail its batch-mates, nor cost each of
            # them a check up front: only now are the readings checked per
            # request; the refused get their error, the rest are solved
            # together once more, and each alone only if that fails too.
            good = []
            for w in group:
                try:
                    check_readings(w.fields)
                    good.append(w)
                except ReadingsError as exc:
                    w.future.set_exception(exc)
            if len(good) == len(group):
                for w in good:
                    self._solve_alone(localizer, w, refine, noise)
            elif good:
                self._solve(localizer, good, refine, noise)
            return
        if len(group) == 1:  # a lone request (a quiet service) takes the fixes whole
            group[0].future.set_result(fixes)
            return
        start = 0
        for w in group:
            end = start + len(w.fields)
            w.future.set_result(fixes.rows(start, end))
            start = end

    @staticmethod
    def _solve_alone(localizer, waiting: _Waiting, refine: bool, noise: float) -> None:
        try:
            fixes = localizer.localize(waiting.fields, refine=refine, noise=noise, source_scale=waiting.scale)
            waiting.future.set_result(fixes)
        except Exception as exc:
            waiting.future.set_exception(exc)
