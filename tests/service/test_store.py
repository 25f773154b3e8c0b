"""The SQLite store's group commit: writes queued for the writer thread share one transaction and one
fsync, each answered only after that commit; a write that fails rolls back alone, a failed commit fails
them all."""

import asyncio
import threading
import time

import pytest
from prometheus_client import REGISTRY
from sqlalchemy import event
from sqlalchemy.exc import OperationalError

from efiln.service.fixes import Fix
from efiln.service.store import INSERT_CHUNK, Batch, Store, StoreUnavailable

WRITERS = 6


def plan_for(t0: float, slow: float = 0.0, fail: bool = False):
    def plan(history):
        time.sleep(slow)  # the first write: long enough for the others to queue behind it
        if fail:
            raise ValueError("this batch is refused")
        raw = [Fix("raw", t0 + i, [1.0, 2.0, 3.0], [0.1] * 3, 0.0, True, (), "efiln@1") for i in range(3)]
        return Batch(raw, [], {"t": None})

    return plan


def write_concurrently(store: Store, failing: set[int]) -> dict[int, object]:
    """WRITERS threads ingest one batch each into targets w0..w5; writer 0's batch is written first, alone,
    and holds the writer thread a while."""
    outcome: dict[int, object] = {}

    def writer(k: int) -> None:
        try:
            outcome[k] = store.ingest(f"w{k}", 0.0, 2.0, plan_for(0.0, 0.5 if k == 0 else 0.0, k in failing))
        except Exception as exc:
            outcome[k] = exc

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(WRITERS)]
    threads[0].start()
    time.sleep(0.1)  # writer 0 is in its transaction
    for thread in threads[1:]:
        thread.start()
    for thread in threads:
        thread.join(30)
    return outcome


@pytest.fixture
def store(tmp_path):
    s = Store(f"sqlite:///{tmp_path}/store.sqlite3")
    s.ensure_schema()
    yield s
    s.dispose()


def commits(store: Store) -> list[int]:
    """The store's write transactions committed from now on (not the reads a batch is planned in)."""
    seen: list[int] = []
    event.listen(store.engine, "commit", lambda conn: conn.get_execution_options().get("write") and seen.append(1))
    return seen


def group_metric(name: str) -> float:
    return REGISTRY.get_sample_value(f"efiln_store_group_writes_{name}") or 0.0


def test_writes_queued_behind_the_lock_commit_together_and_one_that_fails_rolls_back_alone(store):
    seen = commits(store)
    groups, writes = group_metric("count"), group_metric("sum")
    outcome = write_concurrently(store, failing={3})
    assert isinstance(outcome[3], ValueError)
    for k in set(range(WRITERS)) - {3}:
        assert isinstance(outcome[k], Batch), outcome[k]
        assert [f.seq for f in outcome[k].raw] == [1, 2, 3]
    assert len(seen) == 2  # writer 0 alone, then the five queued behind it in one transaction
    assert (group_metric("count") - groups, group_metric("sum") - writes) == (2, WRITERS)  # as /metrics says
    stored = {target: count for target, count, _ in store.list_targets()}
    assert stored == {f"w{k}": 3 for k in range(WRITERS) if k != 3}  # nothing of the refused batch


def test_a_failed_commit_acknowledges_no_write_of_its_group(store):
    failing = threading.Event()

    @event.listens_for(store.engine, "commit")
    def refuse(conn):
        if failing.is_set():
            raise OperationalError("COMMIT", {}, Exception("disk I/O error"))

    def arm(history):  # writer 0's batch goes first, and from its commit on every commit fails
        failing.set()
        return plan_for(0.0, slow=0.5)(history)

    outcome: dict[int, object] = {}

    def writer(k: int) -> None:
        try:
            outcome[k] = store.ingest(f"w{k}", 0.0, 2.0, arm if k == 0 else plan_for(0.0))
        except Exception as exc:
            outcome[k] = exc

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(WRITERS)]
    threads[0].start()
    time.sleep(0.1)
    for thread in threads[1:]:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert all(isinstance(outcome[k], StoreUnavailable) for k in range(WRITERS)), outcome
    failing.clear()
    assert store.list_targets() == []


def test_a_write_alone_that_fails_stores_nothing(store):
    with pytest.raises(ValueError, match="refused"):
        store.ingest("alone", 0.0, 2.0, plan_for(0.0, fail=True))
    assert store.list_targets() == []  # not even the target's row, which the write had inserted
    assert store.ingest("alone", 0.0, 2.0, plan_for(0.0)).raw[-1].seq == 3


