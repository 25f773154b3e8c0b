"""`efiln bridge` against a real running service, received by clients nobody here wrote:
pymavlink for MAVLink, pynmea2 for NMEA 0183."""

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pynmea2
import pytest

from efiln import physics
from efiln.clients import bridge, mavlink, nmea, outputs
from tests.service.conftest import free_port, http, running_service

os.environ["MAVLINK20"] = "1"  # the bridge speaks MAVLink 2; the receiver must parse it
from pymavlink import mavutil  # noqa: E402

SITE = {"EFILN_SITE_ORIGIN": "-33.86,151.21,120", "EFILN_SITE_HEADING_DEG": "30"}
HEADING = 30.0
FIELD = physics.field(physics.paper_layout(), np.array([[40.0, 30.0, 70.0]]))[0].tolist()
RATE, STALE_S = 4.0, 1.0


def report(url: str, target: str = "auv", n: int = 1) -> float:
    """The vehicle posts n readings ending now; returns the newest t."""
    now = time.time()
    readings = [{"t": now - 0.05 * (n - 1 - i), "field": FIELD} for i in range(n)]
    http.post(f"{url}/v1/targets/{target}/fixes", json={"readings": readings, "noise": 0.01}).raise_for_status()
    return now


def report_until_fixed(url: str, receiver: "Receiver", timeout: float = 10.0) -> None:
    """The vehicle reports every tick until the bridge sends a fix: a loaded machine can take longer than
    STALE_S to start the bridge, so readings sent before it started may be stale by its first poll."""
    since, deadline = time.monotonic(), time.monotonic() + timeout
    while not any(m.fix_type == 3 for _, m in receiver.gps(since)):
        assert time.monotonic() < deadline, f"no fix sent within {timeout} s"
        report(url)
        time.sleep(1 / RATE)


class Receiver:
    """Collects every MAVLink message and NMEA sentence, each with its arrival time."""

    def __init__(self) -> None:
        self.mav_port, self.nmea_port = free_port(), free_port()
        self.mav = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.mav_port}")
        self.nmea = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.nmea.bind(("127.0.0.1", self.nmea_port))
        self.nmea.settimeout(0.02)
        self.messages: list[tuple[float, object]] = []
        self.sentences: list[tuple[float, str]] = []
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.done.is_set():
            message = self.mav.recv_match(blocking=True, timeout=0.02)
            if message is not None:
                self.messages.append((time.monotonic(), message))
            try:
                data = self.nmea.recv(65536).decode("ascii")
                self.sentences += [(time.monotonic(), line) for line in data.splitlines() if line]
            except TimeoutError:
                pass

    def gps(self, since: float = 0.0) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.messages if t >= since and m.get_type() == "GPS_INPUT"]

    def wait_for(self, predicate, timeout: float):
        """The first GPS_INPUT after now that satisfies predicate, with its arrival time."""
        since, deadline = time.monotonic(), time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, m in self.gps(since):
                if predicate(m):
                    return t, m
            time.sleep(0.02)
        raise AssertionError(f"no such GPS_INPUT within {timeout} s")

    def close(self) -> None:
        self.done.set()
        self.thread.join(timeout=2)
        self.mav.close()
        self.nmea.close()


def start_bridge(url: str, receiver: Receiver, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "efiln.cli", "bridge", "--url", url, "--target", "auv"),
            *("--rate", str(RATE), "--stale-s", str(STALE_S)),
            *("--mavlink", f"udpout:127.0.0.1:{receiver.mav_port}", "--nmea", f"udp:127.0.0.1:{receiver.nmea_port}"),
            *extra,
        ],
        stderr=subprocess.PIPE,
        text=True,
    )


def stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    return err


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def test_gps_input_at_the_rate_with_the_fix_geo_going_stale_and_back(models_dir, tmp_path, receiver):
    with running_service(models_dir, tmp_path, **SITE) as (url, _):
        report(url, n=3)
        proc = start_bridge(url, receiver, "--vision")
        try:
            report_until_fixed(url, receiver)
            for _ in range(6):  # the vehicle reports for a while
                time.sleep(0.25)
                last_t = report(url)
            fix = http.get(f"{url}/v1/targets/auv/latest").json()
            assert fix["valid"] and "geo" in fix
            # the next messages carry that fix, to 1e-7 degrees (degE7)
            t_seen, gps = receiver.wait_for(lambda m: m.time_usec == int(fix["t"] * 1e6), timeout=1)
            assert gps.fix_type == 3
            assert abs(gps.lat / 1e7 - fix["geo"]["lat"]) <= 0.5e-7
            assert abs(gps.lon / 1e7 - fix["geo"]["lon"]) <= 0.5e-7
            assert gps.alt == pytest.approx(-fix["geo"]["depth"], abs=1e-4)
            horizontal = math.hypot(*fix["std"][:2])
            assert gps.horiz_accuracy == pytest.approx(horizontal, rel=1e-6) and gps.hdop == pytest.approx(horizontal)
            assert gps.vert_accuracy == pytest.approx(fix["std"][2], rel=1e-6)
            vn, ve, vd = outputs.ned(fix["velocity"], HEADING)
            assert (gps.vn, gps.ve, gps.vd) == pytest.approx((vn, ve, vd), abs=1e-5)
            # the vehicle goes silent: no fix within --stale-s of its last reading (plus one tick)
            t_stale, gps = receiver.wait_for(lambda m: m.fix_type == 0, timeout=STALE_S + 2)
            assert time.time() - (time.monotonic() - t_stale) - last_t <= STALE_S + 1 / RATE + 0.2
            assert gps.horiz_accuracy == 300 and gps.hdop == 65535 and gps.vdop == 65535
            assert gps.lat / 1e7 == pytest.approx(fix["geo"]["lat"], abs=1e-7)  # the last position known
            report(url)  # and reports again
            receiver.wait_for(lambda m: m.fix_type == 3, timeout=1.0)
            err = stop(proc)
        finally:
            if proc.poll() is None:
                proc.kill()
    gps_times = [t for t, _ in receiver.gps()]
    rate = (len(gps_times) - 1) / (gps_times[-1] - gps_times[0])
    assert abs(rate - RATE) <= 0.5, rate
    # one log line per change of state, never a repeat: ... fix, stale, fix again
    states = [line.split(" auv: ")[1] for line in err.splitlines() if " auv: " in line]
    assert all(a != b for a, b in zip(states, states[1:], strict=False)), err
    assert [s.split(" ")[0] for s in states[-3:]] == ["fix", "stale", "fix"], err
    # every NMEA sentence parses, checksum included; the positions are the fix's
    kinds = set()
    for _, line in receiver.sentences:
        sentence = pynmea2.parse(line, check=True)
        kinds.add(sentence.sentence_type)
    assert kinds == {"GGA", "RMC", "TLL"}
    fixed = [pynmea2.parse(line) for _, line in receiver.sentences if line.startswith("$GPGGA") and ",1,10," in line]
    assert fixed and all(s.latitude == pytest.approx(fix["geo"]["lat"], abs=1e-2) for s in fixed)
    near = [s for s in fixed if abs(s.latitude - fix["geo"]["lat"]) < 1e-6]
    assert min(abs(s.latitude - fix["geo"]["lat"]) + abs(s.longitude - fix["geo"]["lon"]) for s in near) <= 2e-7
    # VISION_POSITION_ESTIMATE: local NED from the site's origin, with the covariance
    vision = [m for _, m in receiver.messages if m.get_type() == "VISION_POSITION_ESTIMATE"]
    seen = next(m for m in vision if m.usec == int(fix["t"] * 1e6))
    assert (seen.x, seen.y, seen.z) == pytest.approx(outputs.ned(fix["position"], HEADING), abs=1e-4)
    cov = outputs.ned_covariance(fix, HEADING)
    assert seen.covariance[0] == pytest.approx(cov[0, 0], rel=1e-5)
    assert seen.covariance[1] == pytest.approx(cov[0, 1], rel=1e-4, abs=1e-9)
    assert seen.covariance[6] == pytest.approx(cov[1, 1], rel=1e-5)
    assert seen.covariance[11] == pytest.approx(cov[2, 2], rel=1e-5)


