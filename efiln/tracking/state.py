"""A filter's state between two fixes, and its packed bytes (how the store keeps it).

The packed form is exact (float64, little-endian on every machine): a filter rebuilt from it continues
bit for bit as the one that wrote it, so a late reading is filtered by rerunning from the state just
before it, and the smoother reads the very estimates the filter answered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from efiln.physics import loop_input
from efiln.tracking.algebra import merge_into

PACKED = np.dtype("<f8")  # TrackState.to_bytes: the same on every machine
# Mode probabilities at a (re)start: [quiet, manoeuvre].
START_PROBABILITIES = (0.5, 0.5)
# What the update that led to a state did, as the compiled loop and the packed bytes code it.
FLAG_NONE, FLAG_GATED, FLAG_RESET = 0, 1, 2
FLAGS = {FLAG_NONE: (), FLAG_GATED: ("gated",), FLAG_RESET: ("reset",)}
FLAG_CODES = {named: code for code, named in FLAGS.items()}


@dataclass
class TrackState:
    """Everything the filter carries from one fix to the next, after the fix at t (None: no fix yet).

    means (M, 6) and covs (M, 6, 6): each model's filtered mean and covariance
    (position then velocity); probabilities (M,): the models' probabilities;
    rejected: outliers in a row so far; flags: of the update that led here
    ("reset" starts a new segment for the smoother).
    """

    t: float | None = None
    means: np.ndarray = field(default_factory=lambda: np.zeros((2, 6)))
    covs: np.ndarray = field(default_factory=lambda: np.zeros((2, 6, 6)))
    probabilities: np.ndarray = field(default_factory=lambda: np.array(START_PROBABILITIES))
    rejected: int = 0
    flags: tuple[str, ...] = ()

    def merged(self) -> tuple[np.ndarray, np.ndarray]:
        """The moment-matched mean (6,) and covariance (6, 6) of the models' mixture."""
        return merge(self.probabilities, self.means, self.covs)

    def to_bytes(self) -> bytes:
        """Packed little-endian float64 (`PACKED`): [t (NaN: none), rejected, flag, probabilities (M),
        means (M*6), covs (M*36)]; exact."""
        t = math.nan if self.t is None else self.t
        return pack(t, self.rejected, FLAG_CODES[self.flags], self.probabilities[None], self.means[None],
                    self.covs[None]).tobytes()  # fmt: skip

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview) -> TrackState:
        v = np.frombuffer(data, dtype=PACKED).astype(np.float64)  # a copy, native and writable
        m = (len(v) - 3) // 43  # per model: a probability, a mean (6), a covariance (36)
        if len(v) != 3 + 43 * m or m < 1:
            raise ValueError(f"a packed filter state of {len(data)} bytes is not one")
        return cls(
            None if math.isnan(v[0]) else float(v[0]),
            v[3 + m : 3 + 7 * m].reshape(m, 6),
            v[3 + 7 * m :].reshape(m, 6, 6),
            v[3 : 3 + m],
            int(v[1]),
            FLAGS[int(v[2])],
        )

    @classmethod
    def load(cls, data: TrackState | bytes | bytearray | memoryview) -> TrackState:
        """A state, or its packed bytes (`to_bytes`)."""
        if isinstance(data, TrackState):
            return data
        if isinstance(data, bytes | bytearray | memoryview):
            return cls.from_bytes(data)
        raise TypeError(f"a filter state is a TrackState or its packed bytes, not {type(data).__name__}")


def merge(weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the Gaussian mixture sum_i w_i N(means_i, covs_i), by the compiled step's
    own arithmetic (`merge_into`)."""
    out = np.empty((7, 6))
    merge_into(loop_input(weights), loop_input(means), loop_input(covs), out)
    return out[0], out[1:]


def pack(t, rejected, flags, probabilities, means, covs) -> np.ndarray:
    """States as rows of `TrackState.to_bytes`' layout (n, 3 + 43 M), from n of each part: t, rejected and
    flag code (n,), probabilities (n, M), means (n, M, 6), covs (n, M, 6, 6)."""
    n, m = len(probabilities), probabilities.shape[1]
    packed = np.empty((n, 3 + 43 * m), dtype=PACKED)
    packed[:, 0], packed[:, 1], packed[:, 2], packed[:, 3 : 3 + m] = t, rejected, flags, probabilities
    packed[:, 3 + m : 3 + 7 * m] = means.reshape(n, -1)
    packed[:, 3 + 7 * m :] = covs.reshape(n, -1)
    return packed
