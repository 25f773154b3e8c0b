"""What the HTTP benches share: `efiln serve` on a free port, and wrk to drive it.

wrk (Debian's `wrk` package) is the load generator: a compiled client, so the
figures measure the service, not a Python client. The server runs this working
tree's code, or a checkout's (bench/checkout.py).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import orjson

from bench.checkout import Checkout
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]

POST_FILE_SCRIPT = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local f = io.open("{body}", "rb")
wrk.body = f:read("*all")
f:close()
"""


@dataclass(frozen=True)
class Server:
    url: str
    ready_s: float  # seconds from the start to /readyz answering 200
    pid: int

    def cpu_seconds(self) -> tuple[float, float]:
        """CPU seconds used so far: the whole process, and its main thread (the event loop), from /proc
        (Linux). Unlike throughput, these barely move when a neighbour takes the machine."""
        tick = os.sysconf("SC_CLK_TCK")

        def used(stat: str) -> float:
            fields = Path(stat).read_text().rpartition(")")[2].split()
            return (int(fields[11]) + int(fields[12])) / tick  # utime, stime

        return used(f"/proc/{self.pid}/stat"), used(f"/proc/{self.pid}/task/{self.pid}/stat")

    def rss_mb(self) -> float:
        """Resident memory, from /proc (Linux)."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise RuntimeError("no VmRSS")


@contextmanager
def serve(env: dict[str, str], checkout: Checkout | None = None) -> Iterator[Server]:
    """`efiln serve` (one uvicorn worker) with EFILN_* `env`, on a free port, running `checkout`'s code
    (default: this working tree, as installed); yields the server once /readyz answers."""
    if not shutil.which("wrk"):
        sys.exit("wrk not found: apt-get install wrk")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "efiln.cli", "serve", "--port", str(port)]
    settings = {"EFILN_LOG_LEVEL": "warning", **env}
    if checkout is None:
        server = subprocess.Popen(command, env={**os.environ, **settings}, cwd=ROOT)
    else:
        server = checkout.run(command, env=settings)
    try:
        yield Server(url, wait_ready(url, server), server.pid)
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, server: subprocess.Popen, timeout: float = 300) -> float:
    """Seconds until /readyz answers 200 (loading and compiling take a minute on a busy machine)."""
    start = time.perf_counter()
    # One client for the polls: each httpx.get() would build its own, loading the CA bundle (tens of ms of
    # CPU, taken from the server starting beside it). No keep-alive: each poll connects, as a new client would.
    with httpx.Client(limits=httpx.Limits(max_keepalive_connections=0), timeout=1) as client:
        while time.perf_counter() - start < timeout and server.poll() is None:
            try:
                if client.get(f"{url}/readyz").status_code == 200:
                    return time.perf_counter() - start
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
    raise RuntimeError(f"the service at {url} did not become ready (exit status {server.poll()})")


def default_model(url: str) -> tuple[physics.Layout, physics.Domain]:
    """The layout and domain of the service's default bundle, as /v1/models tells them."""
    info = next(m for m in httpx.get(f"{url}/v1/models").json()["models"] if m["default"])
    return physics.Layout.from_dict(info["layout"]), physics.Domain.from_dict(info["domain"])


def post_script(folder: Path, name: str, body: dict) -> Path:
    """A wrk script that POSTs `body` as JSON (numpy arrays included); it and its body are written under `folder`."""
    data = folder / f"{name}.json"
    data.write_bytes(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY))
    script = folder / f"{name}.lua"
    script.write_text(POST_FILE_SCRIPT.format(body=data))
    return script


def wrk(url: str, duration: int, connections: int, script: Path | None = None, threads: int = 2) -> dict:
    cmd = ["wrk", f"-t{threads}", f"-c{connections}", f"-d{duration}s", "--latency", "--timeout", "10s"]
    if script:
        cmd += ["-s", str(script)]
    out = subprocess.run(cmd + [url], capture_output=True, text=True, check=True).stdout
    return parse_wrk(out)


def parse_wrk(output: str) -> dict:
    def seconds(text: str) -> float:
        value, unit = re.match(r"([\d.]+)(us|ms|s)", text).groups()
        return float(value) * {"us": 1e-6, "ms": 1e-3, "s": 1.0}[unit]

    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", output).group(1))
    total = int(re.search(r"(\d+) requests in", output).group(1))
    pct = {p: seconds(v) for p, v in re.findall(r"^\s+(50|90|99)%\s+(\S+)", output, flags=re.M)}
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", output)
    socket_errors = re.search(r"Socket errors: (.*)", output)
    return {
        "rps": rps,
        "requests": total,
        "p50": pct.get("50"),
        "p90": pct.get("90"),
        "p99": pct.get("99"),
        "non_2xx": int(errors.group(1)) if errors else 0,
        "socket_errors": socket_errors.group(1) if socket_errors else "",
    }
