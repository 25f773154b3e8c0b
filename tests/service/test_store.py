"""The store as a repository: a commit writes its batch whole, only from the last_seq it was made from, and
returns once on disk. SQLite's group commit: commits queued for the writer thread share one transaction and
one fsync, each answered only after that commit; a write that fails rolls back alone, a failed commit fails
them all."""

import asyncio
import math
import threading

import pytest
from prometheus_client import REGISTRY
from sqlalchemy import event, select
from sqlalchemy.exc import IntegrityError, OperationalError

from efiln.service.fixes import Fix
from efiln.service.store import (
    FILTERED_COLUMNS,
    INSERT_CHUNK,
    RAW_COLUMNS,
    Batch,
    Store,
    StoreUnavailable,
    TargetMoved,
    fixes,
)

WRITERS = 6
COV = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]]
STATE = bytes(range(24))


def raw_fix(t: float, z: float = 3.0) -> Fix:
    return Fix("raw", t, [1.0, 2.0, z], [0.1] * 3, 0.0, True, (), "efiln@1", cov=COV)


def batch(target: str, t0: float = 0.0, n: int = 3, broken: bool = False) -> Batch:
    """n raw fixes from t0 on, 1 s apart; broken: two of them at one time, which the table refuses."""
    times = [t0 + i for i in range(n)]
    if broken:
        times[-1] = times[0]
    return Batch(target, [raw_fix(t) for t in times], [], STATE)


@pytest.fixture
def store(tmp_path):
    s = Store(f"sqlite:///{tmp_path}/store.sqlite3")
    s.ensure_schema()
    yield s
    s.dispose()


def commits(store: Store) -> list[int]:
    """The store's write transactions committed from now on (not its reads)."""
    seen: list[int] = []
    event.listen(store.engine, "commit", lambda conn: conn.get_execution_options().get("write") and seen.append(1))
    return seen


class Hold:
    """Holds the writer thread inside its next write transaction until released (others queue meanwhile)."""

    def __init__(self, store: Store) -> None:
        self.inside, self.go_on, self.armed = threading.Event(), threading.Event(), True
        event.listen(store.engine, "begin", self._begin)

    def _begin(self, conn) -> None:
        if self.armed and conn.get_execution_options().get("write"):
            self.armed = False
            self.inside.set()
            assert self.go_on.wait(10)

    async def entered(self) -> None:
        while not self.inside.is_set():
            await asyncio.sleep(0.01)


def group_metric(name: str) -> float:
    return REGISTRY.get_sample_value(f"efiln_store_group_writes_{name}") or 0.0


def stored(store: Store) -> dict[str, int]:
    return {target: count for target, count, _ in store.list_targets()}


async def held_then_queued(store: Store, batches: list[Batch]) -> list[object]:
    """The first batch's commit holds the writer thread while the others are queued behind it."""
    hold = Hold(store)
    first = asyncio.ensure_future(store.commit(batches[0], 0))
    await hold.entered()
    rest = [asyncio.ensure_future(store.commit(b, 0)) for b in batches[1:]]
    await asyncio.sleep(0.1)  # each queued
    hold.go_on.set()
    return await asyncio.gather(first, *rest, return_exceptions=True)


def test_writes_queued_behind_the_lock_commit_together_and_one_that_fails_rolls_back_alone(store):
    seen = commits(store)
    groups, writes = group_metric("count"), group_metric("sum")
    outcome = asyncio.run(held_then_queued(store, [batch(f"w{k}", broken=k == 3) for k in range(WRITERS)]))
    assert isinstance(outcome[3], IntegrityError)
    for k in set(range(WRITERS)) - {3}:
        assert isinstance(outcome[k], Batch), outcome[k]
        assert [f.seq for f in outcome[k].raw] == [1, 2, 3]
    assert len(seen) == 2  # w0 alone, then the five queued behind it in one transaction
    assert (group_metric("count") - groups, group_metric("sum") - writes) == (2, WRITERS)  # as /metrics says
    assert stored(store) == {f"w{k}": 3 for k in range(WRITERS) if k != 3}  # not even the refused one's target


def test_a_failed_commit_acknowledges_no_write_of_its_group(store):
    failing = threading.Event()

    @event.listens_for(store.engine, "commit")
    def refuse(conn):
        if failing.is_set():
            raise OperationalError("COMMIT", {}, Exception("disk I/O error"))

    failing.set()
    outcome = asyncio.run(held_then_queued(store, [batch(f"w{k}") for k in range(WRITERS)]))
    assert all(isinstance(outcome[k], StoreUnavailable) for k in range(WRITERS)), outcome
    failing.clear()
    assert store.list_targets() == []


def test_a_write_alone_that_fails_stores_nothing(store):
    with pytest.raises(IntegrityError):
        asyncio.run(store.commit(batch("alone", broken=True), 0))
    assert store.list_targets() == []  # not even the target's row, which the write had inserted
    assert asyncio.run(store.commit(batch("alone"), 0)).raw[-1].seq == 3


