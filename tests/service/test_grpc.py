"""The open inference protocol over gRPC, spoken by a client nobody here wrote: tritonclient.grpc, against
`efiln serve --grpc-port`; its answers are v2 HTTP's (tritonclient.http, binary tensors) to 1e-12."""

import signal
import threading

import grpc
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from grpc_health.v1 import health_pb2, health_pb2_grpc
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc as rpc
from tritonclient.utils import InferenceServerException

from efiln import physics
from tests.service.conftest import free_port, running_service

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("grpc")

TRUTH = physics.Domain().sample(40, np.random.default_rng(3))
FIELDS = physics.add_noise(physics.field(physics.paper_layout(), TRUTH), 0.05, np.random.default_rng(4))
OUTPUTS = ("positions", "std", "residual", "in_domain", "flags", "valid")


@pytest.fixture(scope="module")
def service(models_dir, tmp_path_factory):
    """(HTTP host:port, gRPC host:port) of one server."""
    port = free_port()
    with running_service(models_dir, tmp_path_factory.mktemp("grpc"), EFILN_GRPC_PORT=str(port)) as (url, _):
        yield url.removeprefix("http://"), f"127.0.0.1:{port}"


def tensor(module, name: str, array: np.ndarray, datatype: str = "FP64"):
    t = module.InferInput(name, list(array.shape), datatype)
    data = array.astype(np.float32 if datatype == "FP32" else np.float64)
    if module is thttp:
        t.set_data_from_numpy(data, binary_data=True)
    else:
        t.set_data_from_numpy(data)
    return t


def both(service, inputs: dict[str, np.ndarray], datatype="FP64", **kwargs) -> tuple:
    """The same request over HTTP (binary tensors) and gRPC: their results."""
    http, grpc_address = service
    answers = []
    for module, address in ((thttp, http), (tgrpc, grpc_address)):
        client = module.InferenceServerClient(address)
        tensors = [
            tensor(module, name, array, datatype if name == "fields" else "FP64") for name, array in inputs.items()
        ]
        answers.append(client.infer("efiln", tensors, **kwargs))
    return tuple(answers)


def assert_same(over_http, over_grpc, names=OUTPUTS) -> None:
    for name in names:
        a, b = over_http.as_numpy(name), over_grpc.as_numpy(name)
        assert a.shape == b.shape, name
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(b, a, err_msg=name)


def test_health_and_metadata(service):
    client = tgrpc.InferenceServerClient(service[1])
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("efiln") and client.is_model_ready("efiln", "1")
    assert not client.is_model_ready("nope") and not client.is_model_ready("efiln", "9")
    server = client.get_server_metadata(as_json=True)
    assert server["name"] == "efiln" and "statistics" in server["extensions"]
    assert server == thttp.InferenceServerClient(service[0]).get_server_metadata()
    meta = client.get_model_metadata("efiln", as_json=True)
    assert meta["versions"] == ["2", "1"] and meta["platform"] == "efiln"
    assert [(t["name"], t["shape"]) for t in meta["inputs"]] == [
        ("fields", ["-1", "3"]),
        ("z", ["-1"]),
        ("ATTITUDE", ["-1", "3"]),
        ("ATTITUDE_Q", ["-1", "4"]),
        ("ATTITUDE_STD", ["-1", "3"]),
        ("SOURCE_SCALE", ["-1"]),
    ]
    assert [t["name"] for t in meta["outputs"]] == list(OUTPUTS)
    assert client.get_model_metadata("efiln", "1", as_json=True)["name"] == "efiln"


@pytest.mark.parametrize("datatype", ["FP64", "FP32"])
def test_infer_gives_what_v2_http_gives(service, datatype):
    over_http, over_grpc = both(service, {"fields": FIELDS}, datatype, parameters={"noise": 0.05})
    assert_same(over_http, over_grpc)
    assert over_grpc.get_response().model_version == "2"
    assert [f.decode() for f in over_grpc.as_numpy("flags")] == [f.decode() for f in over_http.as_numpy("flags")]


def test_depth_and_attitude_inputs_give_what_v2_http_gives(service):
    rng = np.random.default_rng(5)
    z = TRUTH[:, 2] + rng.normal(0, 0.05, len(TRUTH))
    z[::4] = np.nan  # rows without a depth
    depth = both(service, {"fields": FIELDS, "z": z}, parameters={"noise": 0.05, "z_std": 0.05})
    assert_same(*depth)
    attitude = np.column_stack([rng.uniform(-10, 10, (len(TRUTH), 2)), rng.uniform(-180, 180, len(TRUTH))])
    attitude[::3] = np.nan  # layout-frame rows
    inputs = {"fields": FIELDS, "ATTITUDE": attitude, "ATTITUDE_STD": np.array([[1.0, 1.0, 3.0]])}
    assert_same(*both(service, inputs, parameters={"noise": 0.05, "refine": False}))
    plain = both(service, {"fields": FIELDS}, parameters={"noise": 0.05, "refine": False})[1]
    assert not np.allclose(plain.as_numpy("std"), depth[1].as_numpy("std"))  # the inputs were used


