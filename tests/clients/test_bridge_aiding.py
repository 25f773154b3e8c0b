"""`efiln bridge --aiding`: a pymavlink "autopilot" streams HEARTBEAT, ATTITUDE and VFR_HUD and answers
nothing; the bridge asks it for the messages and posts them as the target's aiding, to a stand-in service
here and, end to end, to the real one with body-frame readings."""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import pytest

from efiln import physics
from efiln.clients import aiding, bridge
from tests.service.conftest import free_port, http, running_service

os.environ["MAVLINK20"] = "1"  # the bridge speaks MAVLink 2
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")
MAV = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[2]
ATTITUDE_DEG = (5.0, -3.0, 123.0)
DEPTH = 42.5
BOOT_AGO_S = 123.456  # the autopilot booted this long before the test: its clock is not the bridge's


class Autopilot:
    """A vehicle hovering at a fixed attitude and depth: HEARTBEAT, ATTITUDE and VFR_HUD at `rate` Hz
    (while `streaming` is set), on a udpin the bridge's udpout reaches; it records what it receives and
    the Unix time of each ATTITUDE it sends, by its time_boot_ms."""

    def __init__(self, attitude_deg=ATTITUDE_DEG, depth: float = DEPTH, rate: float = 20.0) -> None:
        self.port = free_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=1, source_component=1)
        self.attitude = np.radians(attitude_deg)
        self.depth, self.period = depth, 1.0 / rate
        self.boot = time.monotonic() - BOOT_AGO_S
        self.received: list[tuple[float, object]] = []
        self.sent_at: dict[int, float] = {}
        self.streaming, self.done = threading.Event(), threading.Event()
        self.streaming.set()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _send(self) -> None:
        boot_ms = int((time.monotonic() - self.boot) * 1000)
        self.sent_at[boot_ms] = time.time()
        mav = self.conn.mav
        mav.heartbeat_send(MAV.MAV_TYPE_SUBMARINE, MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, MAV.MAV_STATE_ACTIVE)
        mav.attitude_send(boot_ms, *self.attitude, 0.0, 0.0, 0.0)
        mav.vfr_hud_send(0.0, 0.0, int(math.degrees(self.attitude[2])) % 360, 0, -self.depth, 0.0)

    def _run(self) -> None:
        tick = time.monotonic()
        while not self.done.is_set():
            if self.streaming.is_set():
                self._send()
            tick += self.period
            while time.monotonic() < tick:
                message = self.conn.recv_match(blocking=True, timeout=max(0.001, tick - time.monotonic()))
                if message is not None:
                    self.received.append((time.monotonic(), message))

    def requests(self) -> list[tuple[float, object]]:
        """The SET_MESSAGE_INTERVAL commands received, with their arrival (monotonic)."""
        return [
            (t, m)
            for t, m in self.received
            if m.get_type() == "COMMAND_LONG" and m.command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL
        ]

    def close(self) -> None:
        self.done.set()
        self.thread.join(timeout=2)
        self.conn.close()


