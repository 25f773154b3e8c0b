"""Targets and tracks over HTTP, against SQLite and PostgreSQL alike."""

import asyncio

import numpy as np
import pytest

from efiln import physics, trajectories

pytestmark = pytest.mark.anyio
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()


def batch(t, points, noise=0.05, seed=0):
    fields = physics.add_noise(
        physics.field(LAYOUT, np.asarray(points, dtype=float)), noise, np.random.default_rng(seed)
    )
    return {
        "readings": [{"t": float(ti), "field": f} for ti, f in zip(t, fields.tolist(), strict=False)],
        "noise": noise,
    }


def flight(n=200, rate=10.0):
    times, truth = trajectories.fly(trajectories.spiral, DOMAIN, 1.5, rate)
    return 1_765_600_000.0 + times[:n], truth[:n]


async def test_ingest_stores_raw_and_filtered_fixes(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(100)
    r = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    assert r.status_code == 201
    body = r.json()
    assert body["target_id"] == "auv-1" and body["skipped"] == []
    assert [f["t"] for f in body["fixes"]] == [f["t"] for f in body["filtered"]] == t.tolist()
    last = body["filtered"][-1]
    assert set(last) >= {"t", "position", "std", "residual", "flags", "velocity", "velocity_std", "seq"}
    assert "velocity" not in body["fixes"][-1]
    assert body["filtered"][0]["flags"] == ["reset"]  # a new track starts from its first fix
    # the filtered track is closer to the truth than the raw fixes
    raw = np.abs(np.array([f["position"] for f in body["fixes"]]) - truth)[30:].mean()
    filtered = np.abs(np.array([f["position"] for f in body["filtered"]]) - truth)[30:].mean()
    assert filtered < 0.7 * raw

    listing = (await client.get("/v1/targets")).json()["targets"]
    assert [(x["id"], x["count"]) for x in listing] == [("auv-1", 100)]
    assert listing[0]["last_fix"] == last and listing[0]["age_s"] > 0


async def test_latest_has_an_etag_and_304_until_it_changes(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(20)
    await client.post("/v1/targets/auv-1/fixes", json=batch(t[:10], truth[:10]))
    first = await client.get("/v1/targets/auv-1/latest")
    assert first.status_code == 200 and first.json()["t"] == t[9]
    etag = first.headers["etag"]
    assert (await client.get("/v1/targets/auv-1/latest", headers={"If-None-Match": etag})).status_code == 304
    await client.post("/v1/targets/auv-1/fixes", json=batch(t[10:], truth[10:]))
    again = await client.get("/v1/targets/auv-1/latest", headers={"If-None-Match": etag})
    assert again.status_code == 200 and again.json()["t"] == t[19] and again.headers["etag"] != etag
    raw = await client.get("/v1/targets/auv-1/latest", params={"kind": "raw"})
    assert raw.json()["t"] == t[19] and "velocity" not in raw.json()


async def test_track_cursor_gives_only_what_is_new(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(30)
    await client.post("/v1/targets/auv-1/fixes", json=batch(t[:20], truth[:20]))
    page = (await client.get("/v1/targets/auv-1/track", params={"limit": 15})).json()
    assert [f["t"] for f in page["fixes"]] == t[:15].tolist()
    page2 = (await client.get("/v1/targets/auv-1/track", params={"after": page["next"]})).json()
    assert [f["t"] for f in page2["fixes"]] == t[15:20].tolist()
    empty = (await client.get("/v1/targets/auv-1/track", params={"after": page2["next"]})).json()
    assert empty == {"fixes": [], "next": page2["next"]}
    await client.post("/v1/targets/auv-1/fixes", json=batch(t[20:], truth[20:]))
    new = (await client.get("/v1/targets/auv-1/track", params={"after": page2["next"]})).json()
    assert [f["t"] for f in new["fixes"]] == t[20:].tolist()
    raw = (await client.get("/v1/targets/auv-1/track", params={"kind": "raw", "from": t[5], "to": t[7]})).json()
    assert [f["t"] for f in raw["fixes"]] == t[5:8].tolist()


async def test_duplicates_are_skipped_and_late_readings_stored_unfiltered(make_client, store_url):
    # A window of 0.2 s: the reading 0.35 s older than the filter below is beyond it (within it: test_reorder.py).
    client = await make_client(database_url=store_url, track={"reorder_s": 0.2})
    t, truth = flight(20)
    body = batch(t[:10], truth[:10])
    first = (await client.post("/v1/targets/auv-1/fixes", json=body)).json()
    # a resent batch (its answer was lost) changes nothing
    resent = await client.post("/v1/targets/auv-1/fixes", json=body)
    assert resent.status_code == 201
    assert resent.json()["fixes"] == [] and len(resent.json()["skipped"]) == 10
    # a repeat inside a batch, and a reading older than the reorder window: stored raw, flagged late
    mixed = batch([t[12], t[12], t[11], t[5] + 0.05], [truth[12], truth[12], truth[11], truth[5]])
    answer = (await client.post("/v1/targets/auv-1/fixes", json=mixed)).json()
    assert [s["t"] for s in answer["skipped"]] == [t[12]]
    assert [f["t"] for f in answer["fixes"]] == [t[5] + 0.05, t[11], t[12]]
    assert "late" in answer["fixes"][0]["flags"]
    assert [f["t"] for f in answer["filtered"]] == [t[11], t[12]]
    listing = (await client.get("/v1/targets")).json()["targets"][0]
    assert listing["count"] == 13 and listing["last_fix"]["t"] == t[12]
    raw = (
        await client.get("/v1/targets/auv-1/track", params={"kind": "raw", "after": first["filtered"][-1]["seq"]})
    ).json()
    assert [f["t"] for f in raw["fixes"]] == [t[5] + 0.05, t[11], t[12]]  # the late fix is new to a poller too


async def test_acknowledged_fixes_and_the_filter_survive_a_restart(make_client, store_url):
    t, truth = flight(40)
    client = await make_client(database_url=store_url)
    acked = (await client.post("/v1/targets/auv-1/fixes", json=batch(t[:20], truth[:20]))).json()
    again = await make_client(database_url=store_url)  # a new process on the same store
    track = (await again.get("/v1/targets/auv-1/track", params={"kind": "raw"})).json()["fixes"]
    assert track == acked["fixes"]
    more = (await again.post("/v1/targets/auv-1/fixes", json=batch(t[20:], truth[20:]))).json()
    assert more["filtered"][0]["flags"] == []  # the filter picked up where it stopped, no reset
    assert more["filtered"][0]["seq"] > acked["filtered"][-1]["seq"]


async def test_concurrent_batches_of_one_target_are_serialized(make_client, store_url):
    client = await make_client(database_url=store_url)
    t, truth = flight(80)
    answers = await asyncio.gather(
        *[
            client.post("/v1/targets/auv-1/fixes", json=batch(t[i : i + 10], truth[i : i + 10], seed=i))
            for i in range(0, 80, 10)
        ]
    )
    assert all(a.status_code == 201 for a in answers)
    raw = (await client.get("/v1/targets/auv-1/track", params={"kind": "raw", "limit": 1000})).json()["fixes"]
    assert sorted(f["t"] for f in raw) == t.tolist()
    seqs = [f["seq"] for a in answers for f in a.json()["fixes"] + a.json()["filtered"]]
    assert len(set(seqs)) == len(seqs) == 80 + sum(len(a.json()["filtered"]) for a in answers)


@pytest.mark.parametrize(
    "payload, status, message",
    [
        ({"readings": []}, 422, "non-empty"),
        ({"readings": [{"t": 1.0}]}, 422, "with the keys 't' and 'field'"),
        # the first item refused is named, whatever the others hold
        ({"readings": [{"t": 1.0, "field": [1, 2, 3]}, [1, 2], {"t": 2.0}]}, 422, "'readings' item 1 must be"),
        (
            {"readings": [{"t": 1.0, "field": [1, 2, 3]}, {"t": 2.0, "field": [1, 2, 3], "zz": 1}]},
            422,
            "'readings' item 1 must be an object with the keys 't' and 'field' (and optionally",
        ),  # fmt: skip
        ({"readings": [{"t": 1.0, "field": [1, 2, 3], "z": 1.0, "depth": 2.0}]}, 422, "item 0: give 'z'"),
        ({"readings": [{"t": "now", "field": [1, 2, 3]}]}, 422, "must be a number"),
        ({"readings": [{"t": 1.0, "field": [1, 2]}]}, 422, "3 numbers"),
        ({"readings": [{"t": 1.0, "field": [0, 0, 0]}]}, 422, "zero field"),
        ({"readings": [{"t": 1.0, "field": [1, 2, 3]}], "noise": 2}, 422, "noise"),
        ({"readings": [{"t": 1.0, "field": [1, 2, 3]}], "extra": 1}, 422, "unknown fields"),
        ({"readings": [{"t": 1.0, "field": [1, 2, 3]}], "model": "nope"}, 404, "no model"),
    ],
)
async def test_bad_ingest_is_refused_and_stores_nothing(client, payload, status, message):
    r = await client.post("/v1/targets/auv-1/fixes", json=payload)
    assert r.status_code == status and message in r.json()["detail"]
    assert (await client.get("/v1/targets")).json() == {"targets": []}


async def test_unknown_target_and_bad_ids_and_queries(client):
    assert (await client.get("/v1/targets/nobody/latest")).status_code == 404
    assert (await client.get("/v1/targets/nobody/track")).status_code == 404
    assert (await client.post("/v1/targets/a b/fixes", json={"readings": []})).status_code == 422
    t, truth = flight(3)
    await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    for params in ({"kind": "both"}, {"after": -1}, {"after": 2**63}, {"limit": 0}, {"from": "nan"}):
        r = await client.get("/v1/targets/auv-1/track", params=params)
        assert r.status_code == 422, params
    last = await client.get("/v1/targets/auv-1/track", params={"after": 2**63 - 1})  # found by fuzzing: was a 500
    assert last.json() == {"fixes": [], "next": 2**63 - 1}


async def test_store_down_ingest_is_503_but_localization_serves(make_client):
    client = await make_client(database_url="postgresql+psycopg://postgres@127.0.0.1:1/test")
    t, truth = flight(3)
    r = await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))
    assert r.status_code == 503 and r.headers["retry-after"] == "5" and "unavailable" in r.json()["detail"]
    assert (await client.get("/v1/targets")).status_code == 503
    assert (
        await client.post("/v1/localize", json={"fields": physics.field(LAYOUT, truth).tolist()})
    ).status_code == 200
    ready = await client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["store"].startswith("down")


async def test_a_reading_without_finite_answers_is_refused_and_nothing_stored(client):
    # found by fuzzing: a reading of ~1e-150 V/m gave a filtered residual of inf (null in JSON)
    r = await client.post(
        "/v1/targets/a/fixes",
        json={"readings": [{"field": [0.0, -3.8786867283955927e-208, -2.8086504273672695e-151], "t": 1.0}]},
    )
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    assert (await client.get("/v1/targets")).json() == {"targets": []}


async def test_fixes_carry_the_crb_shaped_covariance_scaled_to_their_std(make_client, store_url):
    from efiln.service.settings import Settings
    from efiln.tracking import FilterParams
    from efiln.uncertainty import fisher_covariance

    assert FilterParams(**Settings().track.model_dump(exclude={"reorder_s"})) == FilterParams()  # its defaults
    client = await make_client(database_url=store_url)
    t, truth = flight(40)
    body = (await client.post("/v1/targets/auv-1/fixes", json=batch(t, truth))).json()
    raw, filtered = body["fixes"], body["filtered"]
    cov = np.array([f["cov"] for f in raw])
    std = np.array([f["std"] for f in raw])
    np.testing.assert_allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), std, rtol=1e-12)
    crb = np.moveaxis(fisher_covariance(LAYOUT, np.array([f["position"] for f in raw]).T, 0.05), -1, 0)
    scale = np.sqrt(np.diagonal(crb, axis1=1, axis2=2))
    np.testing.assert_allclose(cov / (std[:, :, None] * std[:, None, :]), crb / (scale[:, :, None] * scale[:, None, :]))
    assert np.abs(cov[:, 0, 1]).max() > 0  # correlated, not axis-aligned
    for f in filtered:
        c = np.array(f["cov"])
        assert c.shape == (3, 3) and np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > 0)
        np.testing.assert_allclose(np.sqrt(np.diagonal(c)), f["std"], rtol=1e-12)
        assert 0.0 <= f["mode_probability"] <= 1.0
    stored = (await client.get("/v1/targets/auv-1/track")).json()["fixes"]
    assert [f["cov"] for f in stored] == [f["cov"] for f in filtered]  # stored as answered, exactly


