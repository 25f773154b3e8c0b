"""Ingest's admission (service/admission.py): a few batches past the door, the rest wait, then 429."""

import asyncio

import pytest

from efiln.service import ingest
from efiln.service.admission import Admission
from efiln.service.body import ApiError
from tests.service.test_targets import batch, flight

pytestmark = pytest.mark.anyio


def app_of(client):
    return client._transport.app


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