def test_writes_awaited_on_an_event_loop_share_the_writer_threads_group_commit(store):
    """The ingest route's path: `write_async` queues each write straight from the event loop, and every
    coroutine hears of its own outcome after the one commit its group shares (here: a first write holds
    the writer thread while five more are queued; one of them is refused and rolls back alone)."""
    seen = commits(store)

    async def ingest_all() -> list[object]:
        first = asyncio.ensure_future(store.write_async("w0", 0.0, 2.0, plan_for(0.0, slow=0.5), None))
        await asyncio.sleep(0.1)  # w0 is being written
        rest = [store.write_async(f"w{k}", 0.0, 2.0, plan_for(0.0, fail=k == 3), None) for k in range(1, WRITERS)]
        return await asyncio.gather(first, *rest, return_exceptions=True)

    outcome = asyncio.run(ingest_all())
    assert isinstance(outcome[3], ValueError)
    assert all(isinstance(outcome[k], Batch) for k in set(range(WRITERS)) - {3}), outcome
    assert len(seen) == 2  # w0 alone, then the five queued meanwhile
    stored = {target: count for target, count, _ in store.list_targets()}
    assert stored == {f"w{k}": 3 for k in range(WRITERS) if k != 3}


def test_a_write_whose_coroutine_is_cancelled_is_still_committed_and_disturbs_no_other(store):
    async def cancel_one() -> tuple[object, object]:
        gone = asyncio.ensure_future(store.write_async("gone", 0.0, 2.0, plan_for(0.0, slow=0.3), None))
        await asyncio.sleep(0.05)
        gone.cancel()
        kept = store.write_async("kept", 0.0, 2.0, plan_for(0.0), None)
        return await asyncio.gather(gone, kept, return_exceptions=True)

    gone, kept = asyncio.run(cancel_one())
    assert isinstance(gone, asyncio.CancelledError) and isinstance(kept, Batch)
    # the cancelled caller is not answered, but what was handed to the writer is written whole
    assert {target: count for target, count, _ in store.list_targets()} == {"gone": 3, "kept": 3}


def test_dispose_stops_the_writer_thread_after_what_was_queued_and_a_later_write_starts_another(store):
    def writers() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "efiln-sqlite-writer" and t.is_alive()]

    done: dict[str, object] = {}
    slow = threading.Thread(target=lambda: done.update(a=store.ingest("a", 0.0, 2.0, plan_for(0.0, slow=0.3))))
    slow.start()
    time.sleep(0.1)
    during = len(writers())  # this store's writer among them, writing a
    store.dispose()  # waits for the write in progress, which is committed
    slow.join(10)
    assert isinstance(done["a"], Batch) and len(writers()) == during - 1
    assert store.ingest("b", 0.0, 2.0, plan_for(0.0)).raw[-1].seq == 3
    assert {target: count for target, count, _ in store.list_targets()} == {"a": 3, "b": 3}


def test_a_batch_larger_than_one_insert_statement_is_stored_whole(store_url):
    """More rows than INSERT_CHUNK go in as several statements, each row once and in order, on both stores."""
    s = Store(store_url)
    n = INSERT_CHUNK + INSERT_CHUNK // 2 + 1

    def plan(history):
        raw = [Fix("raw", float(i), [1.0, 2.0, float(i)], [0.1] * 3, 0.0, True, (), "efiln@1") for i in range(n)]
        return Batch(raw, [], {"t": None})

    try:
        assert s.ingest("big", 0.0, float(n), plan).raw[-1].seq == n
        fixes, cursor = s.track("big", "raw", 0, None, None, 10_000)
        assert cursor == n
        assert [(f.seq, f.t, f.position[2]) for f in fixes] == [(i + 1, float(i), float(i)) for i in range(n)]
    finally:
        s.dispose()


def test_each_kind_of_fix_keeps_its_own_columns_across_statements(store_url):
    """Raw and filtered fixes in one batch, split over two inserts mid-kind: each row keeps every value its
    kind has, and NULL where its kind has none (the insert writes those as literals), raw fixes with and
    without a depth mixed."""
    import math

    from sqlalchemy import select

    from efiln.service.store import FILTERED_COLUMNS, RAW_COLUMNS, fixes

    s = Store(store_url)
    n = INSERT_CHUNK // 2 + INSERT_CHUNK // 8  # per kind: the first insert ends among the filtered fixes
    cov = [[1.0, 0.5, 0.0], [0.5, 2.0, 0.0], [0.0, 0.0, 3.0]]

    def plan(history):
        raw = [
            Fix(
                "raw",
                float(i),
                [1.0, 2.0, float(i)],
                [0.1, 0.2, 0.3],
                1e-3,
                True,
                ("far",),
                "efiln@1",
                cov=cov,
                reading=[4.0, 5.0, float(i)],
                stated=[0.05, 1e-6, 7.0, 0.5] if i % 3 else [0.05, 1e-6, math.nan, math.nan],  # no depth: NULL
            )
            for i in range(n)
        ]
        filtered = [Fix("filtered", float(i), [1.5, 2.5, float(i)], [0.4, 0.5, 0.6], 2e-3, False, (), "efiln@1",
                        [0.1, 0.2, 0.3], [0.01, 0.02, 0.03], cov=cov, mode_probability=0.25,
                        state=bytes([i % 256]) * 16) for i in range(n)]  # fmt: skip
        return Batch(raw, filtered, {"t": None})

    try:
        s.ingest("kinds", 0.0, float(n), plan)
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
        raw, filtered = rows[n - 1], rows[-1]
        assert (raw["ez"], raw["noise"], raw["noise_floor"], raw["depth"], raw["depth_std"]) == (
            n - 1,
            0.05,
            1e-6,
            7.0,
            0.5,
        )
        assert (raw["flags"], bool(raw["in_domain"]), raw["residual"]) == ("far", True, 1e-3)
        assert (filtered["vz"], filtered["svz"], filtered["mode_probability"]) == (0.3, 0.03, 0.25)
        assert bytes(filtered["packed_state"]) == bytes([(n - 1) % 256]) * 16 and not filtered["in_domain"]
        page, _ = s.track("kinds", "filtered", 0, None, None, 10_000)
        assert page[-1].cov == cov and page[-1].velocity == [0.1, 0.2, 0.3]
    finally:
        s.dispose()