async def test_a_batch_planned_on_the_event_loop_or_in_a_thread_gets_the_same_answer(make_client, tmp_path):
    """Bodies up to ingest_inline_bytes are localized and filtered on the event loop, larger ones in a
    worker thread: the answers and the stored track are the same either way (0 sends every one to a thread)."""
    t, truth = flight(60)
    tracks = []
    for inline, name in ((1 << 20, "loop"), (0, "thread")):
        client = await make_client(database_url=f"sqlite:///{tmp_path}/{name}.sqlite3", ingest_inline_bytes=inline)
        answers = [
            (await client.post("/v1/targets/auv-1/fixes", json=batch(t[i : i + 20], truth[i : i + 20], seed=i))).json()
            for i in (0, 20, 40)
        ]
        stored = (await client.get("/v1/targets/auv-1/track", params={"limit": 1000})).json()["fixes"]
        tracks.append((answers, stored))
    assert tracks[0] == tracks[1]
    assert [f["seq"] for f in tracks[0][1]] == [s for i in range(3) for s in range(40 * i + 21, 40 * i + 41)]


def test_a_fixs_covariance_reuses_the_amortized_heads_crb_shape_and_computes_the_rest():
    """The amortized path hands its Cramer-Rao covariance per unit noise (`Fixes.crb_shape`); the
    fix's covariance from it is the one computed afresh, to rounding; rows without it are computed."""
    from efiln.bundle import load_bundle
    from efiln.service.tracks import fix_covariance
    from efiln.solver import Localizer
    from tests.conftest import ROOT

    localizer = Localizer.from_bundle(load_bundle(ROOT / "models" / "efiln" / "3"))
    rng = np.random.default_rng(5)
    readings = physics.add_noise(physics.field(localizer.layout, localizer.domain.sample(300, rng)), 0.05, rng)
    fixes = localizer.localize(readings, True, 0.05)
    assert fixes.crb_shape is not None and set(fixes.posterior) >= {"amortized"}
    shape = fixes.crb_shape.copy()
    shape[::7] = np.nan  # as for rows the sampler answered
    fresh = fix_covariance(localizer, fixes.positions, fixes.std, 0.05)
    for given in (fixes.crb_shape, shape):
        reused = fix_covariance(localizer, fixes.positions, fixes.std, 0.05, crb_shape=given)
        np.testing.assert_allclose(reused, fresh, rtol=1e-9, atol=1e-12 * np.abs(fresh).max())
    np.testing.assert_array_equal(fix_covariance(localizer, fixes.positions, fixes.std, 0.05, crb_shape=shape)[::7],
                                  fresh[::7])  # fmt: skip
    # with a depth the solver gives no shape of the head's (the head declines): computed afresh with it
    z, depth = fixes.positions[:, 2].copy(), np.full(len(readings), 0.5)
    aided = localizer.localize(readings, True, 0.05, z=z, z_std=0.5)
    assert aided.crb_shape is None or not np.isfinite(aided.crb_shape).all(axis=(1, 2)).any()
    np.testing.assert_array_equal(
        fix_covariance(localizer, aided.positions, aided.std, 0.05, 0.0, depth, aided.crb_shape),
        fix_covariance(localizer, aided.positions, aided.std, 0.05, 0.0, depth),
    )


