"""Body-frame readings through the HTTP API: /v1/localize's attitude keys, ingest's per reading, v2's tensors."""

import numpy as np
import pytest

from efiln import physics
from efiln.attitude import Attitude, euler_quaternion

pytestmark = pytest.mark.anyio
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()
SITE = {"site_origin": "10,20,30", "site_heading_deg": 30.0}


def attitudes(n: int, seed: int = 0) -> np.ndarray:
    """[roll, pitch, yaw] degrees: roll and pitch within 15 degrees, any yaw."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), rng.uniform(-180, 180, n)])


def sensor_readings(points: np.ndarray, degrees: np.ndarray, heading_deg: float = 30.0, mount=(0, 0, 0)) -> np.ndarray:
    """The field at each point as the vehicle's sensor reads it: R^T E_layout, row by row (NaN rows: as is)."""
    e = physics.field(LAYOUT, points)
    stated = ~np.isnan(degrees).any(axis=1)
    r = Attitude.from_degrees(degrees[stated], 0.0, mount, heading_deg).rotation()
    out = e.copy()
    out[stated] = np.einsum("nji,nj->ni", r, e[stated])
    return out


@pytest.mark.parametrize("threads", [False, True])
async def test_exact_attitude_answers_the_truth_and_euler_and_quaternion_agree(make_client, threads):
    client = await make_client(**SITE, **({"inline_bytes": 0, "inline_rows": 0} if threads else {}))
    truth = DOMAIN.sample(60, np.random.default_rng(1))
    degrees = attitudes(60)
    fields = sensor_readings(truth, degrees).tolist()
    q = euler_quaternion(np.radians(degrees)).tolist()
    euler = await client.post("/v1/localize", json={"fields": fields, "attitude": degrees.tolist(), "attitude_std": 0})
    quaternion = await client.post("/v1/localize", json={"fields": fields, "attitude_q": q, "attitude_std": 0})
    assert euler.status_code == quaternion.status_code == 200, (euler.text, quaternion.text)
    np.testing.assert_allclose(euler.json()["positions"], truth, atol=1e-6, rtol=0)
    np.testing.assert_allclose(quaternion.json()["positions"], euler.json()["positions"], atol=1e-9, rtol=0)
    # the same readings without their attitude are the layout frame's: wrong
    plain = (await client.post("/v1/localize", json={"fields": fields})).json()
    assert np.abs(np.array(plain["positions"]) - truth).max() > 1.0


async def test_one_row_for_all_is_the_aligned_list_and_null_rows_are_layout_frame(make_client):
    client = await make_client(**SITE)
    truth = DOMAIN.sample(8, np.random.default_rng(2))
    one = [5.0, -8.0, 120.0]
    fields = sensor_readings(truth, np.tile(one, (8, 1))).tolist()
    base = {"fields": fields, "noise": 0.05}
    shared = await client.post("/v1/localize", json=base | {"attitude": one, "attitude_std": [0.5, 0.5, 2]})
    aligned = await client.post(
        "/v1/localize", json=base | {"attitude": [one] * 8, "attitude_std": [[0.5, 0.5, 2]] * 8}
    )
    assert shared.status_code == aligned.status_code == 200, (shared.text, aligned.text)
    assert shared.json() == aligned.json()
    # null rows: layout-frame readings, answered as without any attitude
    mixed_degrees = np.array([one if i % 2 else [np.nan] * 3 for i in range(8)])
    mixed = sensor_readings(truth, mixed_degrees).tolist()
    rows = [one if i % 2 else None for i in range(8)]
    r = await client.post("/v1/localize", json={"fields": mixed, "attitude": rows, "attitude_std": 0})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["positions"], truth, atol=1e-6, rtol=0)


async def test_a_noise_free_reading_with_an_attitude_error_is_answered(make_client):
    """The default attitude_std with the default noise (0): every row answered, the truth within its error bar
    (which is the attitude error's alone)."""
    client = await make_client(**SITE)
    truth = DOMAIN.sample(8, np.random.default_rng(2))
    one = [5.0, -8.0, 120.0]
    fields = sensor_readings(truth, np.tile(one, (8, 1))).tolist()
    r = await client.post("/v1/localize", json={"fields": fields, "attitude": one})
    assert r.status_code == 200, r.text
    std = np.array(r.json()["std"])
    assert (std > 0).all()
    assert (np.abs(np.array(r.json()["positions"]) - truth) <= 5 * std).all()


