"""The real thing: `efiln serve` in a subprocess, spoken to over loopback."""

import signal
import threading
import time

import httpx
import numpy as np

from efiln import physics
from tests.service.conftest import add_version, http, running_service


def test_efiln_serve_answers_over_loopback(models_dir, tmp_path):
    with running_service(models_dir, tmp_path) as (url, server):
        truth = np.array([[30.0, 70.0, 90.0], [100.0, 20.0, 15.0]])
        fields = physics.field(physics.paper_layout(), truth).tolist()
        with httpx.Client(base_url=url) as client:
            r = client.post("/v1/localize", json={"fields": fields, "model": "efiln@1"})
            assert r.status_code == 200
            np.testing.assert_allclose(r.json()["positions"], truth, atol=1e-6)
            assert client.post("/v1/localize", content=b"{").status_code == 400
            assert client.get("/healthz").json() == {"status": "ok"}


def test_sigterm_finishes_what_is_in_flight_then_exits_0(models_dir, tmp_path):
    truth = physics.Domain().sample(60_000, np.random.default_rng(0))
    fields = physics.add_noise(physics.field(physics.paper_layout(), truth), 0.05, np.random.default_rng(1)).tolist()
    with running_service(models_dir, tmp_path) as (url, server):
        answers = []
        slow = threading.Thread(
            target=lambda: answers.append(
                http.post(f"{url}/v1/localize", json={"fields": fields, "noise": 0.05}, timeout=120)
            )
        )
        slow.start()
        time.sleep(1.5)  # the body is sent and being solved (seconds of posterior sampling)
        server.send_signal(signal.SIGTERM)
        slow.join(timeout=120)
        assert server.wait(timeout=60) == 0
        assert answers and answers[0].status_code == 200 and len(answers[0].json()["positions"]) == 60_000
        try:
            http.get(f"{url}/healthz", timeout=2)
            raise AssertionError("still accepting after SIGTERM")
        except httpx.ConnectError:
            pass


def test_sighup_reloads_the_models(own_models, tmp_path):
    with running_service(own_models, tmp_path) as (url, server):
        assert http.get(f"{url}/v1/models/efiln").json()["default"] == "2"
        add_version(own_models, 3)
        server.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 30
        while http.get(f"{url}/v1/models/efiln").json()["default"] != "3":
            assert time.monotonic() < deadline, "SIGHUP did not load version 3"
            time.sleep(0.2)
