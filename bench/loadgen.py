"""What the bench scripts share: a service on a free port, and wrk to drive it.

wrk (Debian's `wrk` package) is the load generator: a compiled client, so
the figures measure the service, not a Python client.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import orjson

from efiln import physics

ROOT = Path(__file__).resolve().parents[1]

POST_FILE_SCRIPT = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local f = io.open("{body}", "rb")
wrk.body = f:read("*all")
f:close()
"""


def post_script(folder: Path, name: str, body: dict) -> Path:
    """A wrk script that POSTs `body` as JSON (numpy arrays included); it and its body are written under `folder`."""
    data = folder / f"{name}.json"
    data.write_bytes(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY))
    script = folder / f"{name}.lua"
    script.write_text(POST_FILE_SCRIPT.format(body=data))
    return script


def default_model(url: str) -> tuple[physics.Layout, physics.Domain]:
    """The layout and domain of the service's default bundle, as /v1/models tells them."""
    info = next(m for m in httpx.get(f"{url}/v1/models").json()["models"] if m["default"])
    return physics.Layout.from_dict(info["layout"]), physics.Domain.from_dict(info["domain"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, timeout: float = 60) -> float:
    start = time.perf_counter()
    while time.perf_counter() - start < timeout:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return time.perf_counter() - start
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("service did not become ready")


@contextmanager
def serve(env: dict[str, str], port: int | None = None, checkout: Path = ROOT):
    """`efiln serve` (one uvicorn worker) with EFILN_* `env`, running the code
    of `checkout` (this one by default); yields (url, seconds to ready)."""
    if not shutil.which("wrk"):
        sys.exit("wrk not found: apt-get install wrk")
    port = port or free_port()
    url = f"http://127.0.0.1:{port}"
    # PYTHONPATH: that checkout's packages, not the installed ones.
    full_env = {**os.environ, "EFILN_LOG_LEVEL": "warning", **env, "PYTHONPATH": str(checkout)}
    server = subprocess.Popen(
        [sys.executable, "-m", "efiln.cli", "serve", "--port", str(port)], env=full_env, cwd=checkout
    )
    SERVERS[url] = server.pid
    try:
        yield url, wait_ready(url)
    finally:
        SERVERS.pop(url, None)
        server.terminate()
        server.wait(timeout=30)


SERVERS: dict[str, int] = {}  # url -> pid of the service `serve` runs there


def cpu_seconds(url: str) -> tuple[float, float]:
    """CPU seconds the service at `url` has used so far: the whole process, and its main thread (the event
    loop), from /proc (Linux). Unlike throughput, these barely move when a neighbour takes the machine."""
    pid, tick = SERVERS[url], os.sysconf("SC_CLK_TCK")

    def used(stat: str) -> float:
        fields = Path(stat).read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / tick  # utime, stime

    return used(f"/proc/{pid}/stat"), used(f"/proc/{pid}/task/{pid}/stat")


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


def in_checkout(script: str, checkout: Path, *args: str, env: dict[str, str] | None = None):
    """Run the bench `script` as `script --child *args` with `checkout`'s code (PYTHONPATH) in a process of
    its own, and return what it printed last, as JSON: an in-process A/B between checkouts on one machine.
    A folder that is not a checkout is refused (PYTHONPATH would quietly fall back to the installed code)."""
    checkout = checkout.resolve()
    if not (checkout / "efiln" / "__init__.py").is_file():
        raise SystemExit(f"{checkout} is not a checkout of this project")
    full_env = {**os.environ, **(env or {}), "PYTHONPATH": str(checkout)}
    child = subprocess.run(
        [sys.executable, script, "--child", *args], env=full_env, capture_output=True, text=True, check=True
    )
    return orjson.loads(child.stdout.strip().splitlines()[-1])


def wrk(url: str, duration: int, connections: int, script: Path | None = None, threads: int = 2) -> dict:
    cmd = ["wrk", f"-t{threads}", f"-c{connections}", f"-d{duration}s", "--latency", "--timeout", "10s"]
    if script:
        cmd += ["-s", str(script)]
    out = subprocess.run(cmd + [url], capture_output=True, text=True, check=True).stdout
    return parse_wrk(out)