async def test_the_mount_and_the_default_std_are_settings(make_client):
    mount = (180.0, 0.0, 90.0)
    client = await make_client(**SITE, sensor_mount=",".join(map(str, mount)), attitude_std_deg="0")
    truth = DOMAIN.sample(10, np.random.default_rng(3))
    degrees = attitudes(10, seed=3)
    fields = sensor_readings(truth, degrees, mount=mount).tolist()
    r = await client.post("/v1/localize", json={"fields": fields, "attitude": degrees.tolist()})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["positions"], truth, atol=1e-6, rtol=0)


async def test_the_attitude_error_widens_the_error_bar(make_client):
    client = await make_client(**SITE)
    truth = DOMAIN.sample(20, np.random.default_rng(4))
    degrees = attitudes(20, seed=4)
    base = {"fields": sensor_readings(truth, degrees).tolist(), "attitude": degrees.tolist(), "noise": 0.05}
    exact = (await client.post("/v1/localize", json=base | {"attitude_std": 0})).json()
    rough = (await client.post("/v1/localize", json=base | {"attitude_std": [0.5, 0.5, 5]})).json()
    assert np.mean(rough["std"]) > np.mean(exact["std"])


BAD_LOCALIZE = [
    ({"attitude": [1, 2, 3], "attitude_q": [1, 0, 0, 0]}, "not both"),
    ({"attitude": [1, 2]}, "'attitude'"),
    ({"attitude": [[1, 2, 3]] * 3}, "list of 2"),
    ({"attitude": [[1, 2, 3], [1, 2]]}, "'attitude' row 1"),
    ({"attitude": [[1, 2, 3], "x"]}, "'attitude' row 1"),
    ({"attitude": [1, 2, 10**400]}, "float64"),
    ({"attitude": "north"}, "'attitude'"),
    ({"attitude_q": [0, 0, 0, 0]}, "zero quaternion"),
    ({"attitude_q": [[1, 0, 0, 0], [0, 0, 0, 0]]}, "'attitude_q' row 1"),
    ({"attitude_q": [1, 0, 0]}, "'attitude_q'"),
    ({"attitude": [1, 2, 3], "attitude_std": -1}, ">= 0"),
    ({"attitude": [1, 2, 3], "attitude_std": [0.5, -0.5, 2]}, ">= 0"),
    ({"attitude": [1, 2, 3], "attitude_std": [[0.5, 0.5, 2]] * 3}, "list of 2"),
    ({"attitude": [1, 2, 3], "attitude_std": [True, 1, 1]}, "'attitude_std'"),
    ({"attitude_std": 1}, "needs 'attitude'"),
]


@pytest.mark.parametrize(("extra", "message"), BAD_LOCALIZE)
async def test_bad_attitudes_are_refused_clearly(client, extra, message):
    fields = physics.field(LAYOUT, np.array([[60.0, 40.0, 80.0], [40.0, 30.0, 50.0]])).tolist()
    r = await client.post("/v1/localize", json={"fields": fields} | extra)
    assert r.status_code == 422 and message in r.json()["detail"], r.text


