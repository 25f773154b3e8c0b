"""Attitude in request bodies: /v1/localize's keys, an ingest reading's, v2's tensors.

Every form ends as `Stated`: (N, 3) [roll, pitch, yaw] degrees, NaN rows for
the readings with no attitude of their own, and their std in degrees, NaN
where none is stated (the setting attitude_std_deg then). `attitude_for` turns
it into the solver's efiln.attitude.Attitude with the mount and the model's
site heading. A quaternion [w, x, y, z] becomes its Euler angles here (the
same rotation), so the rest of the service knows one form.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain

import numpy as np

from efiln.attitude import Attitude, AttitudeError, quaternion_euler
from efiln.service.body import NUMBER_TYPES, ApiError
from efiln.service.settings import Settings

KEYS = ("attitude", "attitude_q")
READING_KEYS = frozenset({*KEYS, "attitude_std", "frame"})  # what an ingest reading may carry of its frame
FRAMES = ("layout", "body")
ROTATION = {"attitude": "[roll, pitch, yaw] in degrees", "attitude_q": "[w, x, y, z]"}
Label = Callable[[int], str]


@dataclass
class Stated:
    """The attitude a batch states: degrees (N, 3), NaN rows without one; std (N, 3) degrees, NaN: the default."""

    degrees: np.ndarray
    std: np.ndarray
    body: np.ndarray | None = None  # (N,) bool, ingest: the body-frame readings (with an attitude or "frame": "body")

    def rows(self, index) -> Stated:
        return Stated(self.degrees[index], self.std[index], None if self.body is None else self.body[index])


def attitude_for(settings: Settings, model: str, stated: Stated | None) -> Attitude | None:
    """The solver's Attitude of a batch for a model name; None where no row has one (today's path)."""
    if stated is None or np.isnan(stated.degrees).any(axis=1).all():
        return None
    try:
        return settings.attitude_for(model, stated.degrees, stated.std)
    except AttitudeError as exc:
        raise ApiError(422, str(exc)) from None


def _numbers(rows: list, width: int, label: Label, what: str) -> np.ndarray:
    """rows, each a list of `width` numbers, as (n, width) float64; a 422 naming the first that is not
    (label(i) names row i). Judged whole first, row by row only to name the one refused."""
    flat = list(chain.from_iterable(rows)) if set(map(type, rows)) == {list} else None
    if flat is None or set(map(len, rows)) != {width} or not set(map(type, flat)) <= NUMBER_TYPES:
        for i, row in enumerate(rows):
            if type(row) is not list or len(row) != width or not set(map(type, row)) <= NUMBER_TYPES:
                raise ApiError(422, f"{label(i)} must be {what}")
    try:
        array = np.array(flat, dtype=np.float64).reshape(-1, width)
    except OverflowError:
        raise ApiError(422, f"{label(0)}: an integer beyond float64") from None
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        raise ApiError(422, f"{label(int(np.argmin(finite)))} is not finite")
    return array


def _euler(q: np.ndarray, label: Label) -> np.ndarray:
    """Degrees (n, 3) of quaternions (n, 4) [w, x, y, z], NaN rows kept; a 422 for a zero quaternion."""
    out = np.full((len(q), 3), np.nan)
    rows = ~np.isnan(q).any(axis=1)
    zero = rows & ~(np.sqrt(np.einsum("ni,ni->n", np.nan_to_num(q), np.nan_to_num(q))) > 1e-9)
    if zero.any():
        raise ApiError(422, f"{label(int(np.argmax(zero)))} is not a rotation (a zero quaternion)")
    try:
        out[rows] = np.degrees(quaternion_euler(q[rows]))
    except AttitudeError as exc:
        raise ApiError(422, str(exc)) from None
    return out


def _aligned(value, key: str, count: int) -> np.ndarray:
    """One rotation for every reading, or a list aligned with them (null: none for that row): (count, width)."""
    width, what = (3 if key == "attitude" else 4), ROTATION[key]
    if isinstance(value, list) and value and all(type(v) in NUMBER_TYPES for v in value):  # one row for all
        row = _numbers([value], width, lambda _: repr(key), what)
        return np.repeat(row, count, axis=0)
    if not isinstance(value, list) or len(value) != count:
        raise ApiError(422, f"{key!r} must be {what}, or a list of {count} such rows (one per reading, null: none)")
    out = np.full((count, width), np.nan)
    rows = [i for i, v in enumerate(value) if v is not None]
    if rows:
        out[rows] = _numbers([value[i] for i in rows], width, lambda i: f"{key!r} row {rows[i]}", what)
    return out


STD = "a number or [roll, pitch, yaw], degrees"


def _stds(values: list, label: Label) -> np.ndarray:
    """Stds, each a number for all three angles, [roll, pitch, yaw] degrees, or null (NaN: the default), as
    (n, 3); each finite and >= 0. Numbers and lists each judged at once (label(i) names value i)."""
    std = np.full((len(values), 3), np.nan)
    one = [i for i, v in enumerate(values) if type(v) in NUMBER_TYPES]
    each = [i for i, v in enumerate(values) if v is not None and type(v) not in NUMBER_TYPES]
    if one:
        try:
            std[one] = _numbers([[values[i] for i in one]], len(one), lambda _: label(one[0]), STD).T
        except ApiError:  # an integer beyond float64: the one that is, named
            for i in one:
                _numbers([[values[i]]], 1, _fixed(label(i)), STD)
            raise
    if each:
        std[each] = _numbers([values[i] for i in each], 3, lambda i: label(each[i]), STD)
    negative = (std < 0).any(axis=1)
    if negative.any():
        raise ApiError(422, f"{label(int(np.argmax(negative)))} must be >= 0 (degrees)")
    return std


def _std(value, count: int) -> np.ndarray:
    """attitude_std: a number, [roll, pitch, yaw], or a list aligned with the readings of either (null: the
    default): (count, 3) degrees, NaN for the default. A list of three numbers is [roll, pitch, yaw]."""
    if (
        value is None
        or type(value) in NUMBER_TYPES
        or (isinstance(value, list) and len(value) == 3 and all(type(v) in NUMBER_TYPES for v in value))
    ):
        return np.repeat(_stds([value], lambda _: "'attitude_std'"), count, axis=0)
    if not isinstance(value, list) or len(value) != count:
        raise ApiError(422, f"'attitude_std' must be {STD}, or a list of {count} of them (one per reading)")
    return _stds(value, lambda i: f"'attitude_std' row {i}")


def request_attitude(payload: dict, count: int) -> Stated | None:
    """/v1/localize's `attitude` or `attitude_q` (one row for all, or aligned with the fields, null rows:
    layout-frame readings) and `attitude_std`; None where the body states no attitude."""
    given = [key for key in KEYS if payload.get(key) is not None]
    if len(given) == 2:
        raise ApiError(422, "give 'attitude' ([roll, pitch, yaw]) or 'attitude_q' ([w, x, y, z]), not both")
    if not given:
        if payload.get("attitude_std") is not None:
            raise ApiError(422, "'attitude_std' needs 'attitude' or 'attitude_q'")
        return None
    key = given[0]
    rows = _aligned(payload[key], key, count)
    degrees = rows if key == "attitude" else _euler(rows, lambda i: f"'attitude_q' row {i}")
    return Stated(degrees, _std(payload.get("attitude_std"), count))


def _fixed(text: str) -> Label:
    return lambda _: text


def _item_label(rows: list[int], key: str) -> Label:
    return lambda i: f"'readings' item {rows[i]} {key!r}"


def reading_attitudes(readings: list[dict], keys: set[str]) -> Stated | None:
    """Each ingest reading's own attitude (NaN rows: none), its std, and which are body-frame (an attitude,
    or "frame": "body"); None where no reading has any of READING_KEYS (`keys`: every key of every reading)."""
    if READING_KEYS.isdisjoint(keys):
        return None
    n = len(readings)
    degrees = np.full((n, 3), np.nan)
    for key in KEYS:
        rows = [i for i, r in enumerate(readings) if r.get(key) is not None]
        if rows:
            label = _item_label(rows, key)
            values = _numbers([readings[i][key] for i in rows], 3 if key == "attitude" else 4, label, ROTATION[key])
            if key == "attitude_q":
                values = _euler(values, label)
            both = ~np.isnan(degrees[rows]).any(axis=1)
            if both.any():
                raise ApiError(
                    422, f"'readings' item {rows[int(np.argmax(both))]}: 'attitude' or 'attitude_q', not both"
                )
            degrees[rows] = values
    own = ~np.isnan(degrees).any(axis=1)
    frames = [r.get("frame") for r in readings]
    if not set(frames) <= {None, *FRAMES}:
        i = next(i for i, f in enumerate(frames) if f not in (None, *FRAMES))
        raise ApiError(422, f"'readings' item {i}: 'frame' must be 'layout' or 'body', not {frames[i]!r}")
    layout = np.array([f == "layout" for f in frames])
    if (layout & own).any():
        i = int(np.argmax(layout & own))
        raise ApiError(422, f"'readings' item {i}: a reading with an attitude is body-frame, not 'layout'")
    body = own | np.array([f == "body" for f in frames])
    return Stated(degrees, _reading_stds(readings, body), body)


def _reading_stds(readings: list[dict], body: np.ndarray) -> np.ndarray:
    """Each reading's own attitude_std (n, 3) degrees, NaN where it states none; only body-frame ones may."""
    values = [r.get("attitude_std") for r in readings]
    stated = np.array([v is not None for v in values])
    if (stated & ~body).any():
        i = int(np.argmax(stated & ~body))
        raise ApiError(422, f"'readings' item {i}: 'attitude_std' needs an attitude or \"frame\": \"body\"")
    return _stds(values, lambda i: f"'readings' item {i} 'attitude_std'")


def tensor_attitude(attitude: np.ndarray | None, q: np.ndarray | None, std: np.ndarray | None, count: int) -> Stated:
    """v2's ATTITUDE (N, 3) degrees or ATTITUDE_Q (N, 4), NaN rows: layout-frame readings, and ATTITUDE_STD
    (N, 3) or (1, 3) degrees (None: the default)."""
    degrees = attitude if q is None else _euler(q, lambda i: f"'ATTITUDE_Q' row {i}")
    assert degrees is not None
    partial = np.isnan(degrees).any(axis=1) & ~np.isnan(degrees).all(axis=1)
    if partial.any() or np.isinf(degrees).any():
        raise ApiError(422, f"attitude row {int(np.argmax(partial | np.isinf(degrees).any(axis=1)))} is not finite")
    spread = np.full((count, 3), np.nan) if std is None else np.broadcast_to(std, (count, 3))
    if std is not None and not (np.isfinite(std).all() and (std >= 0).all()):
        raise ApiError(422, "'ATTITUDE_STD' must be finite numbers >= 0 (degrees)")
    return Stated(degrees, np.array(spread))
