"""`efiln bridge`: one target's filtered fix, out to an autopilot (MAVLink) and chart plotters (NMEA 0183).

A client of the service, like the simulator. At `rate` Hz it polls
GET /v1/targets/{id}/latest?kind=filtered (sending back the ETag, so an
unchanged fix costs a 304) and sends, at the same rate whether or not the
fix changed:

- MAVLink `GPS_INPUT` (what ArduSub's GPS_TYPE=14 takes): lat/lon in degE7
  from the fix's `geo`, alt = -depth, horiz_accuracy = sqrt(sx^2 + sy^2) and
  vert_accuracy = sz from its std, hdop = horiz_accuracy and vdop =
  vert_accuracy (so the accuracy in metres shows in QGroundControl), velocity
  in NED from the filter's. `fix_type` 3 while the fix is usable: valid (the
  service's one rule) and fresh (its t no older than `stale_s` by this
  machine's clock); otherwise 0 with 300 m accuracies and hdop/vdop 65535,
  Water Linked's convention for "no fix", and the last position known.
- with `vision`, `VISION_POSITION_ESTIMATE` in local NED (north, east, down
  from the site's origin) with the position covariance, while usable;
- NMEA `GGA`, `RMC` and `RATLL`, checksummed, quality 0 / status V / lost
  when not usable.

It never stops for the service: unreachable, restarting, answering errors or
not knowing the target, it keeps sending "no fix" once the last fix ages
out, and picks up again when the service answers. It logs once per change
of state and stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import httpx
import numpy as np
import pynmea2

log = logging.getLogger("efiln.bridge")

NO_FIX_ACCURACY = 300.0  # m: "no fix" accuracies (Water Linked's convention)
NO_FIX_DOP = 65535.0  # hdop/vdop with no fix
SATELLITES = 10  # reported with a fix: ArduPilot's EKF wants at least 6 before it trusts a GPS
MAV_SYSTEM, MAV_COMPONENT = 1, 220  # the vehicle's system id; MAV_COMP_ID_GPS
GPS_EPOCH = 315964800  # 1980-01-06 in Unix seconds
GPS_LEAP_SECONDS = 18  # GPS time runs ahead of UTC by this since 2017
ATTITUDE_VARIANCE = math.pi**2  # rad^2: the bridge knows no attitude; VISION_POSITION_ESTIMATE says so
RECONNECT_S = 1.0  # an output that failed is tried again after this long


@dataclass
class Latest:
    """What the poller last learned: the newest fix, its ETag, and why there is none to use, if so."""

    fix: dict[str, Any] | None = None
    etag: str | None = None
    problem: str | None = None  # the service unreachable, the target unknown ...; None when it answered
    headings: dict[str, float | None] = field(default_factory=dict)  # model name@version -> site heading


def usable_state(latest: Latest, now: float, stale_s: float) -> str:
    """ "fix" when the newest fix may be sent as one, else why not."""
    fix = latest.fix
    if fix is None:
        return latest.problem or "no fix yet"
    if "geo" not in fix:
        return f"no site: the service has no EFILN_SITE_ORIGIN for {fix.get('model')}, so no lat/lon"
    if not fix.get("valid", False):
        return "invalid fix"
    if now - fix["t"] > stale_s:
        return f"stale fix (older than {stale_s:g} s)"
    return "fix"


def ned(vector, heading_deg: float) -> tuple[float, float, float]:
    """A local [x, y, z] (x along the heading, y 90 degrees counter-clockwise, z up) as north, east, down."""
    h = math.radians(heading_deg)
    x, y, z = vector
    return x * math.cos(h) + y * math.sin(h), x * math.sin(h) - y * math.cos(h), -z


def ned_covariance(fix: dict[str, Any], heading_deg: float) -> np.ndarray:
    """The fix's 3x3 position covariance (its `cov`, else diag(std^2)) turned into NED."""
    cov = np.asarray(fix["cov"], dtype=np.float64) if "cov" in fix else np.diag(np.square(fix["std"]))
    h = math.radians(heading_deg)
    rot = np.array([[math.cos(h), math.sin(h), 0.0], [math.sin(h), -math.cos(h), 0.0], [0.0, 0.0, -1.0]])
    return rot @ cov @ rot.T


