"""A target's aiding samples as rows: written whole with the old ones pruned, read around a span of time.

A sample is a tuple in SAMPLE_COLUMNS order, None where it states nothing (see tables.aiding_samples). What the
values mean, and how they are used, is the caller's (efiln.service.aiding).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection

from efiln.service.store.tables import aiding_samples as aiding

SAMPLE_COLUMNS = ("t", "qw", "qx", "qy", "qz", "roll_std", "pitch_std", "yaw_std", "z", "z_std")
VALUE_COLUMNS = SAMPLE_COLUMNS[1:]
assert {"target_id", *SAMPLE_COLUMNS} == {c.name for c in aiding.columns}, "a sample names every column"
# A series: the column a sample must hold to take part in it (attitude, depth).
SERIES = (aiding.c.qw, aiding.c.z)

Sample = tuple[float | None, ...]


def upsert(dialect: str):
    """The insert of samples where a stored one at the same (target, t) is replaced (both dialects take ON
    CONFLICT)."""
    insert = (postgresql.insert if dialect == "postgresql" else sqlite.insert)(aiding)
    return insert.on_conflict_do_update(
        index_elements=[aiding.c.target_id, aiding.c.t], set_={name: insert.excluded[name] for name in VALUE_COLUMNS}
    )


def writes(dialect: str, target_id: str, samples: Sequence[Sample], keep_s: float) -> Callable[[Connection], int]:
    """Work for a write transaction: store the samples (a later one of the same t replaces the earlier,
    in the batch or stored), then delete the target's samples older than its newest less keep_s; the
    number of samples written (one a t)."""
    by_t: dict[Any, Sample] = {sample[0]: sample for sample in samples}  # the last of a t wins
    # In time order: two writers of a target's overlapping times lock its rows in the same order.
    values = [{"target_id": target_id, **dict(zip(SAMPLE_COLUMNS, by_t[t], strict=True))} for t in sorted(by_t)]
    statement = upsert(dialect)
    mine = aiding.c.target_id == target_id

    def work(conn: Connection) -> int:
        if values:
            conn.execute(statement, values)
        newest = conn.execute(select(func.max(aiding.c.t)).where(mine)).scalar()
        if newest is not None:
            conn.execute(delete(aiding).where(mine, aiding.c.t < newest - keep_s))
        return len(values)

    return work


def reads(
    target_id: str, start: float, end: float, neighbours: bool, limit: int | None = None
) -> Callable[[Connection], list[Sample]]:
    """Work for a read: the target's samples from start to end in time order (at most `limit`); with
    `neighbours`, also, for each series (attitude, depth), the nearest sample of it before start and after
    end, which an interpolation inside the span may lean on."""
    columns = [aiding.c[name] for name in SAMPLE_COLUMNS]
    mine = aiding.c.target_id == target_id

    def work(conn: Connection) -> list[Sample]:
        inside = select(*columns).where(mine, aiding.c.t >= start, aiding.c.t <= end).order_by(aiding.c.t)
        found = {row[0]: tuple(row) for row in conn.execute(inside if limit is None else inside.limit(limit))}
        if neighbours:
            for held in SERIES:
                for edge in (
                    select(*columns).where(mine, held.is_not(None), aiding.c.t < start).order_by(aiding.c.t.desc()),
                    select(*columns).where(mine, held.is_not(None), aiding.c.t > end).order_by(aiding.c.t),
                ):
                    row = conn.execute(edge.limit(1)).first()
                    if row is not None:
                        found[row[0]] = tuple(row)
        return [found[t] for t in sorted(found)]

    return work