class StandIn:
    """The service as far as the bridge sees it: no fix for GET .../latest (404), and every aiding POST
    recorded and answered with `status`."""

    def __init__(self, status: int = 201) -> None:
        self.status, self.posts = status, []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (http.server's name)
                self._answer(404, {"error": "no fix"})

            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["content-length"])))
                outer.posts.append((time.time(), self.path, self.headers.get("x-api-key"), body))
                self._answer(outer.status, {"target_id": "auv", "stored": len(body["samples"])})

            def _answer(self, code: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(code)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", free_port()), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def samples(self) -> list[dict]:
        return [s for _, _, _, body in self.posts for s in body["samples"]]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class Bridge:
    """`bridge.run` with aiding in a thread (what `efiln bridge --aiding` runs), stopped on close."""

    def __init__(self, url: str, autopilot: Autopilot, opts: aiding.AidingOptions, key: str | None = None) -> None:
        self.stop, self.error = threading.Event(), None
        endpoint = f"udpout:127.0.0.1:{autopilot.port}"
        kwargs = dict(url=url, target="auv", key=key, mavlink=endpoint, aiding=opts, stop=self.stop)
        self.thread = threading.Thread(target=self._run, kwargs=kwargs, daemon=True)
        self.thread.start()

    def _run(self, **kwargs) -> None:
        try:
            bridge.run(**kwargs)
        except BaseException as exc:  # the test asserts there was none
            self.error = exc

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        assert not self.thread.is_alive() and self.error is None, self.error


def wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"not within {timeout} s: {what}"
        time.sleep(0.02)


@pytest.fixture
def autopilot():
    a = Autopilot()
    yield a
    a.close()


@pytest.fixture
def stand_in():
    s = StandIn()
    yield s
    s.close()


def test_the_bridge_asks_for_attitude_and_depth_and_posts_them_as_aiding(autopilot, stand_in):
    opts = aiding.AidingOptions(attitude_std=[0.5, 0.5, 3.0], depth_std=0.02)
    started = time.time()
    run = Bridge(stand_in.url, autopilot, opts, key="write-key")
    try:
        wait_until(lambda: len(stand_in.posts) >= 6, 5, "six aiding batches")
    finally:
        run.close()
    asked = {round(m.param1): m for _, m in autopilot.requests()}
    assert set(asked) == {30, 74}  # ATTITUDE and VFR_HUD, each asked once: they kept arriving
    for m in asked.values():
        assert 0 < m.param2 <= 100_000 and (m.target_system, m.target_component) == (1, 1)  # >= 10 Hz, in us
    assert len(autopilot.requests()) == 2
    assert any(m.get_type() == "GPS_INPUT" for _, m in autopilot.received)  # the bridge's own output goes on
    assert {(path, key) for _, path, key, _ in stand_in.posts} == {("/v1/targets/auv/aiding", "write-key")}
    posted_at = [t for t, *_ in stand_in.posts]
    assert np.median(np.diff(posted_at)) == pytest.approx(aiding.POST_S, abs=0.05)  # batched
    samples = stand_in.samples()
    attitudes = [s for s in samples if "attitude" in s]
    depths = [s for s in samples if "depth" in s]
    assert len(attitudes) + len(depths) == len(samples) and len(attitudes) >= 10 and len(depths) >= 10
    for s in attitudes:
        assert set(s) == {"t", "attitude", "attitude_std"} and s["attitude_std"] == [0.5, 0.5, 3.0]
        assert s["attitude"] == pytest.approx(ATTITUDE_DEG, abs=1e-4)  # float32 radians on the wire
    for s in depths:
        assert set(s) == {"t", "depth", "depth_std"} and s["depth_std"] == 0.02
        assert s["depth"] == pytest.approx(DEPTH, abs=1e-5)
        assert started <= s["t"] <= time.time()  # VFR_HUD has no time: its receive time
    # ATTITUDE's time_boot_ms mapped onto the bridge's clock: each t is within a few ms of when it was sent
    sent = sorted(autopilot.sent_at.items())
    times = np.array([s["t"] for s in attitudes])
    assert np.all(np.diff(times) > 0)
    nearest = np.array([min(sent, key=lambda bs, t=t: abs(bs[1] - t))[1] for t in times])
    assert np.max(np.abs(times - nearest)) <= 0.02, np.max(np.abs(times - nearest))


def test_a_silent_autopilot_is_asked_again_and_its_messages_picked_up(autopilot, stand_in, monkeypatch, caplog):
    monkeypatch.setattr(aiding, "SILENT_S", 0.6)
    with caplog.at_level("INFO", logger="efiln.bridge"):
        run = Bridge(stand_in.url, autopilot, aiding.AidingOptions(depth=False))
        try:
            wait_until(lambda: len(stand_in.samples()) >= 5, 5, "attitude samples")
            autopilot.streaming.clear()  # the autopilot reboots, say: it streams nothing
            wait_until(lambda: len(autopilot.requests()) >= 2, 3, "a second request")
            silent_from = len(stand_in.samples())
            autopilot.streaming.set()
            wait_until(lambda: len(stand_in.samples()) >= silent_from + 5, 3, "attitude again")
        finally:
            run.close()
    asked = [round(m.param1) for _, m in autopilot.requests()]
    assert set(asked) == {30} and asked.count(30) >= 2  # attitude only: --no-aiding-depth
    assert all("depth" not in s and "attitude_std" not in s for s in stand_in.samples())
    lines = [r.getMessage() for r in caplog.records]
    assert sum("asking again" in line for line in lines) == 1, lines  # logged once, however long the silence
    assert sum("ATTITUDE arriving" in line for line in lines) == 2, lines


def test_samples_wait_for_a_service_that_is_down_and_a_refused_batch_is_dropped(caplog):
    port = free_port()
    poster = aiding.Poster(f"http://127.0.0.1:{port}", "auv", None)
    now = time.time()
    with caplog.at_level("INFO", logger="efiln.bridge"):
        for t in (now - aiding.KEEP_S - 1, now - aiding.KEEP_S + 1, now):
            poster.add({"t": t, "attitude": [0, 0, 0]})
        poster.post(now)
        poster.post(now)
        assert [s["t"] for s in poster.pending] == [now - aiding.KEEP_S + 1, now]  # the oldest too old: dropped
        stand_in = StandIn()
        try:
            poster.client.close()
            poster.client = httpx.Client(base_url=stand_in.url)
            poster.post(now)
            assert poster.pending == [] and poster.posted == 2 and len(stand_in.samples()) == 2
            stand_in.status = 422
            poster.add({"t": now, "depth": 3.0})
            poster.post(now)
            assert poster.pending == [] and poster.posted == 2  # refused: not kept, it would be refused again
        finally:
            stand_in.close()
            poster.close()
    states = [r.getMessage() for r in caplog.records if r.name == "efiln.bridge"]
    assert len(states) == 3 and "unreachable" in states[0] and states[1] == "aiding: posting", states
    assert "refused" in states[2] and "422" in states[2]


CLI = [sys.executable, "-m", "efiln.cli"]


def test_efiln_bridge_aiding_on_the_command_line(autopilot, stand_in):
    endpoint = f"udpout:127.0.0.1:{autopilot.port}"
    options = ["--aiding", "--aiding-rate", "12.5", "--attitude-std", "0.5,0.5,3", "--no-aiding-depth"]
    command = [*CLI, "bridge", "--url", stand_in.url, "--target", "auv", "--mavlink", endpoint, *options]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: len(stand_in.samples()) >= 5, 10, "aiding posted")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert [(round(m.param1), m.param2) for _, m in autopilot.requests()] == [(30, 80_000)]
    for s in stand_in.samples():
        assert set(s) == {"t", "attitude", "attitude_std"} and s["attitude_std"] == [0.5, 0.5, 3.0]
        assert s["attitude"] == pytest.approx(ATTITUDE_DEG, abs=1e-4)
    assert "aiding: ATTITUDE arriving" in err and "aiding: posting" in err, err