def test_the_bridge_outlives_a_service_restart(models_dir, tmp_path, receiver):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_bridge(url, receiver)  # the service is not even up yet
    try:
        receiver.wait_for(lambda m: m.fix_type == 0, timeout=3)
        with running_service(models_dir, tmp_path, port=port, **SITE):
            report(url, n=2)
            receiver.wait_for(lambda m: m.fix_type == 3, timeout=2)
        assert proc.poll() is None  # the service is gone; the bridge is not
        receiver.wait_for(lambda m: m.fix_type == 0, timeout=STALE_S + 1)
        with running_service(models_dir, tmp_path, port=port, **SITE):
            report(url)
            receiver.wait_for(lambda m: m.fix_type == 3, timeout=2)
        err = stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "unreachable" in err and "Traceback" not in err


def test_gps_input_fields_and_nmea_without_a_service():
    fix = {
        "t": 1765600000.25,
        "position": [10.0, 0.0, -5.0],
        "std": [0.3, 0.4, 0.2],
        "velocity": [1.0, 0.0, 0.5],
        "velocity_std": [0.1, 0.1, 0.1],
        "geo": {"lat": -12.3456789, "lon": -45.6789012, "depth": 35.5},
        "valid": True,
        "heading_deg": 90.0,
    }
    good = mavlink.gps_input(fix, True, 90.0, fix["t"] + 0.1)
    assert good["fix_type"] == 3 and good["lat"] == -123456789 and good["lon"] == -456789012
    assert good["alt"] == -35.5 and good["horiz_accuracy"] == pytest.approx(0.5) and good["vert_accuracy"] == 0.2
    assert (good["vn"], good["ve"], good["vd"]) == pytest.approx((0.0, 1.0, -0.5))  # x east at heading 90
    assert good["ignore_flags"] == 0 and good["time_usec"] == 1765600000250000
    week, ms = good["time_week"], good["time_week_ms"]
    assert week * 604800 + ms / 1000 == pytest.approx(1765600000.25 - 315964800 + 18)
    bad = mavlink.gps_input(fix, False, 90.0, fix["t"] + 10)
    assert bad["fix_type"] == 0 and bad["hdop"] == bad["vdop"] == 65535 and bad["horiz_accuracy"] == 300
    assert bad["ignore_flags"] & 8 and bad["satellites_visible"] == 0
    none = mavlink.gps_input(None, False, None, 1765600000.0)
    assert none["lat"] == 0 and none["ignore_flags"] & 1  # altitude ignored: nothing known
    for usable in (True, False):
        for line in nmea.nmea_sentences(fix, usable, fix["t"]):
            parsed = pynmea2.parse(line, check=True)
            if usable and hasattr(parsed, "latitude"):
                assert parsed.latitude == pytest.approx(-12.3456789, abs=1e-7)
                assert parsed.longitude == pytest.approx(-45.6789012, abs=1e-7)
    assert bridge.usable_state(bridge.Latest(fix=fix), fix["t"] + 0.5, 1.0) == "fix"
    assert bridge.usable_state(bridge.Latest(fix=fix), fix["t"] + 1.5, 1.0).startswith("stale")
    assert bridge.usable_state(bridge.Latest(fix={**fix, "valid": False}), fix["t"], 1.0) == "invalid fix"
    no_geo = {k: v for k, v in fix.items() if k != "geo"}
    assert bridge.usable_state(bridge.Latest(fix=no_geo), fix["t"], 1.0).startswith("no site")


def test_an_output_whose_receiver_is_gone_logs_once_and_sends_again_when_it_is_back(caplog):
    port = free_port()
    out = nmea.NmeaOut(f"tcp:127.0.0.1:{port}")
    sentences = nmea.nmea_sentences(None, False, 1765600000.0)
    with caplog.at_level("INFO", logger="efiln.bridge"):
        out.send(sentences)  # nothing listens
        retry_at = out.retry_at
        out.send(sentences)  # within the retry interval: dropped, not tried
        assert out.failing and out.conn is None and out.retry_at == retry_at
        out.retry_at = 0.0
        out.send(sentences)  # tried again, failing again: logged once only
        assert out.failing and out.retry_at > retry_at
        with socket.create_server(("127.0.0.1", port)) as server:
            out.retry_at = 0.0  # the interval has passed
            out.send(sentences)
            peer, _ = server.accept()
            with peer:
                peer.settimeout(2)
                assert peer.recv(65536).decode("ascii").splitlines() == sentences
        out.close()
    lines = [r.getMessage() for r in caplog.records]
    assert len([line for line in lines if "failed" in line]) == 1 and lines[-1].endswith("sending again"), lines