def test_writes_awaited_on_two_event_loops_share_the_writer_threads_group_commit(store):
    """Each loop hears of its own writes after the one commit their group shares."""
    seen = commits(store)
    hold = Hold(store)
    outcome: dict[str, object] = {}

    def loop(name: str, t0: float) -> None:
        outcome[name] = asyncio.run(store.commit(batch(name, t0), 0))

    first = threading.Thread(target=loop, args=("w0", 0.0))
    first.start()
    assert hold.inside.wait(10)
    others = [threading.Thread(target=loop, args=(f"w{k}", 10.0 * k)) for k in (1, 2)]
    for thread in others:
        thread.start()
    threading.Event().wait(0.2)  # both queued
    hold.go_on.set()
    for thread in [first, *others]:
        thread.join(10)
    assert all(isinstance(outcome[f"w{k}"], Batch) for k in range(3)), outcome
    assert len(seen) == 2 and stored(store) == {"w0": 3, "w1": 3, "w2": 3}


def test_a_write_whose_coroutine_is_cancelled_is_still_committed_and_disturbs_no_other(store):
    async def cancel_one() -> tuple[object, object]:
        hold = Hold(store)
        gone = asyncio.ensure_future(store.commit(batch("gone"), 0))
        await hold.entered()
        gone.cancel()
        kept = asyncio.ensure_future(store.commit(batch("kept"), 0))
        await asyncio.sleep(0.05)
        hold.go_on.set()
        return await asyncio.gather(gone, kept, return_exceptions=True)

    gone, kept = asyncio.run(cancel_one())
    assert isinstance(gone, asyncio.CancelledError) and isinstance(kept, Batch)
    # the cancelled caller is not answered, but what was handed to the writer is written whole
    assert stored(store) == {"gone": 3, "kept": 3}


def test_dispose_stops_the_writer_thread_after_what_was_queued_and_a_later_write_starts_another(store):
    def writers() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "efiln-sqlite-writer" and t.is_alive()]

    hold = Hold(store)
    done: dict[str, object] = {}
    slow = threading.Thread(target=lambda: done.update(a=asyncio.run(store.commit(batch("a"), 0))))
    slow.start()
    assert hold.inside.wait(10)
    during = len(writers())  # this store's writer among them, writing a
    threading.Timer(0.2, hold.go_on.set).start()
    store.dispose()  # waits for the write in progress, which is committed
    slow.join(10)
    assert isinstance(done["a"], Batch) and len(writers()) == during - 1
    assert asyncio.run(store.commit(batch("b"), 0)).raw[-1].seq == 3
    assert stored(store) == {"a": 3, "b": 3}


def test_a_batch_larger_than_one_insert_statement_is_stored_whole(store_url):
    """More rows than INSERT_CHUNK go in as several statements, each row once and in order, on both stores."""
    s = Store(store_url)
    n = INSERT_CHUNK + INSERT_CHUNK // 2 + 1
    try:
        big = Batch("big", [raw_fix(float(i), float(i)) for i in range(n)], [], STATE)
        assert asyncio.run(s.commit(big, 0)).raw[-1].seq == n
        found, cursor = s.track("big", "raw", 0, None, None, 10_000)
        assert cursor == n
        assert [(f.seq, f.t, f.position[2]) for f in found] == [(i + 1, float(i), float(i)) for i in range(n)]
    finally:
        s.dispose()