def test_filtered_fixes_hold_what_the_runs_estimates_hold():
    """`filtered_fixes` reads the run's arrays at once; `Filtered.estimates` (what `TrackFilter.update`
    answers) builds an Estimate a fix: the same values, to the bit."""
    from efiln.service.fixes import Fix
    from efiln.service.tracks import filtered_fixes
    from efiln.tracking import FilterParams, TrackFilter

    t, truth = flight(60)
    rng = np.random.default_rng(2)
    positions = truth + rng.normal(0, 0.5, truth.shape)
    covs = np.repeat(np.eye(3)[None] * 0.25, len(t), axis=0)
    run = TrackFilter(FilterParams()).run(t, positions, covs, [None] * len(t))
    inputs = [
        Fix("raw", float(ti), p, [0.5] * 3, 0.0, True, (), "efiln@3")
        for ti, p in zip(t, positions.tolist(), strict=True)
    ]
    misses = [0.001 * i for i in range(len(t))]
    for fix, e, miss, state in zip(
        filtered_fixes(inputs, run, misses), run.estimates(), misses, run.states(), strict=True
    ):
        assert (fix.t, fix.position, fix.std, fix.velocity, fix.velocity_std) == (
            e.t, e.position, e.std, e.velocity, e.velocity_std
        )  # fmt: skip
        assert (fix.flags, fix.cov, fix.mode_probability, fix.residual, fix.state) == (
            e.flags, e.cov, e.mode_probability, miss, state
        )  # fmt: skip


