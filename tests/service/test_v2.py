"""The open inference protocol, spoken by a client nobody here wrote: tritonclient[http]."""

import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from efiln import physics
from tests.service.conftest import http, running_service

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("v2")

TRUTH = physics.Domain().sample(40, np.random.default_rng(3))
FIELDS = physics.add_noise(physics.field(physics.paper_layout(), TRUTH), 0.05, np.random.default_rng(4))


@pytest.fixture(scope="module")
def service(models_dir, tmp_path_factory):
    with running_service(models_dir, tmp_path_factory.mktemp("v2")) as (url, _):
        yield url


def fields_input(array, datatype="FP64", binary=True):
    tensor = triton.InferInput("fields", list(array.shape), datatype)
    tensor.set_data_from_numpy(array.astype(np.float32 if datatype == "FP32" else np.float64), binary_data=binary)
    return tensor


def test_health_and_metadata(service):
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("efiln") and client.is_model_ready("efiln", "1")
    assert not client.is_model_ready("nope")
    meta = client.get_model_metadata("efiln")
    assert meta["versions"] == ["2", "1"]
    assert meta["inputs"][0] == {"name": "fields", "datatype": "FP64", "shape": [-1, 3]}
    # the rest are optional, and say so
    assert [(t["name"], t["shape"], t["optional"]) for t in meta["inputs"][1:]] == [
        ("z", [-1], True),
        ("ATTITUDE", [-1, 3], True),
        ("ATTITUDE_Q", [-1, 4], True),
        ("ATTITUDE_STD", [-1, 3], True),
        ("SOURCE_SCALE", [-1], True),
    ]
    assert {o["name"] for o in meta["outputs"]} == {"positions", "std", "residual", "in_domain", "flags", "valid"}


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("datatype", ["FP64", "FP32"])
def test_infer_gives_what_v1_localize_gives(service, binary, datatype):
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    outputs = [
        triton.InferRequestedOutput(name, binary_data=binary)
        for name in ("positions", "std", "residual", "in_domain", "flags", "valid")
    ]
    result = client.infer(
        "efiln", [fields_input(FIELDS, datatype, binary)], outputs=outputs, parameters={"noise": 0.05}
    )
    sent = FIELDS.astype(np.float32).astype(np.float64) if datatype == "FP32" else FIELDS
    v1 = http.post(f"{service}/v1/localize", json={"fields": sent.tolist(), "noise": 0.05}).json()
    np.testing.assert_array_equal(result.as_numpy("positions"), np.array(v1["positions"]))
    np.testing.assert_array_equal(result.as_numpy("std"), np.array(v1["std"]))
    np.testing.assert_array_equal(result.as_numpy("residual"), np.array(v1["residual"]))
    np.testing.assert_array_equal(result.as_numpy("in_domain"), np.array(v1["in_domain"]))
    np.testing.assert_array_equal(result.as_numpy("valid"), np.array(v1["valid"]))
    flags = [f.decode() if isinstance(f, bytes) else f for f in result.as_numpy("flags")]
    assert flags == [",".join(f) for f in v1["flags"]]
    assert result.get_response()["model_version"] == "2"


@pytest.mark.parametrize("binary", [True, False])
def test_depth_aiding_as_an_optional_input_gives_what_v1_gives(service, binary):
    """`z` [N] beside `fields` (NaN, or null in JSON, where a row has none), its std the parameter z_std."""
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    z = TRUTH[:, 2] + np.random.default_rng(5).normal(0, 0.05, len(TRUTH))
    z[::4] = np.nan  # every fourth reading without a depth
    if binary:
        depth = triton.InferInput("z", [len(z)], "FP64")
        depth.set_data_from_numpy(z, binary_data=True)
        inputs = [fields_input(FIELDS), depth]
        result = client.infer("efiln", inputs, parameters={"noise": 0.05, "z_std": 0.05})
        positions, std = result.as_numpy("positions"), result.as_numpy("std")
    else:
        tensors = [
            {"name": "fields", "datatype": "FP64", "shape": [len(z), 3], "data": FIELDS.ravel().tolist()},
            {"name": "z", "datatype": "FP64", "shape": [len(z)], "data": [None if np.isnan(v) else v for v in z]},
        ]
        body = {"inputs": tensors, "parameters": {"noise": 0.05, "z_std": 0.05}}
        answer = http.post(f"{service}/v2/models/efiln/infer", json=body).json()
        by_name = {o["name"]: np.array(o["data"]).reshape(o["shape"]) for o in answer["outputs"]}
        positions, std = by_name["positions"], by_name["std"]
    zs = [None if np.isnan(v) else v for v in z]
    v1 = http.post(
        f"{service}/v1/localize", json={"fields": FIELDS.tolist(), "noise": 0.05, "z": zs, "z_std": 0.05}
    ).json()
    np.testing.assert_array_equal(positions, np.array(v1["positions"]))
    np.testing.assert_array_equal(std, np.array(v1["std"]))
    aided = ~np.isnan(z)
    assert np.all(std[aided, 2] < 0.06)  # depth fixes z where it is given ...
    none = {"fields": FIELDS.tolist(), "noise": 0.05, "z": [None] * len(z), "z_std": 0.05}
    plain = http.post(f"{service}/v1/localize", json=none).json()
    np.testing.assert_array_equal(positions[~aided], np.array(plain["positions"])[~aided])  # ... and only there


