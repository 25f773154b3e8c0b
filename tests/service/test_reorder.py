"""Out-of-order readings and the smoothed track: a reading within the reorder window is filtered in
time order (the filter reruns from the state stored before it), and the track is the one in-order
posting makes; the smoothed track is the RTS smoother over the stored states. The fleet: 8 clients,
interleaved batches, two replicas on one PostgreSQL."""

import random
import threading
import time

import httpx
import numpy as np
import pytest

from efiln.tracking import FilterParams, smooth
from tests.service.conftest import postgres_schema, postgres_url, running_service
from tests.service.test_targets import batch, flight

T_TOLERANCE = 1e-9  # m: what "the same track" means (the localizer's last bits may differ by batch)


def newest_per_t(fixes: list[dict]) -> dict[float, dict]:
    """A poller's view: of every fix it received, the newest (highest seq) for each t."""
    out: dict[float, dict] = {}
    for fix in sorted(fixes, key=lambda f: f["seq"]):
        out[fix["t"]] = fix
    return out


def max_difference(a: dict[float, dict], b: dict[float, dict]) -> float:
    assert a.keys() == b.keys()
    return max(float(np.max(np.abs(np.subtract(a[t]["position"], b[t]["position"])))) for t in a)


async def whole(client, target, kind="filtered", **params):
    fixes, after = [], 0
    while True:
        page = (await client.get(f"/v1/targets/{target}/track", params={"kind": kind, "after": after, **params})).json()
        if not page["fixes"]:
            return fixes
        fixes += page["fixes"]
        after = page["next"]