def gps_time(unix: float) -> tuple[int, int]:
    """(GPS week, ms of the week) of a Unix time."""
    gps = unix - GPS_EPOCH + GPS_LEAP_SECONDS
    week = int(gps // 604800)
    return week, int(round((gps - week * 604800) * 1000)) % 604800000


def gps_input(fix: dict[str, Any] | None, usable: bool, heading_deg: float | None, now: float) -> dict[str, Any]:
    """The fields of a GPS_INPUT message for the newest fix (None: none known yet)."""
    from pymavlink.dialects.v20 import common as mav

    geo = fix.get("geo") if fix else None
    stamp = fix["t"] if fix and usable else now
    week, week_ms = gps_time(stamp)
    fields = {
        "time_usec": int(stamp * 1e6),
        "gps_id": 0,
        "time_week_ms": week_ms,
        "time_week": week,
        "fix_type": 3 if usable else 0,
        "lat": round(geo["lat"] * 1e7) if geo else 0,
        "lon": round(geo["lon"] * 1e7) if geo else 0,
        "alt": -geo["depth"] if geo else 0.0,
        "vn": 0.0,
        "ve": 0.0,
        "vd": 0.0,
        "speed_accuracy": 0.0,
        "satellites_visible": SATELLITES if usable else 0,
        "yaw": 0,  # not known
    }
    ignore = 0 if geo else mav.GPS_INPUT_IGNORE_FLAG_ALT
    if usable and fix is not None:
        sx, sy, sz = fix["std"]
        horizontal = math.hypot(sx, sy)
        fields |= {"hdop": horizontal, "vdop": sz, "horiz_accuracy": horizontal, "vert_accuracy": sz}
    else:
        fields |= {"hdop": NO_FIX_DOP, "vdop": NO_FIX_DOP, "horiz_accuracy": NO_FIX_ACCURACY}
        fields["vert_accuracy"] = NO_FIX_ACCURACY
    velocity = fix.get("velocity") if fix and usable else None
    if velocity is not None and heading_deg is not None:
        fields["vn"], fields["ve"], fields["vd"] = ned(velocity, heading_deg)
        fields["speed_accuracy"] = float(np.linalg.norm(fix.get("velocity_std") or [0.0, 0.0, 0.0]))  # type: ignore[union-attr]
    else:
        ignore |= (
            mav.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
            | mav.GPS_INPUT_IGNORE_FLAG_VEL_VERT
            | mav.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        )
    fields["ignore_flags"] = ignore
    return fields


def vision_position(fix: dict[str, Any], heading_deg: float, resets: int) -> dict[str, Any]:
    """The fields of a VISION_POSITION_ESTIMATE: local NED position, its covariance, no attitude."""
    north, east, down = ned(fix["position"], heading_deg)
    cov = ned_covariance(fix, heading_deg)
    full = np.diag([0.0, 0.0, 0.0, ATTITUDE_VARIANCE, ATTITUDE_VARIANCE, ATTITUDE_VARIANCE])
    full[:3, :3] = cov
    upper = full[np.triu_indices(6)]  # row-major upper triangle, the message's 21 numbers
    return {
        "usec": int(fix["t"] * 1e6),
        "x": north,
        "y": east,
        "z": down,
        "roll": 0.0,
        "pitch": 0.0,
        "yaw": 0.0,
        "covariance": upper.tolist(),
        "reset_counter": resets % 256,
    }


def _degrees_minutes(value: float, width: int) -> tuple[str, bool]:
    """NMEA (d)ddmm.mmmmmm of |value| (6 decimals of a minute: 1e-7 degrees), and whether it is >= 0."""
    whole_minutes = round(abs(value) * 60, 6)
    degrees, minutes = divmod(whole_minutes, 60)
    return f"{int(degrees):0{width}d}{minutes:09.6f}", value >= 0


def nmea_sentences(fix: dict[str, Any] | None, usable: bool, now: float) -> list[str]:
    """GGA, RMC and RATLL for the newest fix, checksummed; "no fix" versions when not usable."""
    geo = fix.get("geo") if fix else None
    when = datetime.fromtimestamp(fix["t"] if fix and usable else now, UTC)
    stamp, date = when.strftime("%H%M%S.") + f"{when.microsecond // 10000:02d}", when.strftime("%d%m%y")
    if geo and usable:
        lat, north = _degrees_minutes(geo["lat"], 2)
        lon, east = _degrees_minutes(geo["lon"], 3)
        position = (lat, "N" if north else "S", lon, "E" if east else "W")
    else:
        position = ("", "", "", "")
    speed, course = "", ""
    if usable and fix is not None:
        sx, sy, _ = fix["std"]
        hdop, altitude, quality = f"{math.hypot(sx, sy):.2f}", f"{-geo['depth']:.2f}" if geo else "", "1"
        velocity = fix.get("velocity")
        if velocity is not None and "heading_deg" in fix:
            vn, ve, _ = ned(velocity, fix["heading_deg"])
            speed = f"{math.hypot(vn, ve) * 3600 / 1852:.3f}"  # knots
            course = f"{math.degrees(math.atan2(ve, vn)) % 360:.1f}"
    else:
        hdop, altitude, quality = "", "", "0"
    gga = pynmea2.GGA(
        "GP",
        "GGA",
        (stamp, *position, quality, f"{SATELLITES if usable else 0:02d}", hdop, altitude, "M", "", "", "", ""),
    )
    rmc = pynmea2.RMC(
        "GP", "RMC", (stamp, "A" if usable else "V", *position, speed, course, date, "", "", "A" if usable else "N")
    )
    tll = pynmea2.TLL("RA", "TLL", ("01", *position, "efiln", stamp, "T" if usable else "L", ""))
    return [str(s) for s in (gga, rmc, tll)]


class NmeaOut:
    """NMEA sentences to `udp:HOST:PORT` (datagrams) or `tcp:HOST:PORT` (a client, reconnecting)."""

    def __init__(self, endpoint: str) -> None:
        scheme, _, rest = endpoint.partition(":")
        host, _, port = rest.rpartition(":")
        if scheme not in ("udp", "tcp") or not host or not port.isdigit():
            raise ValueError(f"--nmea {endpoint!r}: expected udp:HOST:PORT or tcp:HOST:PORT")
        self.endpoint, self.scheme, self.address = endpoint, scheme, (host, int(port))
        self.sock: socket.socket | None = None
        self.retry_at = 0.0
        self.failing = False

    def send(self, sentences: list[str]) -> None:
        data = "".join(s + "\r\n" for s in sentences).encode("ascii")
        try:
            if self.sock is None:
                if time.monotonic() < self.retry_at:
                    return
                self.sock = self._open()
            if self.scheme == "udp":
                self.sock.sendto(data, self.address)
            else:
                self.sock.sendall(data)
            if self.failing:
                log.info("NMEA to %s: sending again", self.endpoint)
                self.failing = False
        except OSError as exc:
            if not self.failing:
                log.warning("NMEA to %s failed (%s); retrying every %g s", self.endpoint, exc, RECONNECT_S)
                self.failing = True
            self.close()
            self.retry_at = time.monotonic() + RECONNECT_S

    def _open(self) -> socket.socket:
        if self.scheme == "udp":
            return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        return socket.create_connection(self.address, timeout=1.0)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class MavlinkOut:
    """A pymavlink connection (udpout:, tcp:, a serial device), opened again whenever it fails."""

    def __init__(self, endpoint: str) -> None:
        os.environ["MAVLINK20"] = "1"  # GPS_INPUT's yaw and the vision covariance exist only in MAVLink 2
        from pymavlink import mavutil

        mavutil.set_dialect("ardupilotmega")
        self.mavutil, self.endpoint = mavutil, endpoint
        self.conn: Any = None
        self.retry_at = 0.0
        self.failing = False

    def send(self, name: str, fields: dict[str, Any]) -> None:
        try:
            if self.conn is None:
                if time.monotonic() < self.retry_at:
                    return
                self.conn = self.mavutil.mavlink_connection(
                    self.endpoint, source_system=MAV_SYSTEM, source_component=MAV_COMPONENT, retries=0
                )
            getattr(self.conn.mav, f"{name}_send")(**fields)
            if self.failing:
                log.info("MAVLink to %s: sending again", self.endpoint)
                self.failing = False
        except Exception as exc:  # pymavlink raises what its transports raise, OSError and serial's own
            if not self.failing:
                log.warning("MAVLink to %s failed (%s); retrying every %g s", self.endpoint, exc, RECONNECT_S)
                self.failing = True
            self.close()
            self.retry_at = time.monotonic() + RECONNECT_S

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:  # closing a broken transport: nothing left to do
                pass
            self.conn = None


class Poller:
    """The newest filtered fix of one target, with its ETag; every failure becomes a `problem`, never a raise."""

    def __init__(self, url: str, target: str, key: str | None, timeout: float) -> None:
        headers = {"X-API-Key": key} if key else {}
        self.client = httpx.Client(base_url=url, headers=headers, timeout=timeout)
        self.path = f"/v1/targets/{target}/latest"
        self.latest = Latest()

    def poll(self) -> Latest:
        latest = self.latest
        headers = {"If-None-Match": latest.etag} if latest.etag else {}
        try:
            answer = self.client.get(self.path, params={"kind": "filtered"}, headers=headers)
        except httpx.HTTPError as exc:
            latest.problem = f"service unreachable ({type(exc).__name__})"
            return latest
        if answer.status_code == 304:
            latest.problem = None
        elif answer.status_code == 200:
            try:
                fix = answer.json()
                fix["t"] = float(fix["t"])
            except (ValueError, KeyError, TypeError):
                latest.problem = "the service answered something that is not a fix"
                return latest
            latest.fix, latest.etag, latest.problem = fix, answer.headers.get("etag"), None
            self._heading(fix)
        elif answer.status_code == 404:
            latest.fix, latest.etag, latest.problem = None, None, "no fix stored for the target yet"
        else:
            latest.problem = f"the service answered {answer.status_code}"
        return latest

    def _heading(self, fix: dict[str, Any]) -> None:
        """The site heading of the fix's model (once per model): velocity and vision need it."""
        model = str(fix.get("model", ""))
        if model not in self.latest.headings:
            name, _, version = model.rpartition("@")
            try:
                info = self.client.get(f"/v1/models/{name}/versions/{version}").raise_for_status().json()
                site = info.get("site")
                self.latest.headings[model] = float(site["heading_deg"]) if site else None
            except (httpx.HTTPError, ValueError, KeyError, TypeError):
                return  # asked again with the next new fix
        fix["heading_deg"] = self.latest.headings[model]
        if fix["heading_deg"] is None:
            del fix["heading_deg"]

    def close(self) -> None:
        self.client.close()


def run(
    url: str,
    target: str,
    key: str | None = None,
    rate: float = 4.0,
    stale_s: float = 2.0,
    mavlink: str | None = None,
    vision: bool = False,
    nmea: str | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Poll and send at `rate` Hz until `stop` is set."""
    if not rate > 0 or not stale_s > 0:
        raise ValueError("--rate and --stale-s must be positive")
    if mavlink is None and nmea is None:
        raise ValueError("nothing to send to: give --mavlink and/or --nmea")
    stop = stop or threading.Event()
    period = 1.0 / rate
    poller = Poller(url, target, key, timeout=max(0.05, 0.5 * period))
    mav = MavlinkOut(mavlink) if mavlink else None
    out = NmeaOut(nmea) if nmea else None
    state, resets, last_seq = "", 0, None
    log.info("bridge: %s target %s at %g Hz -> %s", url, target, rate, ", ".join(filter(None, (mavlink, nmea))))
    tick = time.monotonic()
    try:
        while not stop.is_set():
            latest = poller.poll()
            now = time.time()
            current = usable_state(latest, now, stale_s)
            shown = current if latest.problem is None or current == latest.problem else f"{current}; {latest.problem}"
            if shown != state:
                (log.info if current == "fix" else log.warning)("%s: %s", target, shown)
                state = shown
            usable, fix = current == "fix", latest.fix
            heading = fix.get("heading_deg") if fix else None
            if mav is not None:
                mav.send("gps_input", gps_input(fix, usable, heading, now))
                if vision and usable and fix is not None and heading is not None:
                    if fix.get("seq") != last_seq and "reset" in fix.get("flags", ()):
                        resets += 1
                    last_seq = fix.get("seq")
                    mav.send("vision_position_estimate", vision_position(fix, heading, resets))
            if out is not None:
                out.send(nmea_sentences(fix, usable, now))
            tick += period
            late = time.monotonic() - tick
            if late > period:  # fell behind (a slow answer): start afresh rather than burst
                tick = time.monotonic()
            stop.wait(max(0.0, tick - time.monotonic()))
    finally:
        poller.close()
        if mav is not None:
            mav.close()
        if out is not None:
            out.close()
        log.info("bridge stopped")


def run_until_signalled(**kwargs) -> None:
    """`run` until SIGTERM or SIGINT (the command line's entry)."""
    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per poll otherwise
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    run(stop=stop, **kwargs)
