"""The compose deployment, built and run for real with podman: a smoke test.

    deploy/podman-setup.sh && python deploy/smoke.py

Builds the stand-in base images (deploy/standins/build.sh, cached by name), the
serving and trainer images, then starts docker-compose.yml unchanged (copied
byte for byte into a scratch folder beside a `.env` of test secrets, so a
developer's own .env is never touched) with podman-compose, and checks through
http://localhost:8000:

- compose refuses to start while a secret is missing;
- the serving image alone (read-only, as compose runs it): seconds from `podman run` to /readyz 200;
- /readyz 200 through :8000 with the store up (seconds from `up`, polled every 0.1 s), then every
  healthcheck passing; an exact localize of a known point;
- ingest needs the key, and with it stores a track that every replica serves;
- a target's live stream through :8000: every fix posted arrives unbuffered
  (deploy/stream_check.py);
- the v2 protocol over gRPC through :8001: ready, an exact localize
  (deploy/grpc_check.py);
- one replica killed: 100 requests in a row through :8000, all 200;
- the trainer profile trains a tiny bundle; after `kill -s HUP api` every
  replica lists it;
- `down` then `up` keeps the tracks; `down -v` leaves nothing behind.

Prints build time, time to ready, the serving image's size over its base and
the trainer image's size. Needs root, podman (runc), podman-compose >= 1.6,
debootstrap, the package indexes, and ports 8000 and 8001 free. Environment:
SMOKE_TORCH_INDEX_URL (the trainer's TORCH_INDEX_URL; default empty: the
default index plus pip's find-links folder, mounted into the build),
SMOKE_KEEP=1 (leave the deployment up at the end).
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from efiln import physics

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script: its sibling stream_check
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # ... and the repository's bench/
import grpc_check  # noqa: E402
import stream_check  # noqa: E402

from bench.loadgen import free_port  # noqa: E402
from bench.loadgen import wait_ready as wait_until_ready  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "efilnsmoke"
BASE = "http://localhost:8000"
SERVE_IMAGE, TRAINER_IMAGE, PYTHON_IMAGE = "efiln:latest", "efiln-trainer:latest", "python:3.11-slim"
API_KEY, ADMIN_KEY = "smoke-ingest-" + secrets.token_hex(8), "smoke-admin-" + secrets.token_hex(8)
TRUTH = np.array([[30.0, 40.0, 70.0], [55.5, 20.25, 90.0]])  # inside the paper layout's domain
TARGET = "smoke-auv-1"


class SmokeFailure(AssertionError):
    pass


def check(condition: bool, what: str) -> None:
    if not condition:
        raise SmokeFailure(what)
    print(f"  ok  {what}", flush=True)


def sh(*cmd: str, check_rc: bool = True, quiet: bool = False, timeout: float = 1800) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if check_rc and done.returncode != 0:
        raise SmokeFailure(f"{' '.join(cmd)} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    if not quiet and done.returncode == 0 and os.environ.get("SMOKE_VERBOSE"):
        print(done.stdout[-2000:], done.stderr[-2000:])
    return done


def podman_compose() -> list[str]:
    exe = os.environ.get("PODMAN_COMPOSE") or shutil.which("podman-compose")
    if not exe:
        raise SmokeFailure("podman-compose not found (deploy/podman-setup.sh installs it)")
    version = sh(exe, "--version").stdout.split()
    v = tuple(int(x) for x in version[version.index("podman-compose") + 2].split(".")[:2])
    if v < (1, 6):
        raise SmokeFailure(f"podman-compose >= 1.6 needed, found {'.'.join(map(str, v))}")
    return [exe]


class Deployment:
    def __init__(self, work: Path, compose: list[str]):
        self.work, self.compose = work, compose

    def run(self, *args: str, profile: str | None = None, **kw) -> subprocess.CompletedProcess:
        prefix = ["--profile", profile] if profile else []
        return sh(*self.compose, *prefix, "-p", PROJECT, "-f", str(self.work / "docker-compose.yml"), *args, **kw)

    def listed(self, service: str | None = None, running: bool = True) -> list[dict]:
        """`podman ps`'s rows of the project's containers (of `service`; only the running ones)."""
        out = sh("podman", "ps", "-a", "--filter", f"label=io.podman.compose.project={PROJECT}", "--format", "json")
        return [
            row
            for row in json.loads(out.stdout or "[]")
            if (service is None or row["Labels"].get("com.docker.compose.service") == service)
            and (not running or row["State"] == "running")
        ]

    def containers(self, service: str | None = None, running: bool = True) -> list[str]:
        return sorted(row["Names"][0] for row in self.listed(service, running))

    def replicas(self) -> list[str]:
        return self.containers("api")

    def healthcheck_interval_s(self, container: str) -> float | None:
        """The interval of the container's healthcheck (its image's or compose's), s; None: it has none."""
        out = sh("podman", "inspect", "--format", "{{json .Config.Healthcheck}}", container, check_rc=False).stdout
        check = json.loads(out.strip() or "null")
        if not check or not check.get("Test") or check["Test"][0] == "NONE":
            return None
        return (check.get("Interval") or 30e9) / 1e9  # nanoseconds; 30 s is podman's and Docker's default

    def healthy(self, name: str) -> bool:
        """Runs the container's healthcheck once: podman ticks them from systemd timers, absent here."""
        return sh("podman", "healthcheck", "run", name, check_rc=False, quiet=True).returncode == 0

    def inside(self, name: str, path: str) -> tuple[int, str]:
        """GET a replica directly, from inside its container (bypassing nginx)."""
        code = (
            "import sys, urllib.request, urllib.error\n"
            "try:\n    r = urllib.request.urlopen(sys.argv[1], timeout=10); print(r.status); print(r.read().decode())\n"
            "except urllib.error.HTTPError as e:\n    print(e.code); print(e.read().decode())\n"
        )
        out = sh("podman", "exec", name, "python", "-c", code, "http://127.0.0.1:8000" + path).stdout
        status, _, body = out.partition("\n")
        return int(status), body