@pytest.mark.anyio
async def test_readings_out_of_order_within_the_window_make_the_in_order_track(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(120)
    chunks = [slice(i, i + 10) for i in range(0, 120, 10)]
    for c in chunks:
        assert (await client.post("/v1/targets/ordered/fixes", json=batch(t[c], truth[c], seed=c.start))).status_code
    reference = newest_per_t(await whole(client, "ordered"))

    order = [0, 2, 1, 3, 5, 4, 6, 9, 7, 8, 11, 10]  # some batches a few seconds late
    received, cursor = [], 0
    for k in order:
        c = chunks[k]
        answer = (await client.post("/v1/targets/shuffled/fixes", json=batch(t[c], truth[c], seed=c.start))).json()
        assert not any("late" in f["flags"] for f in answer["fixes"])
        page = (await client.get("/v1/targets/shuffled/track", params={"after": cursor, "limit": 10000})).json()
        received += page["fixes"]
        cursor = page["next"]
        # the answer's filtered fixes are what was (re)stored: this batch's and every one after it
        assert [f["t"] for f in answer["filtered"]] == sorted(f["t"] for f in answer["filtered"])
    stored = await whole(client, "shuffled")
    assert len(stored) == 120  # one filtered fix per reading: replaced ones are gone
    assert max_difference(newest_per_t(stored), reference) <= T_TOLERANCE
    assert max_difference(newest_per_t(received), reference) <= T_TOLERANCE  # a poller ends with the same track
    assert newest_per_t(received) == newest_per_t(stored)
    fix = stored[-1]
    assert np.allclose(np.sqrt(np.diagonal(fix["cov"])), fix["std"]) and 0 <= fix["mode_probability"] <= 1
    latest = (await client.get("/v1/targets/shuffled/latest")).json()
    assert latest["t"] == t[-1] and latest["position"] == reference[t[-1]]["position"]


@pytest.mark.anyio
async def test_a_late_batch_replaces_the_fixes_after_it_with_new_seqs(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(30)
    first = (await client.post("/v1/targets/a/fixes", json=batch(t[:10], truth[:10]))).json()
    third = (await client.post("/v1/targets/a/fixes", json=batch(t[20:], truth[20:]))).json()
    cursor = max(f["seq"] for f in third["filtered"])
    second = (await client.post("/v1/targets/a/fixes", json=batch(t[10:20], truth[10:20], seed=1))).json()
    assert [f["t"] for f in second["filtered"]] == t[10:].tolist()  # its own and the 10 after it, refiltered
    assert min(f["seq"] for f in second["filtered"]) > cursor
    new = (await client.get("/v1/targets/a/track", params={"after": cursor})).json()["fixes"]
    assert [f["t"] for f in new] == t[10:].tolist()
    assert [f["t"] for f in await whole(client, "a")] == t[:10].tolist() + t[10:].tolist()
    assert first["filtered"][-1]["flags"] == [] and third["filtered"][0]["t"] == t[20]


@pytest.mark.anyio
async def test_the_smoothed_track_is_rts_over_the_stored_states(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(300)
    for i in range(0, 300, 50):
        await client.post("/v1/targets/s/fixes", json=batch(t[i : i + 50], truth[i : i + 50], seed=i))
    filtered = await whole(client, "s")
    smoothed = await whole(client, "s", kind="smoothed")
    assert [f["t"] for f in smoothed] == [f["t"] for f in filtered]
    assert [f["seq"] for f in smoothed] == [f["seq"] for f in filtered]
    assert set(smoothed[0]) >= {"cov", "velocity", "velocity_std", "mode_probability", "residual", "valid"}
    error = {
        k: np.abs(np.array([f["position"] for f in fx]) - truth)[30:].mean()
        for k, fx in (("f", filtered), ("s", smoothed))
    }
    assert error["s"] < 0.8 * error["f"], error
    assert smoothed[-1]["position"] == filtered[-1]["position"]  # the last one is the filtered one
    # the smoother's own answer on the stored states (read back through the store)
    store = client._transport.app.state.store
    _, states, _ = store.smoothing_window("s", 0, None, None, 10_000, 1e9)
    direct = smooth([s for _, s in states], FilterParams())
    assert np.allclose([e.position for e in direct], [f["position"] for f in smoothed], atol=1e-12, rtol=0)
    # a window: from/to bound it, and its last fix is then the filtered one
    lo, hi = t[100], t[150]
    window = (await client.get("/v1/targets/s/track", params={"kind": "smoothed", "from": lo, "to": hi})).json()
    assert [f["t"] for f in window["fixes"]] == t[100:151].tolist()
    assert window["fixes"][-1]["position"] == filtered[150]["position"]
    # the cursor rules are the filtered track's: after=next gives only newer fixes
    page = (await client.get("/v1/targets/s/track", params={"kind": "smoothed", "limit": 100})).json()
    rest = (await client.get("/v1/targets/s/track", params={"kind": "smoothed", "after": page["next"]})).json()
    assert [f["t"] for f in page["fixes"] + rest["fixes"]] == t.tolist()
    assert page["fixes"] == smoothed[:100]  # a page's look-ahead reaches far enough to be the whole track's


def test_fleet_of_8_clients_on_two_replicas_makes_the_in_order_track(models_dir, tmp_path):
    """8 clients post interleaved batches of one target to two replicas on one PostgreSQL at once."""
    n, clients, size = 640, 8, 6  # 13 batches of 6 and one of 2 per client; the in-order ones of 10
    t, truth = flight(n)
    readings = batch(t, truth)["readings"]
    # Reading k goes to client k % 8, which posts its share in time order, batches of 6 (4.8 s each).
    shares = [[readings[k] for k in range(c, n, clients)] for c in range(clients)]
    with postgres_schema() as schema:
        env = {"EFILN_DATABASE_URL": postgres_url(schema), "EFILN_TRACK__REORDER_S": "300"}
        with (
            running_service(models_dir, tmp_path, **env) as (one, _),
            running_service(models_dir, tmp_path, **env) as (two, _),
        ):
            replicas = [one, two]
            answers: list[dict] = []
            failures: list[str] = []
            go = threading.Barrier(clients)

            def client(c: int) -> None:
                rng = random.Random(c)
                with httpx.Client(timeout=60) as http:
                    go.wait()
                    for b, first in enumerate(range(0, len(shares[c]), size)):
                        body = {"readings": shares[c][first : first + size], "noise": 0.05}
                        r = http.post(f"{replicas[(c + b) % 2]}/v1/targets/fleet/fixes", json=body)
                        if r.status_code != 201:
                            failures.append(r.text)
                        answers.append(r.json())
                        time.sleep(rng.uniform(0, 0.02))

            started = time.monotonic()
            threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            fleet_s = time.monotonic() - started
            assert failures == []
            # The same readings posted in order, by one client, in batches of 10.
            with httpx.Client(timeout=60) as http:
                for first in range(0, n, 10):
                    body = {"readings": readings[first : first + 10], "noise": 0.05}
                    assert http.post(f"{one}/v1/targets/ordered/fixes", json=body).status_code == 201

                def track(url, target):
                    fixes, after = [], 0
                    while page := http.get(
                        f"{url}/v1/targets/{target}/track", params={"after": after, "limit": 10000}
                    ).json()["fixes"]:
                        fixes, after = fixes + page, page[-1]["seq"]
                    return fixes

                stored, reference = track(two, "fleet"), newest_per_t(track(one, "ordered"))
                raw = http.get(f"{one}/v1/targets/fleet/track", params={"kind": "raw", "limit": 10000}).json()
                replans = sum(replans_of(http.get(f"{url}/metrics").text) for url in replicas)
    late = [f for a in answers for f in a["fixes"] if "late" in f["flags"]]
    behind, lag = out_of_order([f for a in answers for f in a["fixes"]])
    received = newest_per_t([f for a in answers for f in a["filtered"]])  # what the answers carried
    difference = max_difference(newest_per_t(stored), reference)
    print(
        f"\nfleet: {n} readings, {len(answers)} batches, {behind} readings behind the newest stored before them "
        f"(by up to {lag:.1f} s), "
        f"{len(late)} late, {replans} planned again, {fleet_s:.1f} s; max |fleet - in order| = {difference:.3g} m"
    )
    assert late == [] and len(raw["fixes"]) == n
    assert len(stored) == n  # every reading filtered, once
    assert difference <= T_TOLERANCE
    assert max_difference(received, reference) <= T_TOLERANCE  # the newest answer for each t is the track
    assert behind > n // 4  # the test did send readings out of order


def replans_of(metrics: str) -> int:
    """How many batches a replica planned again (its commit found the target moved), from /metrics."""
    return sum(
        int(float(line.split()[-1])) for line in metrics.splitlines() if line.startswith("efiln_ingest_replans_total")
    )


def out_of_order(raw: list[dict]) -> tuple[int, float]:
    """How many readings were stored after a newer one (in seq order, t below the newest before it), and
    by how much at most, s."""
    newest, count, most = -np.inf, 0, 0.0
    for fix in sorted(raw, key=lambda f: f["seq"]):
        if fix["t"] < newest:
            count, most = count + 1, max(most, newest - fix["t"])
        newest = max(newest, fix["t"])
    return count, most


@pytest.mark.anyio
async def test_the_default_window_is_30_s_of_reading_time_behind_the_newest(make_client):
    client = await make_client()
    t, truth = flight(40)
    await client.post("/v1/targets/w/fixes", json=batch(t[:20], truth[:20]))  # t 0 .. 1.9 s
    shifted = batch(t[20:] + 40.0, truth[20:])  # t 42 .. 43.9 s: a gap, the filter restarts
    await client.post("/v1/targets/w/fixes", json=shifted)
    newest = t[-1] + 40.0
    inside = batch([newest - 29.5], [truth[20]])
    outside = batch([newest - 30.5], [truth[20]])
    far = (await client.post("/v1/targets/w/fixes", json=outside)).json()
    assert "late" in far["fixes"][0]["flags"] and far["filtered"] == []
    near = (await client.post("/v1/targets/w/fixes", json=inside)).json()
    assert "late" not in near["fixes"][0]["flags"]
    assert [f["t"] for f in near["filtered"]] == [newest - 29.5, *(t[20:] + 40.0).tolist()]
    stored = await whole(client, "w")
    assert sorted(f["t"] for f in stored) == sorted([*t[:20].tolist(), newest - 29.5, *(t[20:] + 40.0).tolist()])