def test_messages_become_samples():
    opts = aiding.AidingOptions(water_density=1025.0, surface_pressure=1010.0, attitude_message="ATTITUDE_QUATERNION")
    assert opts.messages == ["ATTITUDE_QUATERNION", "SCALED_PRESSURE2"]
    clock = aiding.BootClock()
    press = 1010.0 + 1025.0 * 9.80665 * 12.0 / 100.0  # hPa at 12 m
    item = aiding.sample(MAV.MAVLink_scaled_pressure2_message(5000, press, 0.0, 1500, 0), 1000.0, clock, opts)
    assert item == {"t": pytest.approx(1000.0), "depth": pytest.approx(12.0, abs=1e-9)}
    q = [0.9, 0.1, -0.2, 0.3]
    item = aiding.sample(MAV.MAVLink_attitude_quaternion_message(5050, *q, 0, 0, 0, [0] * 4), 1000.06, clock, opts)
    assert item == {"t": pytest.approx(1000.05), "attitude_q": q}  # the boot clock's spacing, not the arrival's
    zero = MAV.MAVLink_attitude_quaternion_message(5100, 0, 0, 0, 0, 0, 0, 0, [0] * 4)
    assert aiding.sample(zero, 1000.1, clock, opts) is None  # the service would refuse the whole batch
    nan = MAV.MAVLink_attitude_message(5100, math.nan, 0, 0, 0, 0, 0)
    assert aiding.sample(nan, 1000.1, clock, aiding.AidingOptions()) is None
    request = aiding.interval_request("SCALED_PRESSURE2", 12.5, (3, 1))
    assert (request["param1"], request["param2"], request["target_system"]) == (137, 80_000, 3)


def test_the_boot_clock_keeps_the_autopilots_spacing():
    clock = aiding.BootClock(window_s=2.0)
    rng = np.random.default_rng(3)
    boot = np.arange(0, 5, 0.05)
    received = 1e9 + boot + 0.002 + rng.exponential(0.01, len(boot))  # the link's latency, jittered
    t = np.array([clock.unix(round(b * 1000), r) for b, r in zip(boot, received, strict=True)])
    assert np.all(t <= received) and np.all(np.diff(t) > 0)
    assert np.max(np.abs(t[40:] - (1e9 + boot[40:] + 0.002))) <= 0.003  # the least latency, not the jitter
    after = clock.unix(1000, 1e9 + 10.0)  # rebooted: the boot clock went back; the map starts afresh
    assert after == pytest.approx(1e9 + 10.0)


