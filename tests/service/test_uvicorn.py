"""The real thing: `efiln serve` in a subprocess, spoken to over loopback."""

import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import numpy as np

from efiln import physics


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_efiln_serve_answers_over_loopback(models_dir):
    port = free_port()
    env = {**os.environ, "EFILN_MODELS_DIR": str(models_dir), "EFILN_LOG_LEVEL": "warning"}
    server = subprocess.Popen([sys.executable, "-m", "efiln.cli", "serve", "--port", str(port)], env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert server.poll() is None, "the server exited"
            assert time.monotonic() < deadline, "not ready within 60 s"
            time.sleep(0.1)
        truth = np.array([[30.0, 70.0, 90.0], [100.0, 20.0, 15.0]])
        fields = physics.field(physics.paper_layout(), truth).tolist()
        with httpx.Client(base_url=url) as client:
            r = client.post("/v1/localize", json={"fields": fields, "model": "efiln@1"})
            assert r.status_code == 200
            np.testing.assert_allclose(r.json()["positions"], truth, atol=1e-6)
            assert client.post("/v1/localize", content=b"{").status_code == 400
            assert client.get("/healthz").json() == {"status": "ok"}
    finally:
        server.terminate()
        # uvicorn shuts down gracefully, then re-raises SIGTERM as its exit status.
        assert server.wait(timeout=30) in (0, -signal.SIGTERM)
