"""`efiln bridge --aiding`: the autopilot's attitude and depth, posted as the target's aiding.

The bridge's MAVLink connection is read as well as written: ATTITUDE (roll,
pitch, yaw in rad; MAVLink's yaw is the same NED-to-body ZYX yaw the service
takes) or ATTITUDE_QUATERNION (q1..q4 = w, x, y, z), and the depth, from
VFR_HUD.alt as ArduSub reports it (negative below the surface) or, given a
water density, from SCALED_PRESSURE2's absolute pressure. At start, and again
whenever one of them has been silent for SILENT_S, the autopilot is asked for
them at `rate` Hz with MAV_CMD_SET_MESSAGE_INTERVAL (ArduSub streams them far
slower by default). Every POST_S the samples gathered are posted to
POST /v1/targets/{id}/aiding with the bridge's key. A sample is one message:
an attitude sample or a depth sample, each at its own time, since the service
interpolates each on its own.

Time: the samples' `t` is on this machine's Unix clock, the clock the
vehicle's readings and the bridge's staleness use. ATTITUDE and
SCALED_PRESSURE2 carry the autopilot's boot clock (time_boot_ms); it is mapped
onto the Unix clock by BootClock, so the samples keep the autopilot's own
spacing, without the link's and this loop's jitter. VFR_HUD carries no time:
its depth takes its receive time (late by the link's latency, a few ms, which
a depth that changes by centimetres a second does not feel).

It never stops the bridge: a silent autopilot is asked again, a service that
is down has the samples kept (KEEP_S) and posted when it answers, a refused
batch is dropped (it would be refused again) and logged once.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import httpx

from efiln.clients.mavlink import MavlinkOut

log = logging.getLogger("efiln.bridge")

G = 9.80665  # m/s^2, standard gravity, as ArduSub's depth uses
PASCAL_PER_HPA = 100.0
MESSAGE_IDS = {"ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "VFR_HUD": 74, "SCALED_PRESSURE2": 137}
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_AUTOPILOT_INVALID = 8  # a heartbeat from something that is not an autopilot (a GCS, a camera)
DEFAULT_TARGET = (1, 1)  # the autopilot's system and component until its heartbeat says otherwise
SILENT_S = 3.0  # a message missing this long is asked for again
POST_S = 0.2  # samples posted in batches this often (the service extrapolates at most 0.5 s by default)
KEEP_S = 10.0  # unposted samples (the service down) are kept this long
CLOCK_WINDOW_S = 10.0  # BootClock's window: long enough to see a quick message, short against clock drift
LISTEN_S = 0.005  # the reader's pause between reads; stamps VFR_HUD to within this
POST_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class AidingOptions:
    """What `--aiding` and its options ask for."""

    rate: float = 10.0  # Hz asked of the autopilot
    attitude_message: str = "ATTITUDE"  # or ATTITUDE_QUATERNION
    attitude_std: list[float] | float | None = None  # degrees; None: the service's default
    depth: bool = True  # False: attitude only (the service needs a site to take a depth)
    water_density: float | None = None  # kg/m^3: depth from SCALED_PRESSURE2 instead of VFR_HUD
    surface_pressure: float = 1013.25  # hPa
    depth_std: float | None = None  # m; None: the service's default

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError("--aiding-rate must be positive")
        if self.attitude_message not in ("ATTITUDE", "ATTITUDE_QUATERNION"):
            raise ValueError("--attitude-message is ATTITUDE or ATTITUDE_QUATERNION")
        if self.water_density is not None and not self.water_density > 0:
            raise ValueError("--water-density must be positive (kg/m^3, e.g. 1025)")
        if not math.isfinite(self.surface_pressure) or self.surface_pressure <= 0:
            raise ValueError("--surface-pressure must be positive (hPa)")
        if self.depth_std is not None and not self.depth_std > 0:
            raise ValueError("--depth-std must be positive (m)")

    @property
    def depth_message(self) -> str | None:
        if not self.depth:
            return None
        return "VFR_HUD" if self.water_density is None else "SCALED_PRESSURE2"

    @property
    def messages(self) -> list[str]:
        return [m for m in (self.attitude_message, self.depth_message) if m is not None]


def parse_std(text: str | None) -> list[float] | float | None:
    """`--attitude-std`: "roll,pitch,yaw" or one number, degrees."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--attitude-std {text!r}: one number or roll,pitch,yaw in degrees") from None
    if len(values) not in (1, 3) or not all(math.isfinite(v) and v >= 0 for v in values):
        raise ValueError(f"--attitude-std {text!r}: one number or roll,pitch,yaw in degrees, none negative")
    return values[0] if len(values) == 1 else values


