"""The smoother: a Rauch-Tung-Striebel pass over the filter's stored states (docs/tracking.md says why
it is the right smoother for this IMM; docs/benchmarks.md measures what it gains)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from efiln.tracking.imm import effective_process_covariance, symmetric, transition
from efiln.tracking.params import Estimate, FilterParams
from efiln.tracking.state import TrackState


def smooth(states: Iterable[TrackState | bytes], params: FilterParams | None = None) -> list[Estimate]:
    """Rauch-Tung-Striebel smoothed estimates at the fixes of `states` (the filter's, one per
    filtered fix, in time order, as `TrackState` or `to_bytes()`), over that window alone.

    The pass runs on the moment-matched IMM estimates, with each step's process noise the
    mode-weighted sum_j c_j Q_j (`effective_process_covariance`); a restart ("reset") begins
    a new segment, which is smoothed on its own.
    """
    prm = params or FilterParams()
    window = [TrackState.load(s) for s in states]
    out: list[Estimate] = []
    start = 0
    for k in range(1, len(window) + 1):
        if k == len(window) or "reset" in window[k].flags:
            out.extend(_smooth_segment(window[start:k], prm))
            start = k
    return out


def _smooth_segment(states: Sequence[TrackState], params: FilterParams) -> list[Estimate]:
    if not states:
        return []
    merged = [s.merged() for s in states]
    mean, cov = merged[-1]
    smoothed = [(mean, cov)]
    for k in range(len(states) - 2, -1, -1):
        tk, tn = states[k].t, states[k + 1].t
        assert tk is not None and tn is not None and tn >= tk, "states to smooth must be in time order"
        x, p = merged[k]
        f = transition(tn - tk)
        p_pred = symmetric(f @ p @ f.T + effective_process_covariance(params, states[k].probabilities, tn - tk))
        gain = np.linalg.solve(p_pred, f @ p).T  # P F' P_pred^-1
        mean = x + gain @ (mean - f @ x)
        cov = symmetric(p + gain @ (cov - p_pred) @ gain.T)
        smoothed.append((mean, cov))
    smoothed.reverse()
    return [
        _estimate(s.t, m, c, s.flags, float(s.probabilities[1]))
        for s, (m, c) in zip(states, smoothed, strict=True)
        if s.t is not None
    ]


def _estimate(t: float, mean: np.ndarray, cov: np.ndarray, flags: tuple[str, ...], mode: float) -> Estimate:
    x, c = mean.tolist(), cov.tolist()
    sd = [math.sqrt(c[a][a]) for a in range(6)]
    return Estimate(float(t), x[:3], x[3:], sd[:3], sd[3:], flags, [row[:3] for row in c[:3]], mode)
