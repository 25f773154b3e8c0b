"""The heads of targets that this process alone writes, kept from its own commits instead of read back.

A write to a target starts from its head (`Store.head`: its last_seq, its filter state, and which of the
batch's times its raw fixes hold). Where this process is the store's only writer (SQLite, one worker),
the head its own last commit left is the target's head, so a batch after the filter state's time (a
fleet's next batch) starts from it without a read. Every stored raw fix is at or before its target's
filter state (a late one before it), so such a batch repeats no stored time.

If another process wrote the target after all, nothing is lost: the commit is conditional on last_seq
(`TargetMoved`); a commit that fails forgets the target, and its plan starts again from a read.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

# Targets kept, the least recently written dropped first: a fleet's vehicles, with room to spare.
LIMIT = 4096


@dataclass(frozen=True)
class Known:
    last_seq: int
    state: bytes
    t: float  # the filter state's time


class Heads:
    """Up to `limit` targets' heads (0: none kept)."""

    def __init__(self, limit: int = LIMIT) -> None:
        self.limit = limit
        self._known: dict[str, Known] = {}
        self._lock = threading.Lock()  # large batches plan in worker threads

    def __len__(self) -> int:
        return len(self._known)

    def get(self, target_id: str, first_t: float) -> Known | None:
        """The target's head as this process left it, for a batch whose first reading is at `first_t`;
        None where it is not known or the batch is not after the state's time (a read must tell)."""
        known = self._known.get(target_id)
        return known if known is not None and first_t > known.t else None

    def committed(self, target_id: str, last_seq: int, state: bytes, t: float | None) -> None:
        """A commit of the target: its last_seq, and the filter state after it at time t (None: no state)."""
        with self._lock:
            self._known.pop(target_id, None)  # put back last: the oldest is the first one dropped
            if t is None or not self.limit:
                return
            self._known[target_id] = Known(last_seq, state, t)
            if len(self._known) > self.limit:
                del self._known[next(iter(self._known))]

    def forget(self, target_id: str) -> None:
        with self._lock:
            self._known.pop(target_id, None)
