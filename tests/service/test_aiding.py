"""A target's aiding stream on SQLite and PostgreSQL: samples posted are stored whole or not at all, read
back as stored, shared by every replica of one store, pruned behind the newest only past the reorder window
and the aiding reach, and looked up at a reading's t (attitude by slerp, depth linearly, each series on its
own, the nearest held up to aiding_max_gap_s past either end, NaN beyond)."""

import asyncio

import numpy as np
import pytest

from efiln.attitude import euler_quaternion
from efiln.service import aiding
from efiln.service.settings import Settings
from efiln.service.store import Store, StoreUnavailable

pytestmark = pytest.mark.anyio
SITE = "10,20,30"  # the origin 30 m below the surface: a depth d is z = 30 - d


def path(target: str = "auv-1") -> str:
    return f"/v1/targets/{target}/aiding"


async def stored(client, target: str = "auv-1", **params) -> list[dict]:
    r = await client.get(path(target), params=params)
    assert r.status_code == 200, r.text
    assert r.json()["target_id"] == target
    return r.json()["samples"]


def looked_up(store_url: str, t, target: str = "auv-1", **settings) -> aiding.Aided:
    """The aiding at times t as another process on the store finds it."""
    store = Store(store_url)
    try:
        return aiding.lookup_sync(store, target, np.asarray(t, dtype=np.float64), Settings(**settings))
    finally:
        store.dispose()


async def test_samples_are_stored_as_posted_and_a_later_one_replaces_its_t(make_client, store_url):
    client = await make_client(database_url=store_url, site_origin=SITE)
    samples = [
        {"t": 2.0, "attitude_q": [2.0, 0.0, 0.0, 0.0], "attitude_std": [0.1, 0.2, 3.0], "z": -5.0, "z_std": 0.2},
        {"t": 1.0, "attitude": [5.0, -10.0, 120.0], "attitude_std": 1.5},
        {"t": 3.0, "depth": 42.0, "depth_std": 0.3},
        {"t": 4.0, "attitude": [0.0, 0.0, 10.0]},
    ]
    r = await client.post(path(), json={"samples": samples})
    assert r.status_code == 201 and r.json() == {"target_id": "auv-1", "stored": 4}
    found = await stored(client)
    assert [s["t"] for s in found] == [1.0, 2.0, 3.0, 4.0]  # time order
    euler, quaternion, depth, plain = found
    np.testing.assert_allclose(euler["attitude"], [5.0, -10.0, 120.0], atol=1e-9)
    np.testing.assert_allclose(euler["attitude_q"], euler_quaternion(np.radians([[5.0, -10.0, 120.0]]))[0], atol=1e-12)
    assert euler["attitude_std"] == [1.5] * 3 and euler["z"] is None and euler["z_std"] is None
    assert quaternion["attitude_q"] == [1.0, 0.0, 0.0, 0.0]  # normalized
    assert quaternion["attitude_std"] == [0.1, 0.2, 3.0] and (quaternion["z"], quaternion["z_std"]) == (-5.0, 0.2)
    assert depth["attitude_q"] is None and depth["attitude"] is None and depth["attitude_std"] is None
    assert (depth["z"], depth["z_std"]) == (30.0 - 42.0, 0.3)  # a depth is stored as the site's local z
    assert plain["attitude_std"] is None and plain["z_std"] is None  # unstated: the default where it is used
    assert [s["t"] for s in await stored(client, **{"from": 1.5, "to": 3.0})] == [2.0, 3.0]
    assert [s["t"] for s in await stored(client, limit=2)] == [1.0, 2.0]
    assert await stored(client, "another") == []

    again = [{"t": 2.0, "z": -7.0}, {"t": 1.0, "attitude": [0, 0, 1]}, {"t": 1.0, "attitude": [0, 0, 2]}]
    r = await client.post(path(), json={"samples": again})
    assert r.status_code == 201 and r.json()["stored"] == 2  # one a t: the body's later sample of 1.0
    found = await stored(client)
    assert found[1] == {"t": 2.0, "attitude_q": None, "attitude": None, "attitude_std": None, "z": -7.0, "z_std": None}
    np.testing.assert_allclose(found[0]["attitude"], [0.0, 0.0, 2.0], atol=1e-9)
    assert found[0]["attitude_std"] is None  # replaced whole