def test_a_depth_input_that_does_not_fit_is_400(service):
    url = f"{service}/v2/models/efiln/infer"
    fields = {"name": "fields", "datatype": "FP64", "shape": [2, 3], "data": FIELDS[:2].ravel().tolist()}
    bad = [
        [fields, {"name": "z", "datatype": "FP64", "shape": [3], "data": [1.0, 2.0, 3.0]}],
        [fields, {"name": "z", "datatype": "FP64", "shape": [2], "data": ["a", 2.0]}],
        [fields, {"name": "depth", "datatype": "FP64", "shape": [2], "data": [1.0, 2.0]}],
        [fields, fields],
    ]
    for inputs in bad:
        r = http.post(url, json={"inputs": inputs})
        assert r.status_code == 400 and "error" in r.json(), (inputs, r.text)
    r = http.post(url, json={"inputs": [fields], "parameters": {"z_std": 0.1}})
    assert r.status_code == 400 and "z_std" in r.json()["error"]


def test_infer_a_version_and_all_outputs_by_default(service):
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    result = client.infer("efiln", [fields_input(FIELDS[:3])], model_version="1")  # no outputs named: all, binary
    assert result.get_response()["model_version"] == "1"
    assert result.as_numpy("positions").shape == (3, 3) and result.as_numpy("residual").shape == (3,)


def test_errors_are_v2_errors(service):
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    with pytest.raises(InferenceServerException, match="no model named"):
        client.infer("nope", [fields_input(FIELDS[:2])])
    with pytest.raises(InferenceServerException, match="shape must be"):
        client.infer("efiln", [fields_input(FIELDS[:2].reshape(3, 2))])
    with pytest.raises(InferenceServerException, match="zero field"):
        client.infer("efiln", [fields_input(np.zeros((1, 3)))])
    raw = http.post(f"{service}/v2/models/efiln/infer", content=b"{not json")
    assert raw.status_code == 400 and "error" in raw.json()
    bad = http.post(
        f"{service}/v2/models/efiln/infer",
        json={"inputs": [{"name": "fields", "datatype": "INT8", "shape": [1, 3], "data": [1, 2, 3]}]},
    )
    assert bad.status_code == 400 and "FP32 or FP64" in bad.json()["error"]


@pytest.mark.parametrize(
    "body, headers",
    [
        # found in review: each of these was a 500
        (
            {
                "inputs": [
                    {"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": [1.0, 2.0, 3.0], "parameters": [1]}
                ]
            },
            {},
        ),
        (
            {
                "inputs": [{"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": [1.0, 2.0, 3.0]}],
                "outputs": [{"name": "std", "parameters": [1]}],
            },
            {},
        ),
        (
            {
                "inputs": [{"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": [1.0, 2.0, 3.0]}],
                "parameters": {"binary_data_output": "false"},
            },
            {},
        ),
        (
            {"inputs": [{"name": "fields", "datatype": "FP64", "shape": [1, 3], "data": [1.0, 2.0, 3.0]}]},
            {"Inference-Header-Content-Length": "9" * 5000},
        ),
    ],
)
def test_malformed_v2_requests_are_400(service, body, headers):
    r = http.post(f"{service}/v2/models/efiln/infer", json=body, headers=headers)
    assert r.status_code == 400 and "error" in r.json()


def test_a_float_binary_size_and_odd_version_digits_are_refused(service):
    header = b'{"inputs":[{"name":"fields","datatype":"FP64","shape":[1,3],"parameters":{"binary_data_size":24.0}}]}'
    raw = header + np.array([1.0, 2.0, 3.0]).tobytes()
    r = http.post(
        f"{service}/v2/models/efiln/infer", content=raw, headers={"Inference-Header-Content-Length": str(len(header))}
    )
    assert r.status_code == 400
    for path in ("/v2/models/efiln/versions/²/ready", "/v2/models/efiln/versions/" + "9" * 5000):
        assert http.get(f"{service}{path}").status_code == 404
    r = http.post(f"{service}/v1/localize", json={"fields": FIELDS[:1].tolist(), "model": "efiln@²"})
    assert r.status_code == 404


def test_a_source_scale_input_gives_what_the_nominal_readings_give(service):
    """SOURCE_SCALE [N] (or [1], one for all): the source's measured over nominal current, as on v1."""
    client = triton.InferenceServerClient(service.removeprefix("http://"))
    nominal = client.infer("efiln", [fields_input(FIELDS)], parameters={"noise": 0.05}).as_numpy("positions")
    scale = np.where(np.arange(len(FIELDS)) % 2, 0.9, 1.1)
    for factor in (scale, np.array([0.9])):
        tensor = triton.InferInput("SOURCE_SCALE", [len(factor)], "FP64")
        tensor.set_data_from_numpy(factor, binary_data=True)
        weak = np.broadcast_to(factor, len(FIELDS))[:, None] * FIELDS
        result = client.infer("efiln", [fields_input(weak), tensor], parameters={"noise": 0.05})
        np.testing.assert_allclose(result.as_numpy("positions"), nominal, rtol=0, atol=1e-6)
    url = f"{service}/v2/models/efiln/infer"
    fields = {"name": "fields", "datatype": "FP64", "shape": [2, 3], "data": FIELDS[:2].ravel().tolist()}
    for data, says in (([0.9, 0.0], "'SOURCE_SCALE' row 1 must be a number > 0"), ([0.9, 0.9, 0.9], "3 rows")):
        tensor = {"name": "SOURCE_SCALE", "datatype": "FP64", "shape": [len(data)], "data": data}
        r = http.post(url, json={"inputs": [fields, tensor]})
        assert r.status_code == 400 and says in r.json()["error"], r.text
    nan = triton.InferInput("SOURCE_SCALE", [1], "FP64")
    nan.set_data_from_numpy(np.array([np.nan]), binary_data=True)
    with pytest.raises(InferenceServerException, match="'SOURCE_SCALE' row 0 must be a number > 0"):
        client.infer("efiln", [fields_input(FIELDS), nan])