async def test_a_reading_without_a_finite_residual_names_its_item_on_a_stored_target_too(client):
    """Planned ahead (the target is stored), the bad reading is named by its item in the request."""
    t, truth = flight(20)
    assert (await client.post("/v1/targets/a/fixes", json=batch(t, truth))).status_code == 201
    good = batch(t + 10, truth)["readings"][:2]
    bad = {"field": [0.0, -3.8786867283955927e-208, -2.8086504273672695e-151], "t": float(t[-1] + 1)}
    r = await client.post("/v1/targets/a/fixes", json={"readings": [*good, bad], "noise": 0.05})
    assert r.status_code == 422 and "'readings' item 2 has no finite" in r.json()["detail"], r.json()
    assert (await client.get("/v1/targets")).json()["targets"][0]["count"] == 20


async def test_a_batch_whose_target_another_replica_stores_meanwhile_is_planned_again(make_client, store_url):
    """Another replica (a second app on the same store) stores the same readings between this batch's plan
    and its commit: the commit finds the target moved, and the batch is read and planned again, so each
    reading is stored once (here all of them skipped: the other replica had them)."""
    t, truth = flight(20)
    client = await make_client(database_url=store_url)
    other = await make_client(database_url=store_url)
    first = batch(t[:10], truth[:10])
    assert (await client.post("/v1/targets/a/fixes", json=first)).status_code == 201
    store = client._transport.app.state.store
    commit, tries = store.commit, []
    resent = batch(t[10:], truth[10:])

    async def meanwhile(written, expected, **options):
        tries.append(expected)
        if len(tries) == 1:
            assert (await other.post("/v1/targets/a/fixes", json=resent)).status_code == 201
        return await commit(written, expected, **options)

    store.commit = meanwhile
    answer = (await client.post("/v1/targets/a/fixes", json=resent)).json()
    assert tries == [20, 40]  # planned again from what the other replica stored, which holds every reading
    assert answer["fixes"] == [] and [s["t"] for s in answer["skipped"]] == t[10:].tolist()
    raw = (await client.get("/v1/targets/a/track", params={"kind": "raw"})).json()["fixes"]
    assert [f["t"] for f in raw] == t.tolist()
    filtered = (await client.get("/v1/targets/a/track")).json()["fixes"]
    assert [f["t"] for f in filtered] == t.tolist() and filtered[-1]["seq"] == 40