def ticker(dep: Deployment, stop: threading.Event) -> None:
    """Keeps healthchecks ticking as podman's systemd timers would (absent here), so health states are
    current: each running container's own check (none: nginx's) every interval it states, the first one
    interval after it started. Not every check every few seconds: a replica's check is a Python process
    in its container, which run while the replicas start would slow the start being timed."""
    due: dict[str, float] = {}  # container id -> when its next check is due
    every: dict[str, float | None] = {}  # container id -> its healthcheck's interval, s (None: no check)
    running: list[tuple[str, str]] = []
    last_listed = -math.inf
    while not stop.wait(0.25):
        now = time.monotonic()
        if now - last_listed >= 1:  # a container started since is found within a second
            running, last_listed = [(row["Id"], row["Names"][0]) for row in dep.listed()], now
        for cid, name in running:
            if cid not in every:
                every[cid] = dep.healthcheck_interval_s(cid)
                due[cid] = now + (every[cid] or 0)
            interval = every[cid]
            if interval is not None and now >= due[cid]:
                dep.healthy(name)
                due[cid] = time.monotonic() + interval


def wait_ready(dep: Deployment, client: httpx.Client, replicas: int = 2, timeout: float = 300) -> float:
    """Seconds until /readyz answers 200 through :8000 with the store up, polled every 0.1 s (as the benches
    poll a server); then, untimed, until PostgreSQL's and every replica's healthcheck passes."""
    start, last, ready = time.monotonic(), "nothing yet", None
    while ready is None and time.monotonic() - start < timeout:
        try:
            r = client.get(BASE + "/readyz", timeout=2)
            last = f"{r.status_code} {r.text[:200]}"
            if r.status_code == 200 and r.json()["store"] == "up":
                ready = time.monotonic() - start
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0 if ready is not None else 0.1)
    while ready is not None and time.monotonic() - start < timeout:
        health = {name: dep.healthy(name) for name in dep.containers("postgres") + dep.replicas()}
        if len(health) > replicas and all(health.values()):
            return ready
        last = f"/readyz 200 after {ready:.1f} s, then healthchecks {health}"
        time.sleep(1)
    for name in dep.containers(running=False):
        logs = sh("podman", "logs", "--tail", "15", name, check_rc=False)
        check_out = sh("podman", "healthcheck", "run", name, check_rc=False, quiet=True)
        print(f"--- {name}: healthcheck {check_out.returncode} {check_out.stdout.strip()} {check_out.stderr.strip()}")
        print(logs.stdout[-2500:] + logs.stderr[-2500:], file=sys.stderr)
    raise SmokeFailure(f"not ready after {timeout:.0f} s: {last}")


