"""A target's aiding: the autopilot's attitude and depth, posted as samples, looked up at a reading's time.

POST /v1/targets/{id}/aiding (routes/aiding.py) posts samples {t, attitude | attitude_q, attitude_std?,
depth | z, depth_std | z_std?}; `decode` checks them all before anything is stored (a 422 names the first
sample refused) and `store_samples` writes them in one transaction: an Euler attitude as its quaternion, a
quaternion normalized, a depth as the local z at the default model's site (a sample names no model), an
unstated std as NULL (the setting's default where the sample is used). A later sample at the same t
replaces the earlier one, whole. The target keeps its samples for the track's reorder window and the
aiding reach (aiding_max_gap_s) behind its newest: a reading the filter may still take in order finds the
aiding of its time.

`lookup` (ingest's, for body-frame readings with no attitude or depth of their own) treats the attitude
and the depth as two series: a sample with only one of them takes part in that one alone, and breaks
neither. At a time t, per series:
- between two samples: the attitude by slerp, the depth and each std linearly;
- past the newest sample or before the oldest: the nearest sample's value held, not extrapolated (a held
  attitude is off by the turn over the gap, bounded by the reach; an extrapolated one by the rate's error
  times the gap, which an AHRS does not state);
- in reach only where the series' nearest sample is at most aiding_max_gap_s from t; beyond: NaN (inside
  the series too: between two samples further apart than twice the reach lies a span with none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import anyio
import numpy as np

from efiln.attitude import euler_quaternion, quaternion_euler, slerp
from efiln.service import body
from efiln.service.body import NUMBER_TYPES, ApiError
from efiln.service.settings import Settings
from efiln.service.store import SAMPLE_COLUMNS, Sample, Store
from efiln.solver import DEFAULT_Z_STD

SAMPLE_KEYS = frozenset({"t", "attitude", "attitude_q", "attitude_std", "z", "z_std", "depth", "depth_std"})
BODY_KEYS = {"samples"}
NAN3, NAN4 = (math.nan,) * 3, (math.nan,) * 4
assert SAMPLE_COLUMNS == ("t", "qw", "qx", "qy", "qz", "roll_std", "pitch_std", "yaw_std", "z", "z_std")


@dataclass(frozen=True)
class Samples:
    """Decoded samples, in the body's order: t (m,) s; q (m, 4) normalized [w, x, y, z], NaN rows without
    an attitude; std (m, 3) degrees, NaN: the default; z (m,) local m, NaN: no depth; z_std (m,), NaN: the
    default."""

    t: np.ndarray
    q: np.ndarray
    std: np.ndarray
    z: np.ndarray
    z_std: np.ndarray

    def rows(self) -> list[Sample]:
        """As the store's rows (store.SAMPLE_COLUMNS), None for NaN."""
        table = np.column_stack([self.t, self.q, self.std, self.z, self.z_std]).tolist()
        return [tuple(None if v != v else v for v in row) for row in table]  # v != v: NaN


@dataclass(frozen=True)
class Aided:
    """The aiding at each of n times. attitude_deg (n, 3): [roll, pitch, yaw] NED to body, degrees (the
    form efiln.attitude.Attitude.from_degrees takes); attitude_q (n, 4): the same rotation [w, x, y, z];
    attitude_std_deg (n, 3); z (n,) local m; z_std (n,) m. Every one NaN where its series has no sample in
    reach (see the module)."""

    attitude_deg: np.ndarray
    attitude_q: np.ndarray
    attitude_std_deg: np.ndarray
    z: np.ndarray
    z_std: np.ndarray

    @property
    def has_attitude(self) -> np.ndarray:
        return ~np.isnan(self.attitude_q[:, 0])

    @property
    def has_z(self) -> np.ndarray:
        return ~np.isnan(self.z)


# --- decoding ---------------------------------------------------------------------


def decode(raw: bytes, settings: Settings) -> Samples:
    """A POST body as Samples; 422 (413 past max_rows) naming the first sample refused."""
    payload = body.parse_json_object(raw)
    body.unknown_keys(payload, BODY_KEYS)
    items = payload.get("samples")
    if not isinstance(items, list) or not items:
        raise ApiError(422, "'samples' must be a non-empty list of sample objects")
    if len(items) > settings.max_rows:
        raise ApiError(413, f"{len(items)} rows in 'samples' is over the limit of {settings.max_rows}")
    site = settings.site_for(settings.default_model)
    t, z, z_std = np.empty(len(items)), np.empty(len(items)), np.empty(len(items))
    q, std, euler = np.full((len(items), 4), np.nan), np.empty((len(items), 3)), np.full((len(items), 3), np.nan)
    for i, item in enumerate(items):
        try:
            t[i], q[i], euler[i], std[i], (z[i], z_std[i]) = _sample(item, site)
        except ApiError as exc:
            raise ApiError(exc.status, f"'samples' item {i}: {exc.detail}") from None
    given = ~np.isnan(euler[:, 0])
    if given.any():  # every Euler attitude at once
        q[given] = euler_quaternion(np.radians(euler[given]))
    return Samples(t, q, std, z, z_std)