async def test_a_non_finite_attitude_is_refused(client):
    fields = physics.field(LAYOUT, np.array([[60.0, 40.0, 80.0]])).tolist()
    raw = b'{"fields": %s, "attitude": [1, 2, 1e999]}' % str(fields).encode()
    r = await client.post("/v1/localize", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["detail"], r.text


def ingest_batch(t, truth, degrees, noise=0.0, **extra):
    fields = sensor_readings(truth, degrees)
    readings = []
    for ti, f, a in zip(t, fields.tolist(), degrees.tolist(), strict=True):
        reading = {"t": float(ti), "field": f}
        if not np.isnan(a).any():
            reading |= {"attitude": a, "attitude_std": 0}
        readings.append(reading)
    return {"readings": readings, "noise": noise, **extra}


@pytest.mark.parametrize("threads", [False, True])
async def test_ingest_with_attitude_per_reading_stores_the_truth(make_client, threads):
    """On the event loop, and in worker threads (a body over ingest_inline_bytes) alike."""
    client = await make_client(**SITE, **({"ingest_inline_bytes": 0, "inline_bytes": 0} if threads else {}))
    truth = DOMAIN.sample(12, np.random.default_rng(5))
    degrees = attitudes(12, seed=5)
    degrees[::4] = np.nan  # some layout-frame readings among them
    t = 1_765_600_000.0 + np.arange(12.0)
    r = await client.post("/v1/targets/auv-att/fixes", json=ingest_batch(t, truth, degrees))
    assert r.status_code == 201, r.text
    stored = r.json()["fixes"]
    np.testing.assert_allclose([f["position"] for f in stored], truth, atol=1e-6, rtol=0)
    assert max(f["residual"] for f in stored) < 1e-9
    # an out-of-order reading reruns the filter over the stored readings: their residuals are the
    # layout-frame readings' (stored turned), so near zero at the filtered positions near the truth
    late = ingest_batch(t[5:6] - 0.5, truth[5:6], degrees[5:6])
    r = await client.post("/v1/targets/auv-att/fixes", json=late)
    assert r.status_code == 201, r.text
    refiltered = r.json()["filtered"]
    assert len(refiltered) == 8
    assert all(np.isfinite(f["residual"]) for f in refiltered)


async def test_ingest_quaternion_per_reading_answers_as_euler(make_client):
    client = await make_client(**SITE)
    truth = DOMAIN.sample(4, np.random.default_rng(6))
    degrees = attitudes(4, seed=6)
    t = 1_765_600_000.0 + np.arange(4.0)
    euler = ingest_batch(t, truth, degrees)
    quaternion = ingest_batch(t, truth, degrees)
    for reading, q in zip(quaternion["readings"], euler_quaternion(np.radians(degrees)).tolist(), strict=True):
        del reading["attitude"]
        reading["attitude_q"] = q
    a = (await client.post("/v1/targets/euler/fixes", json=euler)).json()["fixes"]
    b = (await client.post("/v1/targets/quaternion/fixes", json=quaternion)).json()["fixes"]
    np.testing.assert_allclose([f["position"] for f in a], [f["position"] for f in b], atol=1e-9, rtol=0)


BAD_READINGS = [
    ({"attitude": [1, 2, 3], "attitude_q": [1, 0, 0, 0]}, "not both"),
    ({"attitude": [1, 2, 3], "frame": "layout"}, "body-frame"),
    ({"attitude": [1, 2]}, "'attitude'"),
    ({"attitude_q": [0, 0, 0, 0]}, "zero quaternion"),
    ({"attitude": [1, 2, 3], "attitude_std": -1}, ">= 0"),
    ({"attitude_std": 1}, "needs an attitude"),
    ({"frame": "ned"}, "'frame'"),
]


@pytest.mark.parametrize(("extra", "message"), BAD_READINGS)
async def test_bad_reading_attitudes_are_refused_naming_the_item_and_nothing_is_stored(client, extra, message):
    fields = physics.field(LAYOUT, np.array([[60.0, 40.0, 80.0], [40.0, 30.0, 50.0]])).tolist()
    readings = [{"t": 1.0, "field": fields[0]}, {"t": 2.0, "field": fields[1]} | extra]
    r = await client.post("/v1/targets/bad-att/fixes", json={"readings": readings})
    assert r.status_code == 422 and message in r.json()["detail"] and "item 1" in r.json()["detail"], r.text
    assert (await client.get("/v1/targets/bad-att/latest")).status_code == 404


def v2_tensor(name, rows, width=None):
    array = np.asarray(rows, dtype=np.float64)
    shape = [len(array)] if width is None else [len(array), width]
    data = [None if np.isnan(v) else v for v in array.reshape(-1).tolist()]
    return {"name": name, "datatype": "FP64", "shape": shape, "data": data}


async def test_v2_takes_the_attitude_as_an_input(make_client):
    client = await make_client(**SITE)
    truth = DOMAIN.sample(10, np.random.default_rng(7))
    degrees = attitudes(10, seed=7)
    degrees[3] = np.nan  # a layout-frame row
    fields = v2_tensor("fields", sensor_readings(truth, degrees), 3)
    std = v2_tensor("ATTITUDE_STD", [[0.0, 0.0, 0.0]], 3)
    euler = await client.post(
        "/v2/models/efiln/infer", json={"inputs": [fields, v2_tensor("ATTITUDE", degrees, 3), std]}
    )
    assert euler.status_code == 200, euler.text
    positions = np.array(next(o for o in euler.json()["outputs"] if o["name"] == "positions")["data"]).reshape(-1, 3)
    np.testing.assert_allclose(positions, truth, atol=1e-6, rtol=0)
    q = euler_quaternion(np.radians(np.nan_to_num(degrees)))
    q[3] = np.nan
    quaternion = await client.post(
        "/v2/models/efiln/infer", json={"inputs": [fields, v2_tensor("ATTITUDE_Q", q, 4), std]}
    )
    assert quaternion.status_code == 200, quaternion.text
    again = np.array(next(o for o in quaternion.json()["outputs"] if o["name"] == "positions")["data"]).reshape(-1, 3)
    np.testing.assert_allclose(again, positions, atol=1e-9, rtol=0)
    metadata = (await client.get("/v2/models/efiln")).json()
    assert {"ATTITUDE", "ATTITUDE_Q", "ATTITUDE_STD"} <= {t["name"] for t in metadata["inputs"]}


@pytest.mark.parametrize(
    ("inputs", "message"),
    [
        ([v2_tensor("ATTITUDE", [[1, 2, 3]], 3), v2_tensor("ATTITUDE_Q", [[1, 0, 0, 0]], 4)], "not both"),
        ([v2_tensor("ATTITUDE", [[1, 2, 3]] * 2, 3)], "rows"),
        ([v2_tensor("ATTITUDE_Q", [[0, 0, 0, 0]], 4)], "zero quaternion"),
        ([v2_tensor("ATTITUDE", [[1, 2, 3]], 3), v2_tensor("ATTITUDE_STD", [[1, -1, 1]], 3)], ">= 0"),
        ([v2_tensor("ATTITUDE_STD", [[1, 1, 1]], 3)], "needs"),
        ([{"name": "ATTITUDE", "datatype": "FP64", "shape": [1, 4], "data": [1, 2, 3, 4]}], "shape"),
    ],
)
async def test_v2_bad_attitude_inputs_are_400(client, inputs, message):
    fields = v2_tensor("fields", physics.field(LAYOUT, np.array([[60.0, 40.0, 80.0]])), 3)
    r = await client.post("/v2/models/efiln/infer", json={"inputs": [fields, *inputs]})
    assert r.status_code == 400 and message in r.json()["error"], r.text


async def test_body_frame_readings_take_the_targets_aiding_and_none_in_reach_is_refused(make_client):
    """A hovering vehicle: its aiding posted, its readings only t, field and "frame": "body"."""
    client = await make_client(**SITE)
    truth = DOMAIN.sample(1, np.random.default_rng(8))
    one = np.array([[4.0, -6.0, 75.0]])
    t0 = 1_765_600_000.0
    samples = [{"t": t0 + dt, "attitude": one[0].tolist(), "attitude_std": 0, "z": float(truth[0, 2])} for dt in (0, 1)]
    r = await client.post("/v1/targets/hover/aiding", json={"samples": samples})
    assert r.status_code == 201, r.text
    field = sensor_readings(truth, one)[0].tolist()
    readings = [{"t": t0 + dt, "field": field, "frame": "body"} for dt in (0.25, 0.5, 1.4)]
    r = await client.post("/v1/targets/hover/fixes", json={"readings": readings, "noise": 0})
    assert r.status_code == 201, r.text
    np.testing.assert_allclose([f["position"] for f in r.json()["fixes"]], np.repeat(truth, 3, axis=0), atol=1e-6)
    # beyond the aiding's reach (0.5 s past the newest sample by default): refused, nothing stored
    late = [{"t": t0 + 1.45, "field": field, "frame": "body"}, {"t": t0 + 2.0, "field": field, "frame": "body"}]
    r = await client.post("/v1/targets/hover/fixes", json={"readings": late, "noise": 0})
    assert r.status_code == 422 and "'readings' item 1" in r.json()["detail"], r.text
    track = (await client.get("/v1/targets/hover/track")).json()
    assert max(f["t"] for f in track["fixes"]) == t0 + 1.4
    # a target with no aiding at all
    r = await client.post("/v1/targets/unaided/fixes", json={"readings": readings[:1]})
    assert r.status_code == 422 and "'readings' item 0" in r.json()["detail"], r.text
    assert (await client.get("/v1/targets/unaided/latest")).status_code == 404


async def test_noisy_body_frame_readings_are_filtered_on_their_fixes(make_client):
    """5 % noise and an attitude error: the raw fixes carry the attitude error in their covariance, and the
    filter (which takes a body-frame fix, not its reading) answers finite fixes near the truth."""
    client = await make_client(**SITE)
    rng = np.random.default_rng(9)
    t = 1_765_600_000.0 + np.arange(20) * 0.1
    truth = np.tile([[60.0, 40.0, 70.0]], (20, 1))
    degrees = attitudes(20, seed=9)
    fields = physics.add_noise(sensor_readings(truth, degrees), 0.05, rng)
    readings = [
        {"t": float(ti), "field": f, "attitude": a, "attitude_std": [0.5, 0.5, 3]}
        for ti, f, a in zip(t, fields.tolist(), degrees.tolist(), strict=True)
    ]
    r = await client.post("/v1/targets/noisy/fixes", json={"readings": readings, "noise": 0.05})
    assert r.status_code == 201, r.text
    raw, filtered = r.json()["fixes"], r.json()["filtered"]
    for fix in raw:
        cov = np.array(fix["cov"])
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), fix["std"], rtol=1e-9)
        assert np.linalg.eigvalsh(cov).min() > 0
    last = np.array(filtered[-1]["position"])
    assert np.isfinite(last).all() and np.abs(last - truth[0]).max() < 3 * max(filtered[-1]["std"]) + 1.0


