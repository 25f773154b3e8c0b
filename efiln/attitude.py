"""The vehicle's frame: a body-frame reading turned into the layout's, and what its attitude error costs.

Conventions (docs/frames.md draws them):

- The sensor's axes are the body's FRD axes (x forward, y starboard, z
  down), turned by a mounting rotation where one is configured: a reading in
  the sensor frame is m_s, and m_body = R_mount m_s.
- The attitude is Tait-Bryan ZYX from NED to body, [roll, pitch, yaw] in
  degrees, yaw clockwise from true north (MAVLink's ATTITUDE), or the same
  rotation as a quaternion [w, x, y, z] (ATTITUDE_QUATERNION): R_nb =
  Rz(yaw) Ry(pitch) Rx(roll) turns body vectors into NED, so a field E_ned
  reads m_body = R_nb^T E_ned.
- The layout frame (efiln.geo's local frame) has its x axis at the site
  heading, clockwise from north, y 90 degrees counter-clockwise from x, z up:
  E_layout = R_ln E_ned with R_ln the matrix `layout_from_ned` gives.

So E_layout = R m_s with R = R_ln R_nb R_mount. A body-frame reading's noise
is per sensor channel, sigma_i^2 = (level |m_s,i|)^2 + floor^2, and an
attitude error (roll, pitch, yaw std) adds J S J^T, J the derivative of
R m_s by the three angles: to first order the exact marginal over the
attitude error (at 3 degrees the second-order term is ~0.1 % of |E|).
Angles inside are radians, stacked (N, 3); matrices (N, 3, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efiln.uncertainty import RELATIVE_GUARD


class AttitudeError(ValueError):
    """An attitude that is not one: non-finite angles, a zero quaternion."""


def _axes(angles: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rx(roll), Ry(pitch), Rz(yaw) (N, 3, 3) of (N, 3) radians, and their derivatives by their angle."""
    n = len(angles)
    out = []
    for axis in range(3):
        c, s = np.cos(angles[:, axis]), np.sin(angles[:, axis])
        r, d = np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        sign = -1.0 if axis == 1 else 1.0  # Ry's sine sits the other way round
        r[:, axis, axis] = 1.0
        r[:, i, i], r[:, j, j], r[:, i, j], r[:, j, i] = c, c, -sign * s, sign * s
        d[:, i, i], d[:, j, j], d[:, i, j], d[:, j, i] = -s, -s, -sign * c, sign * c
        out += [r, d]
    return tuple(out)


def euler_matrix(radians: np.ndarray) -> np.ndarray:
    """R_nb = Rz(yaw) Ry(pitch) Rx(roll) (N, 3, 3) of (N, 3) [roll, pitch, yaw] in radians."""
    rx, _, ry, _, rz, _ = _axes(np.asarray(radians, dtype=np.float64).reshape(-1, 3))
    return rz @ ry @ rx