def test_typed_contents_and_requested_outputs(service):
    """`contents` (fp64_contents) instead of raw_input_contents; only the outputs asked, in their order."""
    with grpc.insecure_channel(service[1]) as channel:
        stub = rpc.GRPCInferenceServiceStub(channel)
        request = pb.ModelInferRequest(
            model_name="efiln",
            model_version="1",
            id="typed",
            inputs=[
                pb.ModelInferRequest.InferInputTensor(
                    name="fields", datatype="FP64", shape=list(FIELDS.shape),
                    contents=pb.InferTensorContents(fp64_contents=FIELDS.ravel().tolist()),
                )
            ],
            outputs=[pb.ModelInferRequest.InferRequestedOutputTensor(name=n) for n in ("std", "positions")],
        )  # fmt: skip
        request.parameters["noise"].double_param = 0.05
        answer = stub.ModelInfer(request)
    assert (answer.id, answer.model_version) == ("typed", "1")
    assert [o.name for o in answer.outputs] == ["std", "positions"] and list(answer.outputs[1].shape) == [40, 3]
    positions = np.frombuffer(answer.raw_output_contents[1], dtype="<f8").reshape(-1, 3)
    expected = thttp.InferenceServerClient(service[0]).infer(
        "efiln", [tensor(thttp, "fields", FIELDS)], model_version="1", parameters={"noise": 0.05}
    )
    np.testing.assert_allclose(positions, expected.as_numpy("positions"), rtol=0, atol=1e-12)


def grpc_error(service, model: str, *inputs, **kwargs) -> InferenceServerException:
    with pytest.raises(InferenceServerException) as raised:
        tgrpc.InferenceServerClient(service[1]).infer(model, list(inputs), **kwargs)
    return raised.value


def test_errors_are_grpc_statuses_with_the_v2_messages(service):
    fields = tensor(tgrpc, "fields", FIELDS[:2])
    unknown = grpc_error(service, "nope", fields)
    assert unknown.status() == "StatusCode.NOT_FOUND" and "no model named 'nope'" in unknown.message()
    assert grpc_error(service, "efiln", fields, model_version="9").status() == "StatusCode.NOT_FOUND"
    shape = grpc_error(service, "efiln", tensor(tgrpc, "fields", FIELDS[:2].reshape(3, 2)))
    assert shape.status() == "StatusCode.INVALID_ARGUMENT" and "shape must be [N, 3]" in shape.message()
    bad_type = tgrpc.InferInput("fields", [2, 3], "INT32")
    bad_type.set_data_from_numpy(np.ones((2, 3), dtype=np.int32))
    datatype = grpc_error(service, "efiln", bad_type)
    assert datatype.status() == "StatusCode.INVALID_ARGUMENT" and "FP32 or FP64" in datatype.message()
    zero = grpc_error(service, "efiln", tensor(tgrpc, "fields", np.zeros((1, 3))))
    assert zero.status() == "StatusCode.INVALID_ARGUMENT" and "zero field" in zero.message()
    noise = grpc_error(service, "efiln", fields, parameters={"noise": 2.0})
    assert noise.status() == "StatusCode.INVALID_ARGUMENT" and "'noise'" in noise.message()
    with pytest.raises(InferenceServerException) as raised:
        tgrpc.InferenceServerClient(service[1]).get_model_metadata("nope")
    assert raised.value.status() == "StatusCode.NOT_FOUND"


def test_the_health_service_reflects_readiness(service):
    with grpc.insecure_channel(service[1]) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for name in ("", "inference.GRPCInferenceService"):
            answer = stub.Check(health_pb2.HealthCheckRequest(service=name))
            assert answer.status == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as raised:
            stub.Check(health_pb2.HealthCheckRequest(service="no.such.Service"))
        assert raised.value.code() == grpc.StatusCode.NOT_FOUND


@pytest.mark.anyio
async def test_not_ready_reads_not_serving(make_client):
    """A default model that is not there: the server lives, is not ready, its health says NOT_SERVING, and
    a call for a model it does not have is UNAVAILABLE (not NOT_FOUND: it may come)."""
    port = free_port()
    await make_client(grpc_port=port, default_model="absent")  # the app's lifespan, gRPC on this loop
    async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = rpc.GRPCInferenceServiceStub(channel)
        assert (await stub.ServerLive(pb.ServerLiveRequest())).live
        assert not (await stub.ServerReady(pb.ServerReadyRequest())).ready
        answer = await health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""))
        assert answer.status == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.aio.AioRpcError) as raised:
            await stub.ModelMetadata(pb.ModelMetadataRequest(name="absent"))
        assert raised.value.code() == grpc.StatusCode.UNAVAILABLE


def test_sigterm_lets_a_call_in_flight_finish(models_dir, tmp_path):
    """Graceful shutdown: the batch in flight when SIGTERM comes is answered, then the process exits 0."""
    port = free_port()
    big = np.tile(FIELDS, (500, 1))  # 20,000 readings: long enough to be in flight
    with running_service(models_dir, tmp_path, EFILN_GRPC_PORT=str(port)) as (_, proc):
        client = tgrpc.InferenceServerClient(f"127.0.0.1:{port}")
        done: dict = {}
        started = threading.Event()

        def call():
            started.set()
            done["result"] = client.infer("efiln", [tensor(tgrpc, "fields", big)], parameters={"refine": False})

        worker = threading.Thread(target=call)
        worker.start()
        started.wait()
        threading.Event().wait(0.5)
        proc.send_signal(signal.SIGTERM)
        worker.join(timeout=60)
        assert proc.wait(timeout=60) == 0
    assert done["result"].as_numpy("positions").shape == big.shape
