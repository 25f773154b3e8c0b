import numpy as np
import orjson
import pytest

from efiln import physics
from efiln.service.batcher import Batcher
from efiln.service.settings import Settings
from efiln.solver import Localizer

pytestmark = pytest.mark.anyio
LAYOUT, DOMAIN = physics.paper_layout(), physics.Domain()
INLINE_ROWS = Settings.model_fields["inline_rows"].default
INLINE_BYTES = Settings.model_fields["inline_bytes"].default


def readings(points):
    return physics.field(LAYOUT, np.asarray(points, dtype=float)).tolist()


async def test_localize_refined_recovers_points(client):
    truth = DOMAIN.sample(50, np.random.default_rng(0))
    r = await client.post("/v1/localize", json={"fields": readings(truth)})
    assert r.status_code == 200
    body = r.json()
    assert body["model"] == {"name": "efiln", "version": "2"}  # the newest is the default
    np.testing.assert_allclose(body["positions"], truth, atol=1e-6)
    assert len(body["residual"]) == len(body["std"]) == len(body["in_domain"]) == len(body["flags"]) == 50
    assert all(body["in_domain"]) and max(body["residual"]) < 1e-9


async def test_refine_false_is_the_network_answer(client):
    truth = DOMAIN.sample(20, np.random.default_rng(1))
    raw = (await client.post("/v1/localize", json={"fields": readings(truth), "refine": False})).json()
    refined = (await client.post("/v1/localize", json={"fields": readings(truth)})).json()
    raw_err = np.abs(np.array(raw["positions"]) - truth).mean()
    refined_err = np.abs(np.array(refined["positions"]) - truth).mean()
    assert refined_err < 1e-6 < raw_err  # the tiny test network is far from exact


async def test_noise_gives_std_and_flags_midplane(client):
    fields = readings([[60.0, 40.0, 80.0], [40.0, 30.0, 50.0]])
    body = (await client.post("/v1/localize", json={"fields": fields, "noise": 0.05})).json()
    assert 0 < max(body["std"][0]) < 10
    assert "azimuth-unobservable" in body["flags"][1]


async def test_model_selection_by_version(client):
    fields = readings([[60.0, 40.0, 80.0]])
    for selector, version in (("efiln@1", "1"), ("efiln@2", "2"), ("efiln", "2")):
        body = (await client.post("/v1/localize", json={"fields": fields, "model": selector})).json()
        assert body["model"] == {"name": "efiln", "version": version}


async def test_large_batch_runs_off_the_event_loop_and_keeps_order(client):
    truth = DOMAIN.sample(2000, np.random.default_rng(2))
    r = await client.post("/v1/localize", content=orjson.dumps({"fields": readings(truth)}))
    np.testing.assert_allclose(r.json()["positions"], truth, atol=1e-6)


