"""The heads a sole writer keeps (service/store/heads.py): a batch after its target's state starts from the
head the last commit left, without a read; a write by another process is caught at commit and read again."""

import asyncio

import pytest
from prometheus_client import REGISTRY

from efiln.service.store import Batch, Head, Store, TargetMoved
from efiln.service.store.heads import Heads
from tests.service.test_store import STATE, raw_fix
from tests.service.test_targets import batch as readings
from tests.service.test_targets import flight


def batch(target: str, t0: float, n: int = 3, state: bytes = STATE) -> Batch:
    """n raw fixes from t0 on, 1 s apart, and a filter state at the last of them."""
    return Batch(target, [raw_fix(t0 + i) for i in range(n)], [], state, state_t=t0 + n - 1)


def test_a_head_is_known_after_its_state_only_and_the_oldest_is_dropped_first():
    heads = Heads(limit=2)
    heads.committed("a", 3, b"s", 10.0)
    assert heads.get("a", 10.5) == heads.get("a", 11.0) and heads.get("a", 11.0).last_seq == 3
    assert heads.get("a", 10.0) is None and heads.get("a", 9.0) is None  # at or before the state: read
    assert heads.get("b", 11.0) is None
    heads.committed("b", 1, b"s", 1.0)
    heads.committed("a", 4, b"t", 12.0)  # written again: the newest
    heads.committed("c", 1, b"s", 1.0)  # over the limit: b, the least recently written, goes
    assert heads.get("b", 2.0) is None and heads.get("a", 13.0).state == b"t" and len(heads) == 2
    heads.committed("a", 5, b"u", None)  # no state told: not known
    heads.forget("c")
    assert len(heads) == 0


@pytest.fixture
def stores(tmp_path):
    """This process's store (the sole writer, as it believes) and another process's on the same file."""
    url = f"sqlite:///{tmp_path}/store.sqlite3"
    ours, theirs = Store(url, sole_writer=True), Store(url)
    ours.ensure_schema()
    yield ours, theirs
    ours.dispose()
    theirs.dispose()


def test_a_batch_after_the_state_starts_from_the_head_of_the_last_commit(stores):
    ours, _ = stores
    assert ours.head("a", 0.0, 2.0) == Head(0, None, frozenset())  # read: nothing known yet
    asyncio.run(ours.commit(batch("a", 0.0), 0))
    assert ours.head("a", 3.0, 5.0) == Head(3, STATE, frozenset())  # as kept (the next test: not read)
    assert ours.head("a", 2.0, 5.0) == Head(3, STATE, frozenset({2.0}))  # not after the state: read
    plain = Store(ours.url)
    asyncio.run(plain.commit(batch("b", 0.0), 0))
    assert plain.heads.limit == 0 and len(plain.heads) == 0  # not told it writes alone: keeps none
    plain.dispose()
    assert Store("postgresql+psycopg://x@127.0.0.1/x", sole_writer=True).heads.limit == 0  # shared by replicas


def test_a_write_by_another_process_is_caught_at_commit_and_read_again(stores):
    ours, theirs = stores
    asyncio.run(ours.commit(batch("a", 0.0), 0))
    asyncio.run(theirs.commit(batch("a", 3.0, state=b"theirs"), 3))  # the head kept here is behind now
    stale = ours.head("a", 6.0, 8.0)
    assert stale.last_seq == 3
    with pytest.raises(TargetMoved):
        asyncio.run(ours.commit(batch("a", 6.0), stale.last_seq))
    assert ours.head("a", 6.0, 8.0) == Head(6, b"theirs", frozenset())  # forgotten, so read
    asyncio.run(ours.commit(batch("a", 6.0), 6))
    assert ours.head("a", 9.0, 9.0).last_seq == 9


def replans() -> float:
    return REGISTRY.get_sample_value("efiln_ingest_replans_total") or 0.0


@pytest.mark.anyio
async def test_ingest_beside_another_writer_plans_again_and_keeps_every_fix(make_client):
    """Two apps on one store file, each believing it writes alone: the second's batch of a target the first
    wrote moves its head; the first's next batch is refused at commit, planned again from a read, stored."""
    t, truth = flight(10)
    first, second = await make_client(), await make_client()  # the same file (the test's own)
    for client, part in ((first, slice(0, 3)), (second, slice(3, 6))):
        assert (await client.post("/v1/targets/v/fixes", json=readings(t[part], truth[part]))).status_code == 201
    before = replans()
    answer = await first.post("/v1/targets/v/fixes", json=readings(t[6:9], truth[6:9]))
    assert answer.status_code == 201 and replans() - before == 1
    assert [f["seq"] for f in answer.json()["fixes"]] == [13, 14, 15]  # after the other app's 7 to 12
    track = (await first.get("/v1/targets/v/track", params={"kind": "raw"})).json()["fixes"]
    assert [f["t"] for f in track] == t[:9].tolist()
    later = await first.post("/v1/targets/v/fixes", json=readings(t[9:], truth[9:]))
    assert later.status_code == 201 and replans() - before == 1  # its own commit left the head it starts from