async def test_a_source_scale_per_batch_and_per_reading_tracks_as_at_nominal_current(make_client):
    """Readings from a source at 0.9 (one at 1.2) of its nominal current, stated so, give the fixes and the
    filtered track the nominal readings give, a rerun from the stored readings included."""
    client = await make_client()
    t, truth = flight(41)
    nominal = batch(t, truth)
    late = nominal["readings"].pop(20)
    late["t"] = t[10] + 0.05  # behind the filter once the rest is in: a rerun over stored readings
    scaled = {"readings": [{**r, "field": [0.9 * v for v in r["field"]]} for r in nominal["readings"]]}
    scaled |= {"noise": nominal["noise"], "source_scale": 0.9}
    scaled["readings"][5] |= {"field": [1.2 * v for v in nominal["readings"][5]["field"]], "source_scale": 1.2}
    weak_late = {**late, "field": [0.9 * v for v in late["field"]], "source_scale": 0.9}
    answers = {}
    for target, body, last in (("at-nominal", nominal, late), ("weak", scaled, weak_late)):
        first = await client.post(f"/v1/targets/{target}/fixes", json=body)
        again = await client.post(f"/v1/targets/{target}/fixes", json={"readings": [last], "noise": 0.05})
        assert first.status_code == again.status_code == 201, (first.text, again.text)
        track = (await client.get(f"/v1/targets/{target}/track", params={"kind": "filtered"})).json()["fixes"]
        answers[target] = first.json()["fixes"], track
    (raw, track), (raw_weak, track_weak) = answers["at-nominal"], answers["weak"]
    np.testing.assert_allclose([f["position"] for f in raw_weak], [f["position"] for f in raw], atol=1e-6)
    assert [f["t"] for f in track_weak] == [f["t"] for f in track] and len(track) == 41
    np.testing.assert_allclose([f["position"] for f in track_weak], [f["position"] for f in track], atol=1e-6)
    np.testing.assert_allclose([f["residual"] for f in track_weak], [f["residual"] for f in track], atol=1e-9)


@pytest.mark.parametrize(
    ("where", "scale", "says"),
    [
        ("reading", 0, "'readings[].source_scale' row 2 must be a number > 0"),
        ("reading", "x", "must hold numbers or null"),
        ("batch", -1, "'source_scale' must be a number > 0"),
        ("batch", [0.9], "for the batch"),
    ],
)
async def test_a_bad_source_scale_stores_nothing(make_client, where, scale, says):
    client = await make_client()
    t, truth = flight(5)
    body = batch(t, truth)
    if where == "reading":
        body["readings"][2]["source_scale"] = scale
    else:
        body["source_scale"] = scale
    r = await client.post("/v1/targets/auv-1/fixes", json=body)
    assert r.status_code == 422 and says in r.json()["detail"], r.text
    assert (await client.get("/v1/targets/auv-1")).status_code == 404
