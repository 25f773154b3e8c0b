"""Drift: how well each served bundle's layout still explains the readings it answers.

Three field components fix three coordinates exactly, so a reading alone always
fits, even on a field that has drifted from the layout's. A reading that also
carries its depth over-determines its fix by one degree of freedom, and the
solver reports its chi-square at the best fit (`Fixes.fit_chi2`; NaN for the
rows without a depth or a stated noise). On the field the layout describes
each is chi-square with 1 degree of freedom (mean 1); on a drifted one they
grow (the issue's perturbed seabed hub: ~60 each).

The monitor keeps, per served bundle (name, version, and its manifest's
sha256, so a bundle replaced on disk starts again), the last `window` finite
values, and calls it a drift when at least `min_readings` are held and their
sum exceeds the chi-square quantile at `confidence` with as many degrees of
freedom. Each value is first winsorized at CAP: one wild reading (a depth
sensor's glitch, a chi-square of 1e4) would otherwise flip the window alone;
capped, it adds 25, and 29 ordinary readings beside it sum to ~54, under the
0.999 quantile at 30 (59.7), while a drifted field's readings, most of them
above 1, still carry the sum far past it. The cap moves the expectation by
nothing measurable (P(chi2_1 > 25) = 6e-7).

The tracking filter adds its own evidence. Where ingest's filter updates on a
reading and its depth (4 degrees of freedom against 3 unknowns), each update's
normalized innovation squared (`Filtered.nis`) averages 4 on a field the layout
describes, and grows on one it does not. A second window per bundle holds those
of each batch's new updates (winsorized at TRACK_CAP), and `drift` is true when
either window is past its quantile. An update on a fix alone (no depth) says
nothing about the field (the track shifts with it) and is not counted.

The monitor is per process: each worker and replica keeps its own window of
what it answered, and a restart or a reload that serves a new version starts
it empty.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from efiln.service.metrics import FIT_CHI2_PER_DOF as CHI2_PER_DOF
from efiln.service.metrics import FIT_DRIFT as DRIFT
from efiln.service.metrics import FIT_READINGS as READINGS
from efiln.service.metrics import FIT_TRACK_NIS as TRACK_NIS

CAP = 25.0  # a chi-square with 1 degree of freedom at 5 sigma: what one reading may add at most
TRACK_CAP = 36.0  # and with 4 (a track's update on a reading and its depth): P(chi2_4 > 36) = 3e-7
TRACK_DOF = 4


def chi2_quantile(confidence: float, dof: float) -> float:
    """The chi-square distribution's quantile at `confidence` with `dof` degrees of freedom, by the
    Wilson-Hilferty approximation (the cube root of chi2/k is near normal); within 0.2 % of the exact
    value from 30 degrees of freedom on at 0.999 (scipy is not among the service's dependencies)."""
    if not (0 < confidence < 1) or not dof > 0:
        raise ValueError("a chi-square quantile needs 0 < confidence < 1 and dof > 0")
    z = NormalDist().inv_cdf(confidence)
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


@dataclass
class Window:
    """The last `size` winsorized chi-square values of one bundle, in a ring."""

    sha256: str
    size: int
    cap: float = CAP
    values: np.ndarray = field(init=False)
    count: int = 0  # how many are held (at most size)
    head: int = 0  # where the next one goes

    def __post_init__(self) -> None:
        self.values = np.zeros(self.size)

    def add(self, chi2: np.ndarray) -> None:
        new = np.minimum(chi2[np.isfinite(chi2)], self.cap)[-self.size :]
        if not len(new):
            return
        self.values[(self.head + np.arange(len(new))) % self.size] = new
        self.head = (self.head + len(new)) % self.size
        self.count = min(self.count + len(new), self.size)

    def total(self) -> float:
        return float(self.values.sum())  # the slots not yet filled hold 0


class FitMonitor:
    """Each served bundle's drift window; thread-safe (large requests are solved in worker threads)."""

    def __init__(self, window: int, min_readings: int, confidence: float) -> None:
        self.size, self.min_readings, self.confidence = window, min_readings, confidence
        self._windows: dict[tuple[str, int], Window] = {}
        self._tracks: dict[tuple[str, int], Window] = {}  # the filter's innovations, TRACK_DOF each
        self._lock = threading.Lock()

    def serve(self, bundles) -> None:
        """The bundles now served (each with name, version and bundle.manifest.sha256): a window for each one
        new (empty), none for those no longer served, their gauges with them."""
        with self._lock:
            keep, tracks = {}, {}
            for served in bundles:
                key, sha = (served.name, served.version), served.bundle.manifest.sha256
                old, track = self._windows.get(key), self._tracks.get(key)
                keep[key] = old if old is not None and old.sha256 == sha else Window(sha, self.size)
                tracks[key] = track if track is not None and track.sha256 == sha else Window(sha, self.size, TRACK_CAP)
            for key in self._windows.keys() - keep.keys():
                for gauge in (READINGS, CHI2_PER_DOF, DRIFT, TRACK_NIS):
                    try:
                        gauge.remove(key[0], str(key[1]))
                    except KeyError:  # never published
                        pass
            self._windows, self._tracks = keep, tracks
            for key in keep:
                self._publish(key)

    def observe(self, served, chi2: np.ndarray | None) -> None:
        """The chi-square of readings that `served` answered (None, or NaN rows: no depth, nothing to add)."""
        self._add(self._windows, served, chi2, CAP)

    def observe_track(self, served, nis: np.ndarray) -> None:
        """The innovations squared of a track's new updates on a reading and its depth, on `served`'s layout."""
        self._add(self._tracks, served, nis, TRACK_CAP)

    def _add(self, windows: dict[tuple[str, int], Window], served, values: np.ndarray | None, cap: float) -> None:
        if values is None or not len(values):
            return
        key, sha = (served.name, served.version), served.bundle.manifest.sha256
        with self._lock:
            window = windows.get(key)
            if window is None or window.sha256 != sha:  # served before `serve` saw it (an app built in memory)
                window = windows[key] = Window(sha, self.size, cap)
            before = window.count, window.head
            window.add(np.asarray(values, dtype=np.float64))
            if (window.count, window.head) != before:
                self._publish(key)

    def report(self, served) -> dict:
        """`fit` as /v1/models answers it for a served bundle."""
        with self._lock:
            return self._summary(*self._held(served.name, served.version, served.bundle.manifest.sha256))

    def _held(self, name: str, version: int, sha: str) -> tuple[Window, Window]:
        windows = []
        for held, cap in ((self._windows, CAP), (self._tracks, TRACK_CAP)):
            window = held.get((name, version))
            windows.append(window if window is not None and window.sha256 == sha else Window(sha, self.size, cap))
        return windows[0], windows[1]

    def _past(self, window: Window, dof: int) -> bool:
        n = window.count
        return n >= self.min_readings and window.total() > chi2_quantile(self.confidence, n * dof)

    def _summary(self, readings: Window, tracks: Window) -> dict:
        n, m = readings.count, tracks.count
        return {
            "readings": n,
            "chi2_per_dof": readings.total() / n if n else None,
            "drift": self._past(readings, 1) or self._past(tracks, TRACK_DOF),
            "confidence": self.confidence,
            "window": self.size,
            "tracks": {
                "updates": m,
                "nis_per_dof": tracks.total() / (m * TRACK_DOF) if m else None,
                "drift": self._past(tracks, TRACK_DOF),
            },
        }

    def _publish(self, key: tuple[str, int]) -> None:
        window = self._windows.get(key) or self._tracks[key]
        summary, labels = self._summary(*self._held(key[0], key[1], window.sha256)), (key[0], str(key[1]))
        READINGS.labels(*labels).set(summary["readings"])
        CHI2_PER_DOF.labels(*labels).set(math.nan if summary["chi2_per_dof"] is None else summary["chi2_per_dof"])
        nis = summary["tracks"]["nis_per_dof"]
        TRACK_NIS.labels(*labels).set(math.nan if nis is None else nis)
        DRIFT.labels(*labels).set(1.0 if summary["drift"] else 0.0)
