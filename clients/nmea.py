"""The bridge's NMEA 0183 output: GGA, RMC and RATLL, checksummed, over UDP or TCP."""

from __future__ import annotations

import math
import socket
from datetime import UTC, datetime
from typing import Any

import pynmea2

from efiln.clients.outputs import SATELLITES, Link, ned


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


class NmeaOut(Link):
    """NMEA sentences to `udp:HOST:PORT` (datagrams) or `tcp:HOST:PORT` (a client, reconnecting)."""

    kind = "NMEA"

    def __init__(self, endpoint: str) -> None:
        scheme, _, rest = endpoint.partition(":")
        host, _, port = rest.rpartition(":")
        if scheme not in ("udp", "tcp") or not host or not port.isdigit():
            raise ValueError(f"--nmea {endpoint!r}: expected udp:HOST:PORT or tcp:HOST:PORT")
        super().__init__(endpoint)
        self.scheme, self.address = scheme, (host, int(port))

    def _open(self) -> socket.socket:
        if self.scheme == "udp":
            return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        return socket.create_connection(self.address, timeout=1.0)

    def _write(self, sentences: list[str]) -> None:
        data = "".join(s + "\r\n" for s in sentences).encode("ascii")
        if self.scheme == "udp":
            self.conn.sendto(data, self.address)
        else:
            self.conn.sendall(data)

    def send(self, sentences: list[str]) -> None:
        self.deliver(sentences)