def image_mb(name: str) -> float:
    return int(sh("podman", "image", "inspect", "--format", "{{.Size}}", name).stdout.strip()) / 1e6


def pip_find_links() -> str | None:
    found = os.environ.get("PIP_FIND_LINKS")
    if not found:
        done = sh(sys.executable, "-m", "pip", "config", "get", "global.find-links", check_rc=False, quiet=True)
        found = done.stdout.strip() if done.returncode == 0 else None
    return found if found and Path(found).is_dir() else None


def build() -> dict[str, float]:
    times: dict[str, float] = {}
    t0 = time.monotonic()
    sh(str(ROOT / "deploy/standins/build.sh"))
    times["standins_s"] = time.monotonic() - t0
    t0 = time.monotonic()
    # --format docker keeps HEALTHCHECK (the OCI format has no place for it)
    sh("podman", "build", "--format", "docker", "--network", "host", "-t", SERVE_IMAGE, str(ROOT))
    times["build_serve_s"] = time.monotonic() - t0
    t0 = time.monotonic()
    args = ["--build-arg", "TORCH_INDEX_URL=" + os.environ.get("SMOKE_TORCH_INDEX_URL", "")]
    if links := pip_find_links():
        args += ["--build-arg", f"PIP_FIND_LINKS={links}", "-v", f"{links}:{links}:ro"]
    sh("podman", "build", "--format", "docker", "--network", "host", "--target", "trainer", *args,
       "-t", TRAINER_IMAGE, str(ROOT))  # fmt: skip
    times["build_trainer_s"] = time.monotonic() - t0
    return times


def scratch(work: Path, env: dict[str, str]) -> None:
    """docker-compose.yml byte for byte, what it mounts, and a .env."""
    shutil.copy2(ROOT / "docker-compose.yml", work / "docker-compose.yml")
    shutil.copytree(ROOT / "deploy/nginx", work / "deploy/nginx")
    (work / ".env").write_text("".join(f"{k}={v}\n" for k, v in env.items()))


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def smoke() -> dict[str, float]:
    compose = podman_compose()
    for port in (8000, 8001):
        if not port_free(port):
            raise SmokeFailure(f"port {port} is taken: the deployment publishes it")
    figures = build()
    figures["serve_mb_over_base"] = image_mb(SERVE_IMAGE) - image_mb(PYTHON_IMAGE)
    figures["trainer_mb"] = image_mb(TRAINER_IMAGE)
    print("images: " + ", ".join(f"{k} {v:.0f}" for k, v in figures.items()), flush=True)
    check(
        sh("podman", "run", "--rm", SERVE_IMAGE, "python", "-c", "import torch", check_rc=False).returncode != 0,
        "the serving image has no torch",
    )

    with tempfile.TemporaryDirectory(prefix="efiln-smoke-") as tmp:
        work = Path(tmp)
        dep = Deployment(work, compose)
        scratch(work, {"POSTGRES_PASSWORD": "", "EFILN_API_KEYS": API_KEY, "EFILN_ADMIN_KEYS": ADMIN_KEY})
        refused = dep.run("config", check_rc=False)
        check(
            refused.returncode != 0 and "POSTGRES_PASSWORD" in refused.stdout + refused.stderr,
            "compose refuses to start without POSTGRES_PASSWORD",
        )
        env = {
            "POSTGRES_PASSWORD": "smoke-" + secrets.token_hex(12),
            "EFILN_API_KEYS": API_KEY,
            "EFILN_ADMIN_KEYS": ADMIN_KEY,
            "EFILN_PROTECT_READS": "false",
        }
        (work / ".env").write_text("".join(f"{k}={v}\n" for k, v in env.items()))
        dep.run("down", "-v", check_rc=False)  # what an interrupted run left
        volumes_before = set(sh("podman", "volume", "ls", "-q").stdout.split())
        stop = threading.Event()
        threading.Thread(target=ticker, args=(dep, stop), daemon=True).start()
        client = httpx.Client(timeout=30)
        try:
            figures |= checks(dep, client)
        except BaseException:
            stop.set()
            cleanup(dep, volumes_before, strict=False)
            raise
        stop.set()
        cleanup(dep, volumes_before, strict=True)
    return figures


