"""The SQLite store's group commit: writes queued behind the writer lock share one transaction and one
fsync, each answered only after that commit; a write that fails rolls back alone, a failed commit fails
them all."""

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
        time.sleep(slow)  # the leader's write: long enough for the others to queue behind it
        if fail:
            raise ValueError("this batch is refused")
        raw = [Fix("raw", t0 + i, [1.0, 2.0, 3.0], [0.1] * 3, 0.0, True, (), "efiln@1") for i in range(3)]
        return Batch(raw, [], {"t": None})

    return plan


def write_concurrently(store: Store, failing: set[int]) -> dict[int, object]:
    """WRITERS threads ingest one batch each into targets w0..w5; writer 0 leads and holds the lock a while."""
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
    seen: list[int] = []
    event.listen(store.engine, "commit", lambda conn: seen.append(1))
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

    def arm(history):  # writer 0 leads, and from its commit on every commit fails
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
    kind has, and NULL where its kind has none (the insert writes those as literals)."""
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
                stated=[0.05, 1e-6, 7.0, 0.5],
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
            assert [c for c, v in r.items() if v is None] == [c for c in r if c not in has]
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