async def test_v2_binary_attitude_with_nan_rows(make_client):
    """The binary tensor extension: ATTITUDE as FP32 little-endian bytes, NaN rows layout-frame readings."""
    import orjson

    client = await make_client(**SITE)
    truth = DOMAIN.sample(6, np.random.default_rng(10))
    degrees = attitudes(6, seed=10).astype(np.float32).astype(np.float64)  # exactly what FP32 carries
    degrees[[1, 4]] = np.nan
    fields = sensor_readings(truth, degrees)
    tensors = [("fields", "FP64", fields, [6, 3]), ("ATTITUDE", "FP32", degrees.astype("<f4"), [6, 3])]
    tail = b"".join(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes() for _, _, a, _ in tensors)
    inputs = [
        {"name": n, "datatype": d, "shape": s, "parameters": {"binary_data_size": a.nbytes}} for n, d, a, s in tensors
    ]
    header = orjson.dumps(
        {"inputs": inputs + [v2_tensor("ATTITUDE_STD", [[0.0, 0.0, 0.0]], 3)], "outputs": [{"name": "positions"}]}
    )
    r = await client.post(
        "/v2/models/efiln/infer",
        content=header + tail,
        headers={"Inference-Header-Content-Length": str(len(header)), "content-type": "application/octet-stream"},
    )
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.reshape(r.json()["outputs"][0]["data"], (-1, 3)), truth, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("setting", "value", "message"),
    [
        ("sensor_mount", "1,2", "sensor_mount"),
        ("sensor_mount", "0,0,north", "sensor_mount"),
        ("sensor_mount", "5", "sensor_mount"),  # a mount is three angles, not one for all
        ("attitude_std_deg", "0.5,-1,2", ">= 0"),
        ("attitude_std_deg", "nan", "attitude_std_deg"),
        ("aiding_max_gap_s", "-1", "aiding_max_gap_s"),
    ],
)
def test_a_bad_attitude_setting_stops_the_start_with_the_reason(monkeypatch, setting, value, message):
    from pydantic import ValidationError

    from efiln.service.settings import Settings

    monkeypatch.setenv(f"EFILN_{setting.upper()}", value)
    with pytest.raises(ValidationError, match=message):
        Settings()