@pytest.mark.parametrize(
    "payload, status, words",
    [
        (b"{not json", 400, "not valid JSON"),
        (b"[1, 2, 3]", 422, "JSON object"),
        (b'{"fields": []}', 422, "non-empty"),
        (b'{"fields": [[1, 2]]}', 422, "3 numbers"),
        (b'{"fields": [[1, 2, 3, 4]]}', 422, "3 numbers"),
        (b'{"fields": [[1, "2", 3]]}', 422, "non-numeric"),
        (b'{"fields": [[1, true, 3]]}', 422, "non-numeric"),
        (b'{"fields": [[1, null, 3]]}', 422, "non-numeric"),
        (b'{"fields": [5]}', 422, "list of 3 numbers"),
        (b'{"fields": [[1e400, 1, 1]]}', 422, "not finite"),
        (b'{"fields": [[1, 2, 3], [0, 0, 0]]}', 422, "row 1 is a zero field"),
        (b'{"fields": [[1e-300, 0, 0]]}', 422, "row 0 is a zero field"),
        (b'{"fields": [[1e300, 1e300, 1e300]]}', 422, "too large"),
        (b'{"fields": [[1, 2, 3]], "refine": "yes"}', 422, "refine"),
        (b'{"fields": [[1, 2, 3]], "noise": -1}', 422, "noise"),
        (b'{"fields": [[1, 2, 3]], "noise": "high"}', 422, "noise"),
        (b'{"fields": [[1, 2, 3]], "model": 3}', 422, "model"),
        (b'{"feilds": [[1, 2, 3]]}', 422, "unknown fields"),
        (b'{"fields": [[1, 2, 3]], "model": "nope"}', 404, "no model named"),
        (b'{"fields": [[1, 2, 3]], "model": "efiln@9"}', 404, "no version"),
        (b'{"fields": [[1, 2, 3]], "model": "efiln@x"}', 404, "no version"),
    ],
)
@pytest.mark.parametrize("path", ["batched", "worker thread"])
async def test_error_rules(client, payload, status, words, path):
    if path == "worker thread":  # trailing whitespace (valid JSON) takes the body past the inline size
        payload += b" " * (INLINE_BYTES + 1)
    r = await client.post("/v1/localize", content=payload, headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    assert words in r.json()["detail"]


async def test_too_many_rows_and_too_big_a_body_are_413(make_client):
    small = await make_client(max_rows=10, max_body_bytes=2000)
    r = await small.post("/v1/localize", json={"fields": [[1.0, 2.0, 3.0]] * 11})
    assert r.status_code == 413 and "over the limit of 10" in r.json()["detail"]
    r = await small.post("/v1/localize", content=b'{"fields": [' + b"[1.5, 2.5, 3.5]," * 200 + b"[1,2,3]]}")
    assert r.status_code == 413 and "bytes" in r.json()["detail"]


async def test_forward_matches_an_independent_coulomb_computation(client):
    rng = np.random.default_rng(4)
    points = rng.uniform(-50, 200, (200, 3))
    body = (await client.post("/v1/forward", json={"positions": points.tolist()})).json()
    k = 1 / (4 * np.pi * 8.854e-12)
    expected = np.zeros_like(points)
    for q, z in ((1.0, 100.0), (-1.0, 0.0)):  # the paper's charges, by hand
        d = points - np.array([0.0, 0.0, z])
        expected += k * q * d / np.linalg.norm(d, axis=1, keepdims=True) ** 3
    np.testing.assert_allclose(body["fields"], expected, rtol=1e-9)


async def test_forward_refuses_a_position_on_an_electrode(client):
    r = await client.post("/v1/forward", json={"positions": [[1, 2, 3], [0, 0, 100]]})
    assert r.status_code == 422 and "row 1" in r.json()["detail"]


async def test_concurrent_small_requests_each_get_their_own_answer(client):
    import anyio

    truth = DOMAIN.sample(24, np.random.default_rng(6))
    answers = {}

    async def one(i, noise):
        body = {"fields": readings(truth[i : i + 1])}
        if noise:
            body["noise"] = noise
        answers[i] = (await client.post("/v1/localize", json=body)).json()

    async with anyio.create_task_group() as tg:
        for i in range(len(truth)):
            tg.start_soon(one, i, 0.05 if i % 3 == 0 else None)
    for i, body in answers.items():
        assert len(body["positions"]) == 1
        if i % 3:
            np.testing.assert_allclose(body["positions"][0], truth[i], atol=1e-6)
            assert max(body["std"][0]) == 0
        else:  # noise stated: the posterior median, the same as asked alone
            alone = (
                await client.post("/v1/localize", json={"fields": readings(truth[i : i + 1]), "noise": 0.05})
            ).json()
            np.testing.assert_allclose(body["positions"], alone["positions"], atol=1e-6)
            np.testing.assert_allclose(body["std"], alone["std"], rtol=1e-6)
            assert max(body["std"][0]) > 0


async def test_a_bad_request_does_not_fail_its_batch_mates(client, monkeypatch):
    import anyio

    sizes = []
    localize = Localizer.localize

    def recording(self, readings, *args, **kwargs):
        sizes.append(len(readings))
        return localize(self, readings, *args, **kwargs)

    monkeypatch.setattr(Localizer, "localize", recording)
    truth = DOMAIN.sample(12, np.random.default_rng(7))
    bad = {3, 8}  # a zero reading carries no position
    answers = {}

    async def one(i):
        fields = [[0.0, 0.0, 0.0]] if i in bad else readings(truth[i : i + 1])
        answers[i] = await client.post("/v1/localize", json={"fields": fields})

    async with anyio.create_task_group() as tg:
        for i in range(len(truth)):
            tg.start_soon(one, i)
    # The batch of 12 fails; the 2 refused are told so and the 10 others are solved together again.
    assert sizes == [12, 10]
    for i, r in answers.items():
        if i in bad:
            assert r.status_code == 422 and "row 0 is a zero field" in r.json()["detail"]
        else:
            assert r.status_code == 200
            np.testing.assert_allclose(r.json()["positions"][0], truth[i], atol=1e-6)


async def test_large_requests_are_computed_a_few_at_a_time(make_client, monkeypatch):
    import threading
    import time

    import anyio

    active, most = 0, 0
    lock = threading.Lock()
    localize = Localizer.localize

    def counting(self, *args, **kwargs):
        nonlocal active, most
        with lock:
            active += 1
            most = max(most, active)
        time.sleep(0.05)  # long enough for the others to pile up
        try:
            return localize(self, *args, **kwargs)
        finally:
            with lock:
                active -= 1

    monkeypatch.setattr(Localizer, "localize", counting)
    client = await make_client(localize_concurrency=2)
    truth = DOMAIN.sample(200, np.random.default_rng(8))
    body = orjson.dumps({"fields": readings(truth)})
    assert len(body) > INLINE_BYTES
    statuses = []

    async def one():
        statuses.append((await client.post("/v1/localize", content=body)).status_code)

    async with anyio.create_task_group() as tg:
        for _ in range(6):
            tg.start_soon(one)
    assert statuses == [200] * 6
    assert most == 2


async def test_a_short_body_of_many_readings_is_solved_off_the_event_loop(client, monkeypatch):
    async def no_batcher(*args, **kwargs):
        raise AssertionError("a request of more than INLINE_ROWS readings reached the batcher")

    monkeypatch.setattr(Batcher, "localize", no_batcher)
    truth = DOMAIN.sample(INLINE_ROWS + 1, np.random.default_rng(9))
    terse = [[float(f"{v:.3g}") for v in row] for row in readings(truth)]
    body = orjson.dumps({"fields": terse})
    assert len(body) <= INLINE_BYTES
    r = await client.post("/v1/localize", content=body)
    assert r.status_code == 200 and len(r.json()["positions"]) == INLINE_ROWS + 1
    np.testing.assert_allclose(r.json()["positions"], truth, atol=1.0)  # readings rounded to 3 digits


@pytest.mark.parametrize("rows", [1, 2000])
async def test_a_fault_in_the_solver_is_not_blamed_on_the_readings(client, monkeypatch, rows):
    def broken(self, *args, **kwargs):
        raise ValueError("a bug, not the caller's readings")

    monkeypatch.setattr(Localizer, "localize", broken)
    fields = readings(DOMAIN.sample(rows, np.random.default_rng(10)))
    # The test client re-raises what the app did not handle; a 422 would have come back as an answer.
    with pytest.raises(ValueError, match="a bug"):
        await client.post("/v1/localize", content=orjson.dumps({"fields": fields}))


def test_a_plain_route_refuses_dependencies_it_would_ignore():
    from fastapi import APIRouter, Depends, Request

    from efiln.service.body import PlainRoute

    router = APIRouter(route_class=PlainRoute)

    async def takes_request(request: Request):
        return None

    router.add_api_route("/fine", takes_request, methods=["POST"])
    with pytest.raises(TypeError, match="takes the Request alone"):
        router.add_api_route("/dependency", takes_request, methods=["POST"], dependencies=[Depends(lambda: None)])

    async def takes_more(request: Request, limit: int = 3):
        return None

    with pytest.raises(TypeError, match="takes the Request alone"):
        router.add_api_route("/parameter", takes_more, methods=["POST"])


async def test_each_answer_says_which_path_made_it(client):
    truth = [[60.0, 40.0, 80.0], [30.0, 70.0, 40.0]]
    for extra, path in (({}, "root"), ({"refine": False}, "network"), ({"noise": 0.05}, "sampled")):
        body = (await client.post("/v1/localize", json={"fields": readings(truth), **extra})).json()
        assert body["posterior_path"] == [path, path], extra


async def test_a_bundle_with_an_amortized_head_answers_through_it(make_client, tmp_path):
    """models/efiln/3 served: inside its trained levels the head answers; outside them, the sampler."""
    import shutil
    from pathlib import Path

    root = tmp_path / "head-models" / "efiln"
    shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "efiln" / "3", root / "3")
    other = await make_client(models_dir=str(tmp_path / "head-models"))
    rng = np.random.default_rng(4)
    truth = DOMAIN.sample(40, rng)
    noisy = physics.add_noise(np.array(readings(truth)), 0.05, rng).tolist()
    fast = (await other.post("/v1/localize", json={"fields": noisy, "noise": 0.05})).json()
    assert fast["model"] == {"name": "efiln", "version": "3"}
    assert fast["posterior_path"].count("amortized") >= 38
    outside = (await other.post("/v1/localize", json={"fields": noisy, "noise": 0.2})).json()
    assert set(outside["posterior_path"]) <= {"sampled", "root"}