def test_each_kind_of_fix_keeps_its_own_columns_across_statements(store_url):
    """Raw and filtered fixes in one batch, split over two inserts mid-kind: each row keeps every value its
    kind has, and NULL where its kind has none (the insert writes those as literals), raw fixes with and
    without a depth mixed."""
    s = Store(store_url)
    n = INSERT_CHUNK // 2 + INSERT_CHUNK // 8  # per kind: the first insert ends among the filtered fixes
    cov = [[1.0, 0.5, 0.0], [0.5, 2.0, 0.0], [0.0, 0.0, 3.0]]
    raw = [
        Fix("raw", float(i), [1.0, 2.0, float(i)], [0.1, 0.2, 0.3], 1e-3, True, ("far",), "efiln@1", cov=cov,
            reading=[4.0, 5.0, float(i)],
            stated=[0.05, 1e-6, 7.0, 0.5] if i % 3 else [0.05, 1e-6, math.nan, math.nan])  # no depth: NULL
        for i in range(n)
    ]  # fmt: skip
    filtered = [Fix("filtered", float(i), [1.5, 2.5, float(i)], [0.4, 0.5, 0.6], 2e-3, False, (), "efiln@1",
                    [0.1, 0.2, 0.3], [0.01, 0.02, 0.03], cov=cov, mode_probability=0.25,
                    state=bytes([i % 256]) * 16) for i in range(n)]  # fmt: skip
    try:
        asyncio.run(s.commit(Batch("kinds", raw, filtered, STATE), 0))
        with s.engine.connect() as conn:
            rows = conn.execute(select(fixes).where(fixes.c.target_id == "kinds").order_by(fixes.c.seq)).mappings()
            rows = [dict(r) for r in rows]
        assert [r["kind"] for r in rows] == ["raw"] * n + ["filtered"] * n
        assert [r["seq"] for r in rows] == list(range(1, 2 * n + 1))
        for r in rows:
            has = RAW_COLUMNS if r["kind"] == "raw" else FILTERED_COLUMNS
            if r["kind"] == "raw" and r["t"] % 3 == 0:
                has = tuple(c for c in has if c not in ("depth", "depth_std"))
            assert [c for c, v in r.items() if v is None] == [c for c in r if c not in has]
            assert r["in_domain"] in (True, False, 0, 1) and bool(r["in_domain"]) == (r["kind"] == "raw")
        last_raw, last_filtered = rows[n - 1], rows[-1]
        assert (last_raw["ez"], last_raw["noise"], last_raw["noise_floor"]) == (n - 1, 0.05, 1e-6)
        assert (last_raw["depth"], last_raw["depth_std"]) == (7.0, 0.5)
        assert (last_raw["flags"], bool(last_raw["in_domain"]), last_raw["residual"]) == ("far", True, 1e-3)
        assert (last_filtered["vz"], last_filtered["svz"], last_filtered["mode_probability"]) == (0.3, 0.03, 0.25)
        assert bytes(last_filtered["state"]) == bytes([(n - 1) % 256]) * 16 and not last_filtered["in_domain"]
        page, _ = s.track("kinds", "filtered", 0, None, None, 10_000)
        assert page[-1].cov == cov and page[-1].velocity == [0.1, 0.2, 0.3]
        since = s.since("kinds", float(n - 2))  # a rerun's start: the filtered fix before, the raw ones after
        assert since.after == n - 3 and since.state == bytes([(n - 3) % 256]) * 16
        assert [(f.t, f.reading, f.stated[:2]) for f in since.raw] == [(f.t, f.reading, f.stated[:2]) for f in raw[-2:]]
    finally:
        s.dispose()


def test_a_target_is_read_while_another_batch_is_being_written(store):
    """A write's reads are not held up by the open write of another batch (SQLite's WAL readers do not wait
    for the writer; here one holds the writer thread until told to go on)."""

    async def run() -> None:
        await store.commit(batch("a"), 0)
        hold = Hold(store)
        other = asyncio.ensure_future(store.commit(batch("b"), 0))
        await hold.entered()
        try:
            head = store.head("a", 2.0, 12.0)
            assert (head.last_seq, head.state, head.taken) == (3, STATE, frozenset({2.0}))
            assert store.head("nobody", 0.0, 1.0).last_seq == 0
        finally:
            hold.go_on.set()
        await other

    asyncio.run(run())
    assert stored(store) == {"a": 3, "b": 3}


def test_a_commit_from_a_moved_last_seq_writes_nothing(store_url):
    """Another process (here a second Store on the same database) writes the target between a batch's read
    and its commit: the commit finds last_seq moved and stores nothing of its batch; read again, the target
    holds the other's (here the same readings: a vehicle resending a batch to another replica, which the
    stale batch would have doubled)."""
    store, other = Store(store_url), Store(store_url)
    try:
        asyncio.run(store.commit(batch("t"), 0))
        head = store.head("t", 10.0, 12.0)
        asyncio.run(other.commit(batch("t", 10.0), head.last_seq))
        stale = batch("t", 10.0)
        with pytest.raises(TargetMoved):
            asyncio.run(store.commit(stale, head.last_seq))
        again = store.head("t", 10.0, 12.0)
        assert (again.last_seq, again.taken) == (6, frozenset({10.0, 11.0, 12.0}))
        found, cursor = store.track("t", "raw", 0, None, None, 100)
        assert cursor == 6 and [(f.seq, f.t) for f in found] == [
            (i + 1, t) for i, t in enumerate([0, 1, 2, 10, 11, 12])
        ]
        # a first batch too: two writers that both found no target, one of them stored
        with pytest.raises(TargetMoved):
            asyncio.run(store.commit(batch("t", 20.0), 0))
        assert store.head("t", 0.0, 100.0).last_seq == 6
    finally:
        store.dispose()
        other.dispose()


def test_the_latest_raw_fix_is_the_one_with_the_largest_t_and_the_state_is_kept_as_given(store_url):
    s = Store(store_url)
    try:
        asyncio.run(s.commit(batch("t", 10.0), 0))
        asyncio.run(s.commit(Batch("t", [raw_fix(5.0)], [], b"\x01" * 8), 3))  # an older reading, later
        assert s.latest("t", "raw").t == 12.0 and s.head("t", 0.0, 1.0).state == b"\x01" * 8
        asyncio.run(s.commit(batch("t", 20.0, n=1), 4))
        assert s.latest("t", "raw").t == 20.0 and s.list_targets()[0][1] == 5
    finally:
        s.dispose()