def _sample(item, site) -> tuple:
    """One sample: t, its quaternion (NaN unless stated as one), its Euler degrees (NaN unless stated as
    them), its std, and its (z, z_std)."""
    if not isinstance(item, dict):
        raise ApiError(422, "must be an object {t, attitude | attitude_q, attitude_std?, depth | z, ...}")
    extra = set(item) - SAMPLE_KEYS
    if extra:
        raise ApiError(422, f"unknown fields: {sorted(extra)}; allowed: {sorted(SAMPLE_KEYS)}")
    if "t" not in item:
        raise ApiError(422, "needs 't' (s)")
    t = _number(item["t"], "t")
    if "attitude" in item and "attitude_q" in item:
        raise ApiError(422, "give 'attitude' ([roll, pitch, yaw] degrees) or 'attitude_q' ([w, x, y, z]), not both")
    q: tuple[float, ...] = NAN4
    euler: tuple[float, ...] = NAN3
    if item.get("attitude") is not None:
        euler = _numbers(item["attitude"], "attitude", 3)
    elif item.get("attitude_q") is not None:
        q = _unit(_numbers(item["attitude_q"], "attitude_q", 4))
    has_attitude = not (math.isnan(euler[0]) and math.isnan(q[0]))
    std = _attitude_std(item.get("attitude_std"), has_attitude)
    depth = _depth(item, site)
    if not has_attitude and math.isnan(depth[0]):
        raise ApiError(422, "states neither an attitude ('attitude' or 'attitude_q') nor a depth ('depth' or 'z')")
    return t, q, euler, std, depth


def _number(value, key: str) -> float:
    if type(value) not in NUMBER_TYPES:  # bool is not int here: type(True) is bool
        raise ApiError(422, f"{key!r} must be a number")
    try:
        number = float(value)
    except OverflowError:
        raise ApiError(422, f"{key!r} is an integer beyond float64") from None
    if not math.isfinite(number):
        raise ApiError(422, f"{key!r} is not finite")
    return number


def _numbers(value, key: str, count: int) -> tuple[float, ...]:
    if type(value) is not list or len(value) != count:
        raise ApiError(422, f"{key!r} must be a list of {count} numbers")
    return tuple(_number(v, key) for v in value)


def _unit(q: tuple[float, ...]) -> tuple[float, ...]:
    """A quaternion normalized (scaled by its largest part first, so no square over- or underflows)."""
    largest = max(map(abs, q))
    if largest == 0:
        raise ApiError(422, "'attitude_q' is zero: not a rotation")
    scaled = [v / largest for v in q]
    norm = math.sqrt(sum(v * v for v in scaled))
    return tuple(v / norm for v in scaled)


def _attitude_std(value, has_attitude: bool) -> tuple[float, ...]:
    """[roll, pitch, yaw] std in degrees from a number or a list of 3, each >= 0; NaN when not stated."""
    if value is None:
        return NAN3
    if not has_attitude:
        raise ApiError(422, "'attitude_std' needs 'attitude' or 'attitude_q'")
    std = (_number(value, "attitude_std"),) * 3 if type(value) is not list else _numbers(value, "attitude_std", 3)
    if min(std) < 0:
        raise ApiError(422, "'attitude_std' must be >= 0 (degrees)")
    return std


def _depth(item: dict, site) -> tuple[float, float]:
    """(z, z_std) of a sample's `z` (local) or `depth` (below the surface, through the site), as a reading's
    (efiln.service.body.depth_aiding, one value); (NaN, NaN) when it states neither, NaN std: the default."""
    key = body.depth_key(item)
    value, spread = item.get(key), item.get(f"{key}_std")
    if value is None:
        if spread is not None:
            raise ApiError(422, f"'{key}_std' needs {key!r}")
        return math.nan, math.nan
    if key == "depth" and site is None:
        raise ApiError(422, "'depth' needs a site (EFILN_SITE_ORIGIN) to become a local z; send 'z' instead")
    number, std = _number(value, key), math.nan
    if spread is not None:
        std = _number(spread, f"{key}_std")
        if not std > 0:
            raise ApiError(422, f"'{key}_std' must be > 0 (m)")
    return (float(site.z_of_depth(number)) if key == "depth" else number), std