async def test_a_source_scale_localizes_a_weak_source_as_exactly_as_the_nominal_one(client):
    """The transmitter's measured over its nominal current: the reading is divided by it."""
    truth = DOMAIN.sample(20, np.random.default_rng(11))
    nominal = np.asarray(readings(truth))
    for noise in (0.0, 0.05):
        plain = (await client.post("/v1/localize", json={"fields": nominal.tolist(), "noise": noise})).json()
        weak = {"fields": (0.9 * nominal).tolist(), "noise": noise, "source_scale": 0.9}
        scaled = (await client.post("/v1/localize", json=weak)).json()
        np.testing.assert_allclose(scaled["positions"], plain["positions"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(scaled["std"], plain["std"], rtol=1e-6)
        unstated = (await client.post("/v1/localize", json={"fields": weak["fields"], "noise": noise})).json()
        assert np.abs(np.array(unstated["positions"]) - plain["positions"]).max() > 0.1  # it matters
    # one per reading (null: nominal), on the batched path and the worker thread's alike
    for rows in (3, INLINE_ROWS + 1):
        scale = np.resize([0.9, 1.2, None], rows)
        factor = np.array([1.0 if s is None else s for s in scale])
        fields = np.resize(nominal, (rows, 3)) * factor[:, None]
        body = {"fields": fields.tolist(), "source_scale": scale.tolist()}
        answer = (await client.post("/v1/localize", json=body)).json()
        np.testing.assert_allclose(answer["positions"], np.resize(truth, (rows, 3)), atol=1e-6)


@pytest.mark.parametrize(
    ("scale", "says"),
    [
        (0, "'source_scale' must be a number > 0"),
        (-0.9, "'source_scale' must be a number > 0"),
        ("0.9", "'source_scale' must be a number > 0"),
        (True, "'source_scale' must be a number > 0"),
        ([0.9, 0.9], "list of 3"),
        ([0.9, 0, 1.0], "'source_scale' row 1 must be a number > 0"),
        ([0.9, "a", 1.0], "must hold numbers or null"),
        (10**400, "not finite"),
    ],
)
async def test_a_bad_source_scale_is_422(client, scale, says):
    """(NaN is no JSON; the v2 binary tensors' NaN is refused in test_v2.)"""
    r = await client.post(
        "/v1/localize", json={"fields": readings(DOMAIN.sample(3, np.random.default_rng(0))), "source_scale": scale}
    )
    assert r.status_code == 422 and says in r.json()["detail"], r.text


async def test_the_site_setting_gives_each_model_its_source_scale(make_client):
    client = await make_client(source_scale="efiln=0.9,other=1.1")
    truth = DOMAIN.sample(10, np.random.default_rng(12))
    weak = (0.9 * np.asarray(readings(truth))).tolist()
    answer = (await client.post("/v1/localize", json={"fields": weak})).json()
    np.testing.assert_allclose(answer["positions"], truth, atol=1e-6)
    stated = (await client.post("/v1/localize", json={"fields": readings(truth), "source_scale": 1.0})).json()
    np.testing.assert_allclose(stated["positions"], truth, atol=1e-6)  # a request's own wins
