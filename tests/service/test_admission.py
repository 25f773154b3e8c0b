"""Ingest's admission (service/admission.py): a few batches past the door, the rest wait, then 429."""

import asyncio

import pytest
from prometheus_client.parser import text_string_to_metric_families

from efiln.service import ingest
from efiln.service.admission import Admission
from efiln.service.body import ApiError
from tests.service.test_targets import batch, flight

pytestmark = pytest.mark.anyio


def app_of(client):
    return client._transport.app


def refusals(metrics: str) -> float:
    families = text_string_to_metric_families(metrics)
    return next(s.value for f in families for s in f.samples if s.name == "efiln_ingest_refused_total")


async def test_a_batch_with_no_turn_within_the_bound_is_429_with_retry_after_and_stores_nothing(make_client):
    client = await make_client(ingest_active=1, ingest_queue_s=0.05)
    t, truth = flight(20)
    async with app_of(client).state.admission.turn():  # every place taken, as by a batch in progress
        refused = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    assert refused.status_code == 429
    assert refused.headers["retry-after"] == "1"
    assert "over capacity" in refused.json()["detail"]
    assert (await client.get("/v1/targets")).json()["targets"] == []
    metrics = (await client.get("/metrics")).text
    assert "efiln_ingest_refused_total 1.0" in metrics
    # the place given back, the same batch goes in whole
    accepted = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    assert accepted.status_code == 201 and len(accepted.json()["fixes"]) == 20


async def test_no_more_batches_than_ingest_active_are_worked_on_at_once(make_client, monkeypatch):
    client = await make_client(ingest_active=2, ingest_queue_s=30)
    inside, most = 0, 0
    decode = ingest.decode

    def counted(*args):  # decode runs inside the batch's turn, before its solve and plan
        nonlocal inside, most
        inside += 1
        most = max(most, inside)
        return decode(*args)

    real_aid = ingest.aid

    async def aid(*args, **kwargs):  # ... and the batch is still inside while it is aided (made slow here)
        nonlocal inside
        await real_aid(*args, **kwargs)
        await asyncio.sleep(0.01)
        inside -= 1

    monkeypatch.setattr(ingest, "decode", counted)
    monkeypatch.setattr(ingest, "aid", aid)
    t, truth = flight(80)
    posts = [client.post(f"/v1/targets/auv-{k}/fixes", json=batch(t[k::8], truth[k::8])) for k in range(8)]
    answers = await asyncio.gather(*posts)
    assert [r.status_code for r in answers] == [201] * 8
    assert most == 2


async def test_turns_go_in_arrival_order_and_a_released_turn_is_given_back_once():
    admission = Admission(active=1, queue_s=5)
    order = []

    async def batch(name):
        async with admission.turn() as turn:
            order.append(name)
            await asyncio.sleep(0.01)
            turn.release()
            turn.release()  # twice: still one place

    await asyncio.gather(*(batch(k) for k in range(5)))
    assert order == list(range(5))
    assert admission._slots._value == 1  # one place, as at the start: each turn gave it back once


async def test_a_refusal_leaves_the_places_as_they_were():
    admission = Admission(active=1, queue_s=0.02)
    async with admission.turn():
        with pytest.raises(ApiError) as refused:
            async with admission.turn():
                pass
    assert refused.value.status == 429 and refused.value.headers == {"Retry-After": "1"}
    async with admission.turn():  # the place is free again
        pass


async def test_a_batch_whose_target_stays_busy_past_the_bound_is_429_and_stores_nothing(make_client):
    client = await make_client(ingest_active=1, ingest_queue_s=0.05)
    t, truth = flight(20)
    state = app_of(client).state
    before = refusals((await client.get("/metrics")).text)
    busy = state.ingest_turns("auv-1")
    async with busy:  # the target's earlier batch, still committing
        refused = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
        assert state.admission._slots._value == 1  # the refused batch gave its place back
    assert refused.status_code == 429 and refused.headers["retry-after"] == "1"
    assert "earlier batches did not commit" in refused.json()["detail"]
    assert (await client.get("/v1/targets")).json()["targets"] == []
    assert refusals((await client.get("/metrics")).text) == before + 1  # the counter is the process's
    accepted = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    assert accepted.status_code == 201 and len(accepted.json()["fixes"]) == 20


async def test_waiting_for_the_target_counts_against_the_time_left_since_the_door():
    admission = Admission(active=1, queue_s=0.2)
    target = asyncio.Lock()
    await target.acquire()  # held by the target's previous batch
    loop = asyncio.get_running_loop()

    async def commit_after(seconds):
        await asyncio.sleep(seconds)
        target.release()

    async with admission.turn() as turn:
        assert turn.deadline == pytest.approx(loop.time() + 0.2, abs=0.05)
        releasing = asyncio.ensure_future(commit_after(0.02))
        await turn.wait_for(target)  # the previous batch commits in time: the lock is this batch's
        assert target.locked() and admission._slots._value == 1
        await releasing
    target.release()
    async with admission.turn() as turn:
        await target.acquire()  # another batch of the target holds it past the deadline
        await asyncio.sleep(0.1)  # half the time spent before asking
        started = loop.time()
        with pytest.raises(ApiError) as refused:
            await turn.wait_for(target)
        assert refused.value.status == 429 and refused.value.headers == {"Retry-After": "1"}
        assert loop.time() - started < 0.15  # what was left of 0.2 s, not 0.2 s more
    assert target.locked() and admission._slots._value == 1