def test_the_command_line_options():
    assert aiding.from_cli({"aiding": False, "aiding_rate": 10.0}) is None
    given = {"aiding": True, "aiding_rate": 20.0, "attitude_std": "0.5,0.5,3", "water_density": None}
    kwargs = {**given, "surface_pressure": 1013.25, "depth_std": None, "no_aiding_depth": False, "url": "u"}
    opts = aiding.from_cli(kwargs)
    assert kwargs == {"url": "u"}  # the bridge's own options are left
    assert opts == aiding.AidingOptions(rate=20.0, attitude_std=[0.5, 0.5, 3.0])
    assert opts.messages == ["ATTITUDE", "VFR_HUD"]
    assert aiding.from_cli({"aiding": True, "attitude_std": "2"}).attitude_std == 2.0
    for bad in ({"attitude_std": "1,2"}, {"aiding_rate": 0.0}, {"water_density": -1.0}):
        with pytest.raises(ValueError):
            aiding.from_cli({"aiding": True, **bad})
    with pytest.raises(ValueError, match="--mavlink"):
        bridge.run("http://127.0.0.1:1", "auv", nmea="udp:127.0.0.1:9", aiding=aiding.AidingOptions())


SITE = {"EFILN_SITE_ORIGIN": "-33.86,151.21,120", "EFILN_SITE_HEADING_DEG": "30", "EFILN_API_KEYS": "write-key"}
TRUTH = np.array([40.0, 30.0, 70.0])  # local, m: at the site's depth 120 m, z 70 is 50 m below the surface
HOVER_DEPTH = 120.0 - TRUTH[2]


def body_field(attitude_deg) -> list[float]:
    """The field at TRUTH as the hovering vehicle's sensor reads it: R^T E_layout."""
    from efiln.attitude import Attitude

    e_layout = physics.field(physics.paper_layout(), TRUTH[None, :])[0]
    rotation = Attitude.from_degrees(np.array([attitude_deg]), 0.0, heading_deg=30.0).rotation()[0]
    return (rotation.T @ e_layout).tolist()


def stored(url: str) -> list[dict]:
    return http.get(f"{url}/v1/targets/auv/track", params={"kind": "raw"}).json()["fixes"]


def test_end_to_end_body_frame_readings_of_a_hovering_vehicle_take_the_bridges_aiding(models_dir, tmp_path):
    """The bridge against a running service and the autopilot of a hovering vehicle: readings posted with
    only t, field and "frame": "body" are stored at the truth; with the autopilot silent, refused."""
    autopilot = Autopilot(ATTITUDE_DEG, HOVER_DEPTH)
    key = {"X-API-Key": "write-key"}
    field = body_field(ATTITUDE_DEG)
    try:
        with running_service(models_dir, tmp_path, **SITE) as (url, _):
            run = Bridge(url, autopilot, aiding.AidingOptions(attitude_std=0.0, depth_std=0.01), key="write-key")
            try:
                aided = lambda: http.get(f"{url}/v1/targets/auv/aiding").json().get("samples")  # noqa: E731
                wait_until(aided, 10, "the bridge's aiding stored")
                for _ in range(5):  # the sensor driver posts as it reads, 5 Hz
                    reading = {"t": time.time(), "field": field, "frame": "body"}
                    r = http.post(f"{url}/v1/targets/auv/fixes", json={"readings": [reading], "noise": 0}, headers=key)
                    assert r.status_code == 201, r.text
                    time.sleep(0.2)
                fixes = stored(url)
                assert len(fixes) == 5
                np.testing.assert_allclose([f["position"] for f in fixes], np.tile(TRUTH, (5, 1)), atol=1e-3, rtol=0)
                # the autopilot goes silent: a reading past the aiding's reach is refused, nothing stored
                autopilot.streaming.clear()
                time.sleep(1.0)
                reading = {"t": time.time(), "field": field, "frame": "body"}
                r = http.post(f"{url}/v1/targets/auv/fixes", json={"readings": [reading], "noise": 0}, headers=key)
                assert 400 <= r.status_code < 500 and "'readings' item 0" in r.text and "aiding" in r.text, r.text
                assert len(stored(url)) == 5
            finally:
                run.close()
    finally:
        autopilot.close()
    asked = {round(m.param1): m.param2 for _, m in autopilot.requests()}
    assert set(asked) == {30, 74} and max(asked.values()) <= 100_000