def counting_plan(t0: float, seen: list):
    """plan_for's batch less the times already stored (as the ingest's plan skips them), each call noting the
    filter state and the stored times it was planned from."""

    def plan(history):
        seen.append((history.filter_state, sorted(history.stored_times)))
        times = [t0 + i for i in range(3) if t0 + i not in history.stored_times]
        raw = [Fix("raw", t, [1.0, 2.0, 3.0], [0.1] * 3, 0.0, True, (), "efiln@1") for t in times]
        return Batch(raw, [], {"t": t0 + 2})

    return plan


def test_a_stored_target_is_planned_while_another_batch_is_being_written(store):
    """A batch of a target already stored is planned in a read transaction: SQLite's WAL readers do not
    wait for the open write of another batch (here, one that holds the writer until told to go on)."""
    store.ingest("a", 0.0, 2.0, plan_for(0.0))
    store.ingest("b", 0.0, 2.0, plan_for(0.0))
    writing, go_on = threading.Event(), threading.Event()

    def held(history):
        writing.set()
        assert go_on.wait(10)
        return plan_for(10.0)(history)

    other = threading.Thread(target=store.ingest, args=("b", 10.0, 12.0, held))
    other.start()
    try:
        assert writing.wait(10)
        seen: list = []
        ahead = store.plan_ahead("a", 10.0, 12.0, counting_plan(10.0, seen))
        assert ahead is not None and seen == [({"t": None}, [])]  # planned from what a's first batch stored
        assert [f.seq for f in ahead.batch.raw] == [4, 5, 6]
    finally:
        go_on.set()
        other.join(10)
    assert store.write("a", 10.0, 12.0, counting_plan(10.0, seen), ahead).raw[-1].seq == 6
    assert len(seen) == 1  # nobody wrote a in between: stored as planned
    assert {target: count for target, count, _ in store.list_targets()} == {"a": 6, "b": 6}


def test_a_batch_planned_ahead_is_planned_again_if_another_writer_came_between(store, tmp_path):
    """Another process (here a second Store on the same file) writes the target between a batch's plan
    and its write: the write finds the target's last_seq moved, stores nothing of the stale plan, and
    plans again inside its transaction, from what the other wrote (here the same readings: a vehicle
    resending a batch to another replica, so the plan stored would have doubled them)."""
    store.ingest("t", 0.0, 2.0, plan_for(0.0))
    seen: list = []
    plan = counting_plan(10.0, seen)
    ahead = store.plan_ahead("t", 10.0, 12.0, plan)
    other = Store(store.url)
    try:
        other.ingest("t", 10.0, 12.0, counting_plan(10.0, []))  # the same readings, sent to the other replica
    finally:
        other.dispose()
    assert [f.seq for f in ahead.batch.raw] == [4, 5, 6]  # as the other handed them out too
    batch = store.write("t", 10.0, 12.0, plan, ahead)
    assert seen == [({"t": None}, []), ({"t": 12.0}, [10.0, 11.0, 12.0])]  # planned again, seeing the other's
    assert batch.raw == []  # all three already stored: skipped
    fixes, cursor = store.track("t", "raw", 0, None, None, 100)
    assert cursor == 6 and [(f.seq, f.t) for f in fixes] == [(i + 1, t) for i, t in enumerate([0, 1, 2, 10, 11, 12])]


def test_a_filter_state_is_stored_as_json_that_loads_back_exactly():
    import json
    import math

    import numpy as np

    from efiln.service.store import _state_from_json, _state_json
    from efiln.tracking import TrackState

    rng = np.random.default_rng(3)
    state = TrackState(1765600000.1, rng.standard_normal((2, 6)) * 1e-7, rng.standard_normal((2, 6, 6)) * 1e5,
                       np.array([0.3, 0.7]), 2, ("gated",)).to_dict()  # fmt: skip
    text = _state_json(state)
    assert text != json.dumps(state) and _state_from_json(text) == state  # orjson's, exact
    odd = {"t": None, "x": [math.nan, math.inf, 0.1]}
    text = _state_json(odd)
    assert text == json.dumps(odd)  # a None or a non-finite float: json's, which keeps them
    back = _state_from_json(text)
    assert back["t"] is None and math.isnan(back["x"][0]) and back["x"][1:] == [math.inf, 0.1]
