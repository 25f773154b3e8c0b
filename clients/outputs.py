"""What the bridge's outputs share: the site's frame turned to north-east-down, and a link to a receiver that
is opened again whenever it fails, so a receiver that goes away never stops the bridge."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

log = logging.getLogger("efiln.bridge")
T = TypeVar("T")

RECONNECT_S = 1.0  # an output that failed is tried again after this long
SATELLITES = 10  # reported with a fix: ArduPilot's EKF wants at least 6 before it trusts a GPS


def ned(vector, heading_deg: float) -> tuple[float, float, float]:
    """A local [x, y, z] (x along the heading, y 90 degrees counter-clockwise, z up) as north, east, down."""
    h = math.radians(heading_deg)
    x, y, z = vector
    return x * math.cos(h) + y * math.sin(h), x * math.sin(h) - y * math.cos(h), -z


def ned_covariance(fix: dict[str, Any], heading_deg: float) -> np.ndarray:
    """The fix's 3x3 position covariance (its `cov`, else diag(std^2)) turned into NED."""
    cov = np.asarray(fix["cov"], dtype=np.float64) if "cov" in fix else np.diag(np.square(fix["std"]))
    h = math.radians(heading_deg)
    rot = np.array([[math.cos(h), math.sin(h), 0.0], [math.sin(h), -math.cos(h), 0.0], [0.0, 0.0, -1.0]])
    return rot @ cov @ rot.T


class Link:
    """A connection to one receiver, opened on first use and after each failure (at most every RECONNECT_S);
    a failure is logged once, and so is the recovery. Subclasses open, write to and close the connection."""

    kind = "link"  # what the log calls it
    failures: tuple[type[BaseException], ...] = (OSError,)

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.conn: Any = None
        self.retry_at = 0.0
        self.failing = False

    def _open(self) -> Any:
        raise NotImplementedError

    def _write(self, payload: Any) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        self.conn.close()

    def deliver(self, payload: Any) -> None:
        """Send `payload`, or drop it while the receiver cannot be reached."""
        self.attempt(lambda: self._write(payload))

    def attempt(self, action: Callable[[], T]) -> T | None:
        """`action()` on the open connection (opened first if need be); None while it cannot be reached."""
        try:
            if self.conn is None:
                if time.monotonic() < self.retry_at:
                    return None
                self.conn = self._open()
            result = action()
            if self.failing:
                log.info("%s to %s: sending again", self.kind, self.endpoint)
                self.failing = False
            return result
        except self.failures as exc:
            if not self.failing:
                log.warning("%s to %s failed (%s); retrying every %g s", self.kind, self.endpoint, exc, RECONNECT_S)
                self.failing = True
            self.close()
            self.retry_at = time.monotonic() + RECONNECT_S
            return None

    def close(self) -> None:
        if self.conn is not None:
            try:
                self._close()
            finally:
                self.conn = None