def euler_derivatives(radians: np.ndarray) -> np.ndarray:
    """dR_nb / d[roll, pitch, yaw] (3, N, 3, 3)."""
    rx, dx, ry, dy, rz, dz = _axes(np.asarray(radians, dtype=np.float64).reshape(-1, 3))
    return np.stack([rz @ ry @ dx, rz @ dy @ rx, dz @ ry @ rx])


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation (N, 3, 3) of (N, 4) quaternions [w, x, y, z], normalized (MAVLink's ATTITUDE_QUATERNION)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.sqrt(np.einsum("ni,ni->n", q, q))
    bad = ~(np.isfinite(norm) & (norm > 1e-9))
    if bad.any():
        raise AttitudeError(f"attitude_q row {int(np.argmax(bad))} is not a rotation (zero or not finite)")
    w, x, y, z = (q / norm[:, None]).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


def matrix_euler(r: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] (N, 3) radians of rotations R_nb (N, 3, 3); yaw in (-pi, pi]."""
    r = np.asarray(r, dtype=np.float64).reshape(-1, 3, 3)
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def quaternion_euler(q: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] (N, 3) radians of (N, 4) quaternions [w, x, y, z]."""
    return matrix_euler(quaternion_matrix(q))


def euler_quaternion(radians: np.ndarray) -> np.ndarray:
    """Quaternions [w, x, y, z] (N, 4), w >= 0, of (N, 3) [roll, pitch, yaw] radians."""
    a = np.asarray(radians, dtype=np.float64).reshape(-1, 3) / 2
    (cr, cp, cy), (sr, sp, sy) = np.cos(a).T, np.sin(a).T
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return np.where(q[:, :1] < 0, -q, q)


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation (N, 4) from q0 to q1 (N, 4) at u (N,) (0: q0, 1: q1; beyond: extrapolated)."""
    q0 = np.asarray(q0, dtype=np.float64).reshape(-1, 4)
    q1 = np.asarray(q1, dtype=np.float64).reshape(-1, 4)
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.einsum("ni,ni->n", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # the short way round
    angle = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    small = angle < 1e-9
    sin = np.where(small, 1.0, np.sin(angle))
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * angle) / sin)
    b = np.where(small, u, np.sin(u * angle) / sin)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def layout_from_ned(heading_deg: float) -> np.ndarray:
    """R_ln (3, 3): NED vectors into the layout frame whose x axis bears heading_deg from true north, z up."""
    h = np.radians(heading_deg)
    return np.array([[np.cos(h), np.sin(h), 0.0], [np.sin(h), -np.cos(h), 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class Attitude:
    """The attitude of each row of a batch: rows with a NaN angle hold layout-frame readings.

    radians (N, 3): [roll, pitch, yaw] from NED to body; std (N, 3): their
    errors' std, radians; mount (3, 3): R_mount, sensor into body; heading_deg:
    the site heading of the layout's x axis.
    """

    radians: np.ndarray
    std: np.ndarray
    mount: np.ndarray
    heading_deg: float = 0.0

    @classmethod
    def from_degrees(cls, attitude, std, mount_deg=(0.0, 0.0, 0.0), heading_deg: float = 0.0) -> Attitude:
        """From degrees: attitude (N, 3), NaN rows without one; std (N, 3) or (3,); the mount's [roll, pitch, yaw]."""
        radians = np.radians(np.asarray(attitude, dtype=np.float64).reshape(-1, 3))
        partial = np.isnan(radians).any(axis=1) & ~np.isnan(radians).all(axis=1)
        if partial.any() or np.isinf(radians).any():
            raise AttitudeError(f"attitude row {int(np.argmax(partial | np.isinf(radians).any(axis=1)))} is not finite")
        spread = np.radians(np.broadcast_to(np.asarray(std, dtype=np.float64), radians.shape)).copy()
        if not (np.isfinite(spread).all() and (spread >= 0).all()):
            raise AttitudeError("attitude_std must be finite numbers >= 0 (degrees)")
        mount = euler_matrix(np.radians(np.asarray(mount_deg, dtype=np.float64)))[0]
        return cls(radians, spread, mount, float(heading_deg))

    @property
    def stated(self) -> np.ndarray:
        """(N,) bool: the rows that are body-frame readings."""
        return ~np.isnan(self.radians).any(axis=1)

    def rows(self, index) -> Attitude:
        return Attitude(self.radians[index], self.std[index], self.mount, self.heading_deg)

    def rotation(self) -> np.ndarray:
        """R = R_ln R_nb R_mount (N, 3, 3): sensor-frame readings into the layout frame."""
        return layout_from_ned(self.heading_deg) @ euler_matrix(self.radians) @ self.mount

    def to_layout(self, readings: np.ndarray) -> np.ndarray:
        """(N, 3) sensor-frame readings in the layout frame (rows without an attitude as they are)."""
        readings = np.asarray(readings, dtype=np.float64)
        out = readings.copy()
        rows = self.stated
        if rows.any():
            out[rows] = np.einsum("nij,nj->ni", self.rows(rows).rotation(), readings[rows])
        return out

    def noise_covariance(self, readings: np.ndarray, level: float, noise_floor: float = 0.0) -> np.ndarray:
        """The covariance (N, 3, 3) of the layout-frame field of (N, 3) sensor-frame readings (every row stated).

        Per channel sigma_i^2 = (level max(|m_i|, guard |m|))^2 + floor^2 in the
        sensor frame, turned into the layout's, plus J S J^T for the attitude
        error, J = d(R m) / d[roll, pitch, yaw].
        """
        return NoiseParts.of(self, readings).covariance(level, noise_floor)


@dataclass(frozen=True)
class NoiseParts:
    """A body-frame batch's noise covariance in parts, for any level and floor: channels (N, 3, 3), the
    channels' relative noise turned into the layout frame per unit level; turned (N, 3, 3), J S J^T, the
    attitude error's. A floor is the same in every frame: floor^2 I."""

    channels: np.ndarray
    turned: np.ndarray

    @classmethod
    def of(cls, attitude: Attitude, readings: np.ndarray) -> NoiseParts:
        m = np.asarray(readings, dtype=np.float64)
        guard = RELATIVE_GUARD * np.sqrt(np.einsum("ni,ni->n", m, m))[:, None]
        r = attitude.rotation()
        channels = np.einsum("nij,nj,nkj->nik", r, np.maximum(np.abs(m), guard) ** 2, r)
        body = np.einsum("ij,nj->ni", attitude.mount, m)
        ln = layout_from_ned(attitude.heading_deg)
        jac = np.einsum("ij,anjk,nk->nia", ln, euler_derivatives(attitude.radians), body)  # (N, 3, 3 angles)
        return cls(channels, np.einsum("nia,na,nja->nij", jac, attitude.std * attitude.std, jac))

    def covariance(self, level: float, noise_floor: float = 0.0) -> np.ndarray:
        """The covariance (N, 3, 3) at a relative level and an absolute floor (V/m)."""
        return level * level * self.channels + noise_floor * noise_floor * np.eye(3) + self.turned
