"""The bridge's MAVLink link: GPS_INPUT (what ArduSub's GPS_TYPE=14 takes) and VISION_POSITION_ESTIMATE out, and
with --aiding the autopilot's messages in (clients/aiding.py reads them)."""

from __future__ import annotations

import math
import os
import threading
from typing import Any

import numpy as np

from efiln.clients.outputs import SATELLITES, Link, ned, ned_covariance

NO_FIX_ACCURACY = 300.0  # m: "no fix" accuracies (Water Linked's convention)
NO_FIX_DOP = 65535.0  # hdop/vdop with no fix
MAV_SYSTEM, MAV_COMPONENT = 1, 220  # the vehicle's system id; MAV_COMP_ID_GPS
GPS_EPOCH = 315964800  # 1980-01-06 in Unix seconds
GPS_LEAP_SECONDS = 18  # GPS time runs ahead of UTC by this since 2017
DRAIN_MAX = 256  # messages read at one go, so a flooded link never holds the lock for long
ATTITUDE_VARIANCE = math.pi**2  # rad^2: the bridge knows no attitude; VISION_POSITION_ESTIMATE says so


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


class MavlinkOut(Link):
    """A pymavlink connection (udpout:, tcp:, a serial device), opened again whenever it fails."""

    kind = "MAVLink"
    failures = (Exception,)  # pymavlink raises what its transports raise, OSError and serial's own

    def __init__(self, endpoint: str) -> None:
        os.environ["MAVLINK20"] = "1"  # GPS_INPUT's yaw and the vision covariance exist only in MAVLink 2
        from pymavlink import mavutil

        mavutil.set_dialect("ardupilotmega")
        super().__init__(endpoint)
        self.mavutil = mavutil
        self.lock = threading.Lock()  # with --aiding a second thread sends and reads on the same connection

    def _open(self) -> Any:
        return self.mavutil.mavlink_connection(
            self.endpoint, source_system=MAV_SYSTEM, source_component=MAV_COMPONENT, retries=0
        )

    def _write(self, message: tuple[str, dict[str, Any]]) -> None:
        name, fields = message
        getattr(self.conn.mav, f"{name}_send")(**fields)

    def _close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # closing a broken transport: nothing left to do
            pass

    def send(self, name: str, fields: dict[str, Any]) -> None:
        with self.lock:
            self.deliver((name, fields))

    def receive(self, types: list[str]) -> list[Any]:
        """The messages of those types that have arrived (none while the link is down), without waiting."""
        with self.lock:
            return self.attempt(lambda: self._drain(types)) or []

    def _drain(self, types: list[str]) -> list[Any]:
        messages: list[Any] = []
        while len(messages) < DRAIN_MAX:
            message = self.conn.recv_match(type=types, blocking=False)
            if message is None:
                break
            messages.append(message)
        return messages