def from_cli(options: dict[str, Any]) -> AidingOptions | None:
    """The command line's aiding options taken out of `options` (the bridge's keyword arguments); None
    without --aiding."""
    names = ("aiding_rate", "attitude_message", "attitude_std", "water_density", "surface_pressure", "depth_std")
    given = {name: options.pop(name) for name in names if name in options}
    no_depth = options.pop("no_aiding_depth", False)
    if not options.pop("aiding", False):
        return None
    given["rate"] = given.pop("aiding_rate", AidingOptions.rate)
    given["attitude_std"] = parse_std(given.get("attitude_std"))
    return AidingOptions(depth=not no_depth, **{k: v for k, v in given.items() if v is not None})


def depth_from_pressure(press_abs_hpa: float, surface_hpa: float, density: float) -> float:
    """Metres below the surface of an absolute pressure: (p - p_surface) / (rho g)."""
    return (press_abs_hpa - surface_hpa) * PASCAL_PER_HPA / (density * G)


class BootClock:
    """The autopilot's boot clock mapped onto this machine's Unix clock: t = boot + offset, the offset the
    smallest (receive time - boot) seen over the last CLOCK_WINDOW_S. The smallest is the message that
    waited least in the link and in this loop, so t runs at the autopilot's own spacing and trails the
    moment of measurement by the link's least latency only; the window follows the clocks' drift, and a
    reboot (the boot clock going back) starts afresh."""

    def __init__(self, window_s: float = CLOCK_WINDOW_S) -> None:
        self.window_s = window_s
        self.offsets: deque[tuple[float, float]] = deque()  # (received, offset), offsets increasing
        self.last_boot = -math.inf

    def unix(self, boot_ms: int, received: float) -> float:
        boot = boot_ms / 1000.0
        if boot < self.last_boot - 1.0:
            self.offsets.clear()
        self.last_boot = boot
        offset = received - boot
        while self.offsets and self.offsets[0][0] < received - self.window_s:
            self.offsets.popleft()
        while self.offsets and self.offsets[-1][1] >= offset:
            self.offsets.pop()
        self.offsets.append((received, offset))
        return boot + self.offsets[0][1]


def sample(message: Any, received: float, clock: BootClock, opts: AidingOptions) -> dict[str, Any] | None:
    """The aiding sample of one ATTITUDE, ATTITUDE_QUATERNION, VFR_HUD or SCALED_PRESSURE2 message; None
    for one the service would refuse (non-finite numbers, a zero quaternion), so it never spoils a batch."""
    kind = message.get_type()
    if kind == "ATTITUDE":
        values = [math.degrees(message.roll), math.degrees(message.pitch), math.degrees(message.yaw)]
        out: dict[str, Any] = {"attitude": values}
    elif kind == "ATTITUDE_QUATERNION":
        values = [float(message.q1), float(message.q2), float(message.q3), float(message.q4)]
        if math.fsum(v * v for v in values) < 1e-12:
            return None
        out = {"attitude_q": values}
    elif kind == "VFR_HUD":
        values = [-float(message.alt)]  # ArduSub: alt is negative below the surface
        out = {"t": received, "depth": values[0]}
    elif kind == "SCALED_PRESSURE2" and opts.water_density is not None:
        values = [depth_from_pressure(float(message.press_abs), opts.surface_pressure, opts.water_density)]
        out = {"depth": values[0]}
    else:
        return None
    if not all(math.isfinite(v) for v in values):
        return None
    if "t" not in out:
        out = {"t": clock.unix(int(message.time_boot_ms), received), **out}
    if "depth" in out:
        if opts.depth_std is not None:
            out["depth_std"] = opts.depth_std
    elif opts.attitude_std is not None:
        out["attitude_std"] = opts.attitude_std
    return out


class Requests:
    """When to ask the autopilot for each message: at start, and whenever it has been silent for SILENT_S
    (the autopilot rebooted, or never heard the first request); each change logged once."""

    def __init__(self, messages: list[str]) -> None:
        self.messages = messages
        self.seen = dict.fromkeys(messages, -math.inf)
        self.asked = dict.fromkeys(messages, -math.inf)
        self.state = dict.fromkeys(messages, "new")  # then "arriving" or "silent"
        self.target = DEFAULT_TARGET

    def heard(self, message: Any, now: float) -> bool:
        """Note a message; False for one not from the autopilot (once its heartbeat is known)."""
        source = (message.get_srcSystem(), message.get_srcComponent())
        if message.get_type() == "HEARTBEAT":
            if message.autopilot != MAV_AUTOPILOT_INVALID and source != self.target:
                self.target = source
                self.asked = dict.fromkeys(self.messages, -math.inf)  # asked someone else: ask it
            return False
        if source != self.target:
            return False
        name = message.get_type()
        if name in self.seen:
            self.seen[name] = now
            if self.state[name] != "arriving":
                log.info("aiding: %s arriving", name)
                self.state[name] = "arriving"
        return True

    def due(self, now: float) -> list[str]:
        """The messages to ask for now."""
        due = [m for m in self.messages if now - max(self.seen[m], self.asked[m]) >= SILENT_S]
        for name in due:
            if self.asked[name] > -math.inf and self.state[name] != "silent":
                log.warning("aiding: no %s from the autopilot for %g s; asking again", name, SILENT_S)
                self.state[name] = "silent"
            self.asked[name] = now
        return due