async def store_samples(store: Store, target_id: str, samples: Samples, settings: Settings, off_loop: bool) -> int:
    """Write the samples (pruning the target's older than the reorder window and the aiding reach behind
    its newest); the number stored, one a t, once committed."""
    keep_s = settings.track.reorder_s + settings.aiding_max_gap_s
    return await store.write_aiding(target_id, samples.rows(), keep_s, off_loop)


def stored(rows: list[Sample]) -> list[dict]:
    """Stored samples as the GET answers them: the attitude both ways, null for what a sample does not
    state (an attitude_std null: the setting's default applies)."""
    out = []
    for t, qw, qx, qy, qz, *std, z, z_std in rows:
        q = None if qw is None else [qw, qx, qy, qz]
        euler = None if q is None else np.degrees(quaternion_euler(np.array(q))[0]).tolist()
        spread = None if std[0] is None else std
        out.append({"t": t, "attitude_q": q, "attitude": euler, "attitude_std": spread, "z": z, "z_std": z_std})
    return out


# --- lookup -----------------------------------------------------------------------


async def lookup(store: Store, target_id: str, t: np.ndarray, settings: Settings, off_loop: bool = False) -> Aided:
    """The target's aiding at times t (n,) (see the module). The store is read in a worker thread where
    `off_loop` or the store is not a local file ready to read (PostgreSQL: a network round trip), on the
    event loop otherwise (SQLite's WAL: a read waits for no writer). Raises the store's StoreUnavailable."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if off_loop or not store.local:
        return await anyio.to_thread.run_sync(lookup_sync, store, target_id, t, settings)
    return lookup_sync(store, target_id, t, settings)


def lookup_sync(store: Store, target_id: str, t: np.ndarray, settings: Settings) -> Aided:
    """`lookup` in the calling thread."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    gap = settings.aiding_max_gap_s
    rows: list[Sample] = []
    if len(t):
        rows = store.read_aiding(target_id, float(t.min()) - gap, float(t.max()) + gap, neighbours=True)
    return interpolate(rows, t, gap, settings.attitude_std)


def interpolate(rows: list[Sample], t: np.ndarray, gap: float, default_std_deg) -> Aided:
    """The aiding at times t from stored samples in time order (store.SAMPLE_COLUMNS, None: not stated),
    each series on its own; unstated stds are default_std_deg ([3], degrees) and DEFAULT_Z_STD."""
    data = np.array(rows, dtype=np.float64).reshape(-1, len(SAMPLE_COLUMNS))  # None -> NaN
    n = len(t)
    quaternion, degrees, std = np.full((n, 4), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    mine = data[~np.isnan(data[:, 1])]  # the attitude's series
    lo, hi, u, reach = _brackets(mine[:, 0], t, gap)
    if reach.any():
        spread = np.where(np.isnan(mine[:, 5:8]), np.asarray(default_std_deg, dtype=np.float64), mine[:, 5:8])
        lo, hi, u = lo[reach], hi[reach], u[reach]
        quaternion[reach] = slerp(mine[lo, 1:5], mine[hi, 1:5], u)
        degrees[reach] = np.degrees(quaternion_euler(quaternion[reach]))
        std[reach] = (1 - u)[:, None] * spread[lo] + u[:, None] * spread[hi]
    z, z_std = np.full(n, np.nan), np.full(n, np.nan)
    mine = data[~np.isnan(data[:, 8])]  # the depth's
    lo, hi, u, reach = _brackets(mine[:, 0], t, gap)
    if reach.any():
        spread = np.where(np.isnan(mine[:, 9]), DEFAULT_Z_STD, mine[:, 9])
        lo, hi, u = lo[reach], hi[reach], u[reach]
        z[reach] = (1 - u) * mine[lo, 8] + u * mine[hi, 8]
        z_std[reach] = (1 - u) * spread[lo] + u * spread[hi]
    return Aided(degrees, quaternion, std, z, z_std)


def _brackets(times: np.ndarray, t: np.ndarray, gap: float) -> tuple[np.ndarray, ...]:
    """For each t, the series' samples around it (lo, hi: indices into times, sorted; the same one past
    either end: held), the weight u of hi (0..1), and whether its nearest sample is within gap."""
    if len(times) == 0:
        zeros = np.zeros(len(t), dtype=np.intp)
        return zeros, zeros, np.zeros(len(t)), np.zeros(len(t), dtype=bool)
    after = np.searchsorted(times, t, side="right")  # the first sample later than t
    lo, hi = np.clip(after - 1, 0, len(times) - 1), np.clip(after, 0, len(times) - 1)
    span = times[hi] - times[lo]
    u = np.where(span > 0, (t - times[lo]) / np.where(span > 0, span, 1.0), 0.0)
    reach = np.minimum(np.abs(t - times[lo]), np.abs(times[hi] - t)) <= gap
    return lo, hi, u, reach