def cleanup(dep: Deployment, volumes_before: set[str], strict: bool) -> None:
    if os.environ.get("SMOKE_KEEP"):
        kept = Path("/tmp") / PROJECT
        shutil.copytree(dep.work, kept, dirs_exist_ok=True)
        remove = f"{' '.join(dep.compose)} -p {PROJECT} -f {kept}/docker-compose.yml down -v"
        print(f"SMOKE_KEEP: left up; to remove: {remove}")
        return
    dep.run("down", "-v", check_rc=False)
    left = set(sh("podman", "volume", "ls", "-q").stdout.split()) - volumes_before
    if strict:
        check(not dep.containers(running=False) and not left, f"down -v leaves nothing behind {sorted(left) or ''}")


def alone_ready_s(timeout: float = 120) -> float:
    """The serving image by itself, as compose runs it (read-only, tmpfs /tmp and /data; SQLite): seconds from
    `podman run` to /readyz 200, polled every 0.1 s from the host (bench.loadgen.wait_ready, as the benches
    time `efiln serve`). Its compiled loops come from the cache warmed at build, so nothing compiles."""
    port = free_port()
    name = f"{PROJECT}-alone"
    command = ["podman", "run", "--rm", "--name", name, "--read-only", "--tmpfs", "/tmp", "--tmpfs", "/data"]
    container = subprocess.Popen(
        [*command, "-p", f"127.0.0.1:{port}:8000", SERVE_IMAGE], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        return wait_until_ready(f"http://127.0.0.1:{port}", container, timeout)
    except RuntimeError as exc:
        raise SmokeFailure(f"the serving image alone: {exc}") from None
    finally:
        sh("podman", "rm", "-f", "-v", name, check_rc=False, quiet=True)  # -v: the image's anonymous volumes too
        container.wait(timeout=60)


def up_until_ready(dep: Deployment, client: httpx.Client) -> tuple[float, float]:
    """`up -d`, then `wait_ready`: seconds from `up`'s return to /readyz 200, and from `up` itself (its
    containers' creation included) to the same moment; the healthchecks waited for after it are not timed."""
    t0 = time.monotonic()
    dep.run("up", "-d", "--no-build")
    up = time.monotonic() - t0
    ready = wait_ready(dep, client)
    return ready, up + ready


def checks(dep: Deployment, client: httpx.Client) -> dict[str, float]:
    figures: dict[str, float] = {}
    figures["alone_ready_s"] = alone_ready_s()
    check(True, f"the serving image alone: /readyz 200 {figures['alone_ready_s']:.1f} s after `podman run`")
    t0 = time.monotonic()
    figures["ready_s"], figures["up_s"] = up_until_ready(dep, client)
    check(True, f"/readyz 200 through :8000, store up, {len(dep.replicas())} replicas healthy")

    fields = physics.field(physics.paper_layout(), TRUTH).tolist()
    r = client.post(BASE + "/v1/localize", json={"fields": fields})
    error = np.abs(np.array(r.json()["positions"]) - TRUTH).max() if r.status_code == 200 else np.inf
    check(error < 1e-6, f"exact localize: the points back to {error:.1e} m")

    path = np.linspace([30.0, 40.0, 70.0], [34.0, 43.0, 70.0], 5)
    body = {
        "readings": [
            {"t": 1000.0 + i, "field": f} for i, f in enumerate(physics.field(physics.paper_layout(), path).tolist())
        ]
    }
    url = f"{BASE}/v1/targets/{TARGET}/fixes"
    check(client.post(url, json=body).status_code == 401, "ingest without the key: 401")
    r = client.post(url, json=body, headers={"X-API-Key": API_KEY})
    check(r.status_code == 201 and len(r.json()["fixes"]) == 5, "ingest with the key: 201, 5 fixes stored")

    # The replicas migrated the empty database at start, once, under the migration lock.
    revision = sh("podman", "exec", dep.replicas()[0], "efiln", "db", "current").stdout.strip()
    check(revision.startswith("store at revision 0") and "(head " in revision, f"migrated: {revision}")
    revision_at, head = revision.split("revision ")[1].split(" (head ")
    check(revision_at == head.rstrip(")"), "the store is at the newest revision")

    track_path = f"/v1/targets/{TARGET}/track?kind=raw"
    tracks = {name: dep.inside(name, track_path) for name in dep.replicas()}
    bodies = {json.dumps(json.loads(body)["fixes"], sort_keys=True) for status, body in tracks.values()}
    check(
        all(status == 200 for status, _ in tracks.values()) and len(bodies) == 1 and len(tracks) >= 2,
        f"the same stored track from every replica ({', '.join(tracks)})",
    )
    stored = json.loads(bodies.pop())
    figures |= stream_check.check(BASE, API_KEY)
    check(True, f"the stream through :8000: every fix, 201 -> event p95 {figures['stream_p95_ms']:.0f} ms")
    figures |= grpc_check.check("localhost:8001")
    check(True, f"v2 over gRPC through :8001: ready, an exact localize to {figures['grpc_error_m']:.0e} m")

    victim = dep.replicas()[0]
    sh("podman", "kill", victim)
    codes = []
    t1 = time.monotonic()
    for i in range(100):
        if i % 2:
            r = client.post(BASE + "/v1/localize", json={"fields": fields[:1]})
        else:
            r = client.get(BASE + track_path)
        codes.append(r.status_code)
    failed = [(i, c) for i, c in enumerate(codes) if c != 200]
    if failed:
        proxy = dep.containers("proxy")[0]
        print(sh("podman", "logs", "--tail", "30", proxy, check_rc=False).stderr[-4000:], file=sys.stderr)
    check(
        not failed,
        f"{victim} killed: 100 requests through :8000 in {time.monotonic() - t1:.1f} s, all 200 (failed: {failed})",
    )
    figures["kill_100_requests_s"] = time.monotonic() - t1
    deadline = time.monotonic() + 20
    while victim not in dep.replicas() and time.monotonic() < deadline:
        time.sleep(1)
    if victim in dep.replicas():
        print(f"  ..  {victim} restarted by its restart policy", flush=True)
    else:
        print(f"  ..  {victim} not restarted by podman (no restart after kill here): starting it", flush=True)
        sh("podman", "start", victim)
    wait_ready(dep, client)

    trained = dep.run(
        "run", "--rm", "trainer",
        "efiln", "train", "--preset", "cpu", "--step", "20", "--adam-steps", "5", "--lbfgs-iters", "0",
        "--no-evaluate", "--quiet", "--name", "smoke", "--out", "/app/models",
        profile="train",
    )  # fmt: skip
    wrote = "bundle written" in trained.stdout + trained.stderr
    check(wrote, "the trainer profile wrote a bundle into the models volume")
    dep.run("kill", "-s", "HUP", "api")
    deadline, listed = time.monotonic() + 30, {}
    while time.monotonic() < deadline:
        listed = {n: "smoke" in dep.inside(n, "/v1/models")[1] for n in dep.replicas()}
        if listed and all(listed.values()):
            break
        time.sleep(1)
    check(len(listed) >= 2 and all(listed.values()), f"after SIGHUP every replica lists the bundle ({listed})")

    dep.run("down")
    figures["ready_again_s"], figures["up_again_s"] = up_until_ready(dep, client)
    r = client.get(BASE + track_path)
    check(r.status_code == 200 and r.json()["fixes"] == stored, "down then up keeps the tracks")
    figures["checks_s"] = time.monotonic() - t0
    return figures


def main() -> int:
    t0 = time.monotonic()
    try:
        figures = smoke()
    except SmokeFailure as exc:
        print(f"SMOKE FAILED: {exc}", file=sys.stderr)
        return 1
    print(
        f"smoke passed in {time.monotonic() - t0:.0f} s: "
        f"build {figures['build_serve_s'] + figures['build_trainer_s']:.0f} s "
        f"(stand-ins {figures['standins_s']:.0f} s, serving {figures['build_serve_s']:.0f} s, "
        f"trainer {figures['build_trainer_s']:.0f} s), "
        f"ready {figures['ready_s']:.1f} s after up returned, {figures['up_s']:.1f} s from up (again after "
        f"down: {figures['ready_again_s']:.1f} s, {figures['up_again_s']:.1f} s; the serving image alone "
        f"{figures['alone_ready_s']:.1f} s after podman run), "
        f"stream 201 -> event p95 {figures['stream_p95_ms']:.0f} ms (max {figures['stream_max_ms']:.0f}), "
        f"serving image {figures['serve_mb_over_base']:.0f} MB over {PYTHON_IMAGE}, "
        f"trainer image {figures['trainer_mb']:.0f} MB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