def interval_request(name: str, rate: float, target: tuple[int, int]) -> dict[str, Any]:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL's fields: message `name` every 1/rate s."""
    return {
        "target_system": target[0],
        "target_component": target[1],
        "command": MAV_CMD_SET_MESSAGE_INTERVAL,
        "confirmation": 0,
        "param1": float(MESSAGE_IDS[name]),
        "param2": float(round(1e6 / rate)),  # microseconds
        "param3": 0.0,
        "param4": 0.0,
        "param5": 0.0,
        "param6": 0.0,
        "param7": 0.0,  # 0: the answer to the requester
    }


class Poster:
    """Posts the samples gathered to the target's aiding; keeps them while the service cannot take them."""

    def __init__(self, url: str, target: str, key: str | None) -> None:
        headers = {"X-API-Key": key} if key else {}
        self.client = httpx.Client(base_url=url, headers=headers, timeout=POST_TIMEOUT_S)
        self.path = f"/v1/targets/{target}/aiding"
        self.pending: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        self.shown = ""
        self.posted = 0

    def add(self, item: dict[str, Any]) -> None:
        with self.lock:
            self.pending.append(item)

    def post(self, now: float) -> None:
        with self.lock:
            batch, self.pending = self.pending, []
        if not batch:
            return
        keep, state = self._send(batch)
        if keep:
            with self.lock:
                self.pending = [s for s in batch if s["t"] >= now - KEEP_S] + self.pending
        if state != self.shown:
            (log.info if state == "posting" else log.warning)("aiding: %s", state)
            self.shown = state

    def _send(self, batch: list[dict[str, Any]]) -> tuple[bool, str]:
        """(whether to keep the batch for another try, the state to show)."""
        try:
            answer = self.client.post(self.path, json={"samples": batch})
        except httpx.HTTPError as exc:
            return True, f"service unreachable ({type(exc).__name__}); keeping samples for {KEEP_S:g} s"
        code = answer.status_code
        if code in (200, 201):
            self.posted += len(batch)
            return False, "posting"
        if 400 <= code < 500 and code not in (408, 429):
            return False, f"the service refused the samples ({code}: {answer.text[:300]}); dropping them"
        return True, f"the service answered {code}; keeping samples for {KEEP_S:g} s"

    def close(self) -> None:
        self.client.close()


class Aiding:
    """Two threads beside the bridge's loop: one reads the MAVLink connection (and asks for the messages),
    one posts; so a slow answer from the service never delays the reading, nor the stamping."""

    def __init__(self, out: MavlinkOut, url: str, target: str, key: str | None, opts: AidingOptions) -> None:
        self.out, self.opts = out, opts
        self.poster = Poster(url, target, key)
        self.requests = Requests(opts.messages)
        self.clock = BootClock()
        self.done = threading.Event()
        self.threads = [
            threading.Thread(target=self._listen, name="aiding-listen", daemon=True),
            threading.Thread(target=self._post, name="aiding-post", daemon=True),
        ]

    def start(self) -> None:
        log.info("aiding: asking for %s at %g Hz", ", ".join(self.opts.messages), self.opts.rate)
        for thread in self.threads:
            thread.start()

    def _listen(self) -> None:
        types = ["HEARTBEAT", *self.opts.messages]
        while not self.done.is_set():
            now = time.time()
            for name in self.requests.due(now):
                self.out.send("command_long", interval_request(name, self.opts.rate, self.requests.target))
            for message in self.out.receive(types):
                received = time.time()
                if self.requests.heard(message, received):
                    item = sample(message, received, self.clock, self.opts)
                    if item is not None:
                        self.poster.add(item)
            self.done.wait(LISTEN_S)

    def _post(self) -> None:
        while not self.done.wait(POST_S):
            self.poster.post(time.time())

    def close(self) -> None:
        """Stop both threads and post what is left."""
        self.done.set()
        for thread in self.threads:
            if thread.is_alive():
                thread.join(timeout=POST_TIMEOUT_S + 1)
        self.poster.post(time.time())
        self.poster.close()