def test_the_attitude_settings_parsed():
    from efiln.service.settings import Settings

    settings = Settings(sensor_mount="180, 0, 90", attitude_std_deg="1.5")
    assert settings.mount_deg == (180.0, 0.0, 90.0) and settings.attitude_std == (1.5, 1.5, 1.5)
    defaults = Settings()
    assert defaults.mount_deg == (0.0, 0.0, 0.0) and defaults.attitude_std == (0.5, 0.5, 2.0)
    assert defaults.aiding_max_gap_s == 0.5
    # the helper the routes share: degrees or quaternions, NaN rows layout-frame, the site's heading
    sited = Settings(**SITE)
    degrees = np.array([[5.0, -8.0, 120.0], [np.nan] * 3])
    q = euler_quaternion(np.radians(np.nan_to_num(degrees)))
    q[1] = np.nan
    euler, quaternion = sited.attitude_for("efiln", degrees), sited.attitude_for("efiln", quaternions=q)
    assert euler.heading_deg == quaternion.heading_deg == 30.0 and euler.stated.tolist() == [True, False]
    np.testing.assert_allclose(quaternion.rotation()[0], euler.rotation()[0], atol=1e-12)
    np.testing.assert_allclose(np.degrees(euler.std), [[0.5, 0.5, 2.0]] * 2)
