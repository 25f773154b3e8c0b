"""`efiln bridge`: one target's filtered fix, out to an autopilot (MAVLink) and chart plotters (NMEA 0183).

A client of the service, like the simulator. At `rate` Hz it polls
GET /v1/targets/{id}/latest?kind=filtered (sending back the ETag, so an
unchanged fix costs a 304) and sends, at the same rate whether or not the
fix changed (the messages are clients/mavlink.py's and clients/nmea.py's):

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

With `aiding` it also reads the autopilot's attitude and depth on the same
MAVLink connection and posts them as the target's aiding (clients/aiding.py),
so a sensor driver may post body-frame readings with only `t` and `field`.

It never stops for the service: unreachable, restarting, answering errors or
not knowing the target, it keeps sending "no fix" once the last fix ages
out, and picks up again when the service answers. It logs once per change
of state and stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx

from efiln.clients.aiding import Aiding, AidingOptions, from_cli
from efiln.clients.mavlink import MavlinkOut, gps_input, vision_position
from efiln.clients.nmea import NmeaOut, nmea_sentences

log = logging.getLogger("efiln.bridge")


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


class Outputs:
    """The outputs asked for (MAVLink, with VISION_POSITION_ESTIMATE if `vision`; NMEA), fed the newest fix a tick."""

    def __init__(self, mavlink: str | None, vision: bool, nmea: str | None) -> None:
        self.mav = MavlinkOut(mavlink) if mavlink else None
        self.nmea = NmeaOut(nmea) if nmea else None
        self.vision = vision
        self.resets, self.last_seq = 0, None  # the vision reset counter counts the filter's resets

    def send(self, fix: dict[str, Any] | None, usable: bool, now: float) -> None:
        heading = fix.get("heading_deg") if fix else None
        if self.mav is not None:
            self.mav.send("gps_input", gps_input(fix, usable, heading, now))
            if self.vision and usable and fix is not None and heading is not None:
                if fix.get("seq") != self.last_seq and "reset" in fix.get("flags", ()):
                    self.resets += 1
                self.last_seq = fix.get("seq")
                self.mav.send("vision_position_estimate", vision_position(fix, heading, self.resets))
        if self.nmea is not None:
            self.nmea.send(nmea_sentences(fix, usable, now))

    def close(self) -> None:
        if self.mav is not None:
            self.mav.close()
        if self.nmea is not None:
            self.nmea.close()


def log_change(target: str, shown: str, current: str, problem: str | None) -> str:
    """Log the target's state when it differs from `shown` (once per change, never a repeat); the state shown."""
    now_shown = current if problem is None or current == problem else f"{current}; {problem}"
    if now_shown != shown:
        (log.info if current == "fix" else log.warning)("%s: %s", target, now_shown)
    return now_shown


def run(
    url: str,
    target: str,
    key: str | None = None,
    rate: float = 4.0,
    stale_s: float = 2.0,
    mavlink: str | None = None,
    vision: bool = False,
    nmea: str | None = None,
    aiding: AidingOptions | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Poll and send at `rate` Hz until `stop` is set; with `aiding`, post the autopilot's attitude and depth."""
    if not rate > 0 or not stale_s > 0:
        raise ValueError("--rate and --stale-s must be positive")
    if mavlink is None and nmea is None:
        raise ValueError("nothing to send to: give --mavlink and/or --nmea")
    if aiding is not None and mavlink is None:
        raise ValueError("--aiding reads the autopilot on --mavlink: give --mavlink")
    stop = stop or threading.Event()
    period = 1.0 / rate
    poller = Poller(url, target, key, timeout=max(0.05, 0.5 * period))
    outputs = Outputs(mavlink, vision, nmea)
    aider = Aiding(outputs.mav, url, target, key, aiding) if aiding is not None and outputs.mav is not None else None
    shown = ""
    log.info("bridge: %s target %s at %g Hz -> %s", url, target, rate, ", ".join(filter(None, (mavlink, nmea))))
    tick = time.monotonic()
    try:
        if aider is not None:
            aider.start()
        while not stop.is_set():
            latest = poller.poll()
            now = time.time()
            current = usable_state(latest, now, stale_s)
            shown = log_change(target, shown, current, latest.problem)
            outputs.send(latest.fix, current == "fix", now)
            tick += period
            if time.monotonic() - tick > period:  # fell behind (a slow answer): start afresh rather than burst
                tick = time.monotonic()
            stop.wait(max(0.0, tick - time.monotonic()))
    finally:
        if aider is not None:
            aider.close()
        poller.close()
        outputs.close()
        log.info("bridge stopped")


def run_until_signalled(**kwargs) -> None:
    """`run` until SIGTERM or SIGINT (the command line's entry)."""
    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per poll otherwise
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    aiding = from_cli(kwargs)  # the aiding options, out of the bridge's own
    run(stop=stop, aiding=aiding, **kwargs)
