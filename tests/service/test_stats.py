"""The statistics extension: what /v2/models/{name}[/versions/{v}]/stats and gRPC ModelStatistics count is
what was sent, on both transports, and agrees with the Prometheus counters."""

import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from prometheus_client.parser import text_string_to_metric_families
from tritonclient.utils import InferenceServerException

from efiln import physics
from tests.service.conftest import free_port, http, running_service

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("stats")

FIELDS = physics.field(physics.paper_layout(), physics.Domain().sample(12, np.random.default_rng(7)))
PHASES = ("queue", "compute_input", "compute_infer", "compute_output")


@pytest.fixture(scope="module")
def service(models_dir, tmp_path_factory):
    """(HTTP URL, gRPC host:port) of one server."""
    port = free_port()
    with running_service(models_dir, tmp_path_factory.mktemp("stats"), EFILN_GRPC_PORT=str(port)) as (url, _):
        yield url, f"127.0.0.1:{port}"


def stats(url: str, path: str = "/v2/models/efiln/stats") -> dict[str, dict]:
    """model_stats by version."""
    answer = http.get(f"{url}{path}")
    assert answer.status_code == 200, answer.text
    return {entry["version"]: entry for entry in answer.json()["model_stats"]}


def counts(entry: dict) -> dict[str, int]:
    flat = {k: entry[k] for k in ("inference_count", "execution_count")}
    return flat | {f"{k}.count": v["count"] for k, v in entry["inference_stats"].items()}


def delta(after: dict, before: dict) -> dict[str, int]:
    return {k: after[k] - before[k] for k in after}


def fields_tensor(module, array: np.ndarray):
    tensor = module.InferInput("fields", list(array.shape), "FP64")
    if module is thttp:
        tensor.set_data_from_numpy(array, binary_data=True)
    else:
        tensor.set_data_from_numpy(array)
    return tensor


def send(module, address: str, good: list[int], bad: int, version: str = "") -> None:
    """Requests of `good` rows each, and `bad` refused ones (a shape that is not [N, 3])."""
    client = module.InferenceServerClient(address)
    for rows in good:
        client.infer("efiln", [fields_tensor(module, FIELDS[:rows])], model_version=version)
    for _ in range(bad):
        with pytest.raises(InferenceServerException, match="shape"):
            client.infer("efiln", [fields_tensor(module, FIELDS[:4].reshape(6, 2))], model_version=version)


def requests_counter(url: str) -> dict[tuple[str, str, str], float]:
    """efiln_requests_total by (route, status, model), and efiln_rows_total by (route, '', model)."""
    found = {}
    for family in text_string_to_metric_families(http.get(f"{url}/metrics").text):
        for sample in family.samples:
            if sample.name == "efiln_requests_total":
                found[(sample.labels["route"], sample.labels["status"], sample.labels["model"])] = sample.value
            elif sample.name == "efiln_rows_total":
                found[(sample.labels["route"], "", sample.labels["model"])] = sample.value
    return found


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_counts_are_the_requests_sent(service, transport):
    url, grpc_address = service
    module, address = (thttp, url.removeprefix("http://")) if transport == "http" else (tgrpc, grpc_address)
    before = stats(url)
    send(module, address, [1, 5, 12], bad=2)
    send(module, address, [3], bad=1, version="1")
    after = stats(url)
    phases = {f"{p}.count": 3 for p in PHASES}
    assert delta(counts(after["2"]), counts(before["2"])) == {
        "inference_count": 18, "execution_count": 3, "success.count": 3, "fail.count": 2, **phases,
    }  # fmt: skip
    assert delta(counts(after["1"]), counts(before["1"]))["success.count"] == 1
    assert delta(counts(after["1"]), counts(before["1"]))["fail.count"] == 1
    # time was spent, and it is where Triton says it goes: the phases within the successes' whole
    latest = after["2"]["inference_stats"]
    spent = {k: latest[k]["ns"] - before["2"]["inference_stats"][k]["ns"] for k in ("success", *PHASES)}
    assert all(spent[k] > 0 for k in ("success", "compute_infer"))
    assert sum(spent[p] for p in PHASES) <= spent["success"]
    assert after["2"]["last_inference"] > 0 and after["2"]["last_inference"] >= before["2"]["last_inference"]
    # one version's route gives that version's entry alone; the all-models route has it too
    assert list(stats(url, "/v2/models/efiln/versions/1/stats")) == ["1"]
    everything = http.get(f"{url}/v2/models/stats").json()["model_stats"]
    assert {(e["name"], e["version"]) for e in everything} == {("efiln", "1"), ("efiln", "2")}


def test_grpc_statistics_are_the_same_numbers(service):
    url, grpc_address = service
    send(tgrpc, grpc_address, [2], bad=1)
    over_grpc = tgrpc.InferenceServerClient(grpc_address).get_inference_statistics("efiln", as_json=True)
    over_http = stats(url)
    assert [e["version"] for e in over_grpc["model_stats"]] == ["1", "2"]
    for entry in over_grpc["model_stats"]:
        http_entry = over_http[entry["version"]]
        for key in ("inference_count", "execution_count", "last_inference"):
            assert int(entry.get(key, 0)) == http_entry[key], key  # protobuf's JSON: int64 as strings, 0 left out
        for key, duration in http_entry["inference_stats"].items():
            assert int(entry["inference_stats"][key].get("count", 0)) == duration["count"], key
            assert int(entry["inference_stats"][key].get("ns", 0)) == duration["ns"], key
    one = tgrpc.InferenceServerClient(grpc_address).get_inference_statistics("efiln", "1", as_json=True)
    assert [e["version"] for e in one["model_stats"]] == ["1"]
    with pytest.raises(InferenceServerException) as raised:
        tgrpc.InferenceServerClient(grpc_address).get_inference_statistics("nope")
    assert raised.value.status() == "StatusCode.NOT_FOUND"


def test_http_successes_agree_with_the_prometheus_counter(service):
    url, _ = service
    route = "/v2/models/{name}/infer"
    before, counted_before = requests_counter(url), stats(url)["2"]
    send(thttp, url.removeprefix("http://"), [4, 7], bad=3)
    after, counted = requests_counter(url), stats(url)["2"]

    def grew(key) -> float:
        return after.get(key, 0) - before.get(key, 0)

    success = counted["inference_stats"]["success"]["count"] - counted_before["inference_stats"]["success"]["count"]
    fail = counted["inference_stats"]["fail"]["count"] - counted_before["inference_stats"]["fail"]["count"]
    assert success == grew((route, "200", "efiln@2")) == 2
    assert fail == grew((route, "400", "efiln@2")) == 3
    assert counted["inference_count"] - counted_before["inference_count"] == grew((route, "", "efiln@2")) == 11


def test_unknown_models_have_no_statistics(service):
    url, _ = service
    for path in ("/v2/models/nope/stats", "/v2/models/efiln/versions/9/stats"):
        answer = http.get(f"{url}{path}")
        assert answer.status_code == 404 and "error" in answer.json()
    triton = thttp.InferenceServerClient(url.removeprefix("http://"))
    assert {"statistics", "binary_tensor_data"} <= set(triton.get_server_metadata()["extensions"])