async def test_the_lookup_slerps_the_attitude_and_interpolates_the_depth(make_client, store_url):
    client = await make_client(database_url=store_url)
    samples = [
        {"t": 10.0, "attitude": [0.0, 0.0, 350.0], "attitude_std": [1.0, 1.0, 2.0], "z": -4.0},
        {"t": 11.0, "attitude": [0.0, 0.0, 30.0], "attitude_std": [3.0, 3.0, 4.0]},  # breaks no depth series
        {"t": 12.0, "attitude_q": euler_quaternion(np.radians([[0.0, 0.0, 50.0]]))[0].tolist(), "z": -8.0, "z_std": 1},
    ]
    assert (await client.post(path(), json={"samples": samples})).status_code == 201
    t = [9.4, 9.6, 10.0, 10.5, 11.0, 11.5, 12.0, 12.3, 12.5, 12.6]
    got = looked_up(store_url, t)
    yaw = got.attitude_deg[:, 2]
    reached = [False, True, True, True, True, True, True, True, True, False]
    np.testing.assert_array_equal(got.has_attitude, reached)
    # 11 s is a second from either depth sample: out of reach inside the series too
    np.testing.assert_array_equal(got.has_z, np.array(reached) & (np.array(t) != 11.0))
    assert np.isnan(got.attitude_deg[~got.has_attitude]).all() and np.isnan(got.z[~got.has_z]).all()
    assert np.isnan(got.attitude_std_deg[~got.has_attitude]).all() and np.isnan(got.z_std[~got.has_z]).all()
    # the short way round north: 350 -> 30 has its midpoint at 10; each std linearly
    np.testing.assert_allclose(yaw[got.has_attitude], [-10.0, -10.0, 10.0, 30.0, 40.0, 50.0, 50.0, 50.0], atol=1e-9)
    np.testing.assert_allclose(got.attitude_deg[got.has_attitude, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(got.attitude_std_deg[3], [2.0, 2.0, 3.0])
    np.testing.assert_allclose(got.attitude_std_deg[6:9], [[0.5, 0.5, 2.0]] * 3)  # unstated: the setting's default
    np.testing.assert_allclose(np.linalg.norm(got.attitude_q[got.has_attitude], axis=1), 1.0)
    # depth linearly from 10 s to 12 s (the attitude-only sample between takes no part), held past the ends
    np.testing.assert_allclose(got.z[got.has_z], [-4.0, -4.0, -5.0, -7.0, -8.0, -8.0, -8.0])
    np.testing.assert_allclose(got.z_std[got.has_z], [0.05, 0.05, 0.2875, 0.7625, 1.0, 1.0, 1.0])

    wider = looked_up(store_url, [12.6, 9.0], aiding_max_gap_s=1.0, attitude_std_deg="0.1")
    np.testing.assert_allclose(wider.attitude_deg[:, 2], [50.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(wider.attitude_std_deg[0], [0.1] * 3)
    none = looked_up(store_url, [10.0, 11.0], target="nobody")
    assert not none.has_attitude.any() and not none.has_z.any() and none.attitude_deg.shape == (2, 3)
    assert looked_up(store_url, []).z.shape == (0,)


async def test_the_euler_and_quaternion_forms_look_up_alike(make_client, store_url):
    client = await make_client(database_url=store_url)
    rng = np.random.default_rng(3)
    angles = np.column_stack([rng.uniform(-15, 15, 20), rng.uniform(-15, 15, 20), rng.uniform(-180, 180, 20)])
    t = np.arange(20) * 0.1
    euler = [{"t": float(s), "attitude": a.tolist()} for s, a in zip(t, angles, strict=True)]
    q = euler_quaternion(np.radians(angles)) * np.where(rng.random(20) < 0.5, -1.0, 1.0)[:, None] * 3.0
    quaternion = [{"t": float(s), "attitude_q": a.tolist()} for s, a in zip(t, q, strict=True)]
    assert (await client.post(path("e"), json={"samples": euler})).status_code == 201
    assert (await client.post(path("q"), json={"samples": quaternion})).status_code == 201
    at = np.linspace(-0.2, 2.1, 47)
    a, b = looked_up(store_url, at, "e"), looked_up(store_url, at, "q")
    np.testing.assert_array_equal(a.has_attitude, b.has_attitude)
    np.testing.assert_allclose(a.attitude_deg[a.has_attitude], b.attitude_deg[b.has_attitude], atol=1e-9)
    np.testing.assert_allclose(a.attitude_deg[[4, 8]], angles[[0, 2]], atol=1e-9)  # at a sample: that sample


BAD_SAMPLES = [
    ({"t": 1.0}, "neither an attitude"),
    ({"attitude": [0, 0, 0]}, "needs 't'"),
    ({"t": "1", "z": 1.0}, "'t' must be a number"),
    ({"t": True, "z": 1.0}, "'t' must be a number"),
    ({"t": 1.0, "attitude": [0, 0, 1], "attitude_q": [1, 0, 0, 0]}, "not both"),
    ({"t": 1.0, "attitude": [0, 0], "z": 1}, "list of 3 numbers"),
    ({"t": 1.0, "attitude": [0, 0, None]}, "must be a number"),
    ({"t": 1.0, "attitude_q": [0, 0, 0, -0.0]}, "zero"),
    ({"t": 1.0, "attitude_q": [1, 0, 0]}, "list of 4 numbers"),
    ({"t": 1.0, "attitude": [0, 0, 1], "attitude_std": -1}, ">= 0"),
    ({"t": 1.0, "attitude": [0, 0, 1], "attitude_std": [1, 1]}, "list of 3 numbers"),
    ({"t": 1.0, "z": 1.0, "attitude_std": 1}, "needs 'attitude'"),
    ({"t": 1.0, "z": 1.0, "depth": 2.0}, "not both"),
    ({"t": 1.0, "z": 1.0, "z_std": 0}, "> 0"),
    ({"t": 1.0, "z": 1.0, "depth_std": 0.1}, "goes with 'depth'"),
    ({"t": 1.0, "attitude": [0, 0, 1], "z_std": 0.1}, "'z_std' needs 'z'"),
    ({"t": 1.0, "depth": 3.0}, "needs a site"),
    ({"t": 1.0, "z": 1.0, "speed": 3.0}, "unknown fields"),
    ([1.0, 2.0], "must be an object"),
]


@pytest.mark.parametrize("bad, why", BAD_SAMPLES)
async def test_a_bad_sample_is_refused_by_name_and_nothing_of_its_batch_stored(make_client, store_url, bad, why):
    client = await make_client(database_url=store_url)
    assert (await client.post(path(), json={"samples": [{"t": 0.0, "z": -1.0}]})).status_code == 201
    before = await stored(client)
    r = await client.post(path(), json={"samples": [{"t": 0.5, "attitude": [0, 0, 1]}, bad]})
    assert r.status_code == 422 and r.json()["detail"].startswith("'samples' item 1: ") and why in r.json()["detail"]
    assert await stored(client) == before


async def test_a_bad_body_is_refused_and_a_large_one_is_stored_as_a_small_one(make_client, tmp_path):
    client = await make_client(max_rows=3)
    for body, status in [
        ({}, 422),
        ({"samples": []}, 422),
        ({"samples": {"t": 1}}, 422),
        ({"samples": [{"t": 1, "z": 1}], "extra": 1}, 422),
        ({"samples": [{"t": 1, "z": 1}], "model": "efiln"}, 422),
        ({"samples": [{"t": float(i), "z": 1.0} for i in range(4)]}, 413),
    ]:
        r = await client.post(path(), json=body)
        assert r.status_code == status and "detail" in r.json(), body
    assert (await client.post(path("bad id!"), json={"samples": [{"t": 1, "z": 1}]})).status_code == 422
    assert (await client.post(path(), content=b"{nope")).status_code == 400
    assert await stored(client) == []

    samples = {"samples": [{"t": 1.0, "attitude": [1, 2, 3], "z": -2.0}, {"t": 2.0, "z": -3.0, "z_std": 0.5}]}
    large = await make_client(ingest_inline_bytes=0, database_url=f"sqlite:///{tmp_path}/large.sqlite3")
    assert (await client.post(path(), json=samples)).json() == (await large.post(path(), json=samples)).json()
    assert await stored(client) == await stored(large)


async def test_posting_aiding_needs_the_write_key_and_reading_it_the_read_key(make_client, store_url):
    client = await make_client(database_url=store_url, api_keys="k1,k2")
    good = {"samples": [{"t": 1.0, "z": -1.0}]}
    r = await client.post(path(), json=good)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert (await client.post(path(), json=good, headers={"X-API-Key": "nope"})).status_code == 401
    assert (await client.post(path("bad id!"), json=good)).status_code == 401  # the key before anything else
    assert await stored(client) == []  # reads are open unless protect_reads
    assert (await client.post(path(), json=good, headers={"Authorization": "Bearer k2"})).status_code == 201
    assert len(await stored(client)) == 1
    guarded = await make_client(database_url=store_url, api_keys="k1", protect_reads=True)
    assert (await guarded.get(path())).status_code == 401
    assert len((await guarded.get(path(), headers={"X-API-Key": "k1"})).json()["samples"]) == 1


async def test_replicas_of_one_postgresql_share_the_samples(make_client, store_url):
    if not store_url.startswith("postgresql"):
        pytest.skip("replicas share a PostgreSQL store")
    one, two = await make_client(database_url=store_url), await make_client(database_url=store_url)
    assert (await one.post(path(), json={"samples": [{"t": 1.0, "attitude": [0, 0, 10]}]})).status_code == 201
    assert (await two.post(path(), json={"samples": [{"t": 2.0, "attitude": [0, 0, 30]}]})).status_code == 201
    assert await stored(one) == await stored(two) and len(await stored(one)) == 2
    np.testing.assert_allclose(looked_up(store_url, [1.5]).attitude_deg[0], [0, 0, 20], atol=1e-9)


async def test_concurrent_posts_are_all_stored(make_client, store_url):
    client = await make_client(database_url=store_url)

    async def post(i: int):
        samples = [{"t": i + k / 10, "attitude": [0.0, 0.0, float(i)]} for k in range(5)]
        return await client.post(path(), json={"samples": samples})

    answers = await asyncio.gather(*(post(i) for i in range(12)))
    assert [r.status_code for r in answers] == [201] * 12
    assert len(await stored(client)) == 60


async def test_a_target_keeps_the_reorder_window_and_the_reach_behind_its_newest(make_client, store_url):
    client = await make_client(database_url=store_url, track={"reorder_s": 2.0}, aiding_max_gap_s=0.5)
    r = await client.post(path(), json={"samples": [{"t": i * 0.5, "z": -float(i)} for i in range(21)]})
    assert r.status_code == 201 and r.json()["stored"] == 21
    assert [s["t"] for s in await stored(client)] == [7.5, 8.0, 8.5, 9.0, 9.5, 10.0]  # 10 less 2.5 s on
    assert (await client.post(path(), json={"samples": [{"t": 1.0, "z": 0.0}]})).status_code == 201
    assert [s["t"] for s in await stored(client)][0] == 7.5  # older than the window: pruned at once
    assert (await client.post(path("other"), json={"samples": [{"t": 0.0, "z": 0.0}]})).status_code == 201
    assert len(await stored(client)) == 6  # another target's samples prune none of this one's
    assert (await client.post(path(), json={"samples": [{"t": 11.0, "z": 0.0}]})).status_code == 201
    assert [s["t"] for s in await stored(client)] == [8.5, 9.0, 9.5, 10.0, 11.0]
    assert len(await stored(client, "other")) == 1


async def test_a_store_out_of_reach_is_a_503_and_the_lookup_says_so(make_client):
    down = "postgresql+psycopg://postgres@127.0.0.1:1/test"
    client = await make_client(database_url=down)
    r = await client.post(path(), json={"samples": [{"t": 1.0, "z": -1.0}]})
    assert r.status_code == 503 and r.headers["retry-after"] == "5" and "unavailable" in r.json()["detail"]
    r = await client.get(path())
    assert r.status_code == 503 and r.headers["retry-after"] == "5"
    with pytest.raises(StoreUnavailable):
        await aiding.lookup(Store(down), "auv-1", np.array([1.0]), Settings())
