"""The rotation toolkit: batched quaternion and frame helpers (numpy, w, x, y, z).

Every function broadcasts over leading axes and has no Python loop over rows.
MuJoCo's ``mju_*`` helpers work on one quaternion at a time, so a single
quaternion takes MuJoCo's path (the per-step hot path of the controllers) and
batches take the same formulas in numpy: products agree with MuJoCo bit for
bit, rotated vectors to round-off (``tests/test_rotations.py`` checks every
function against MuJoCo and scipy's ``Rotation``).

Conventions: Hamilton products; ``q ⊗ v ⊗ q*`` rotates body-frame vectors into
the world; Euler angles are roll, pitch, yaw with
``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` (scipy's extrinsic ``"xyz"``);
quaternions made from matrices have ``w >= 0``.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

_UP = np.array([0.0, 0.0, 1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b over the last axis."""
    if np.ndim(a) == 1 and np.ndim(b) == 1:
        out = np.empty(4)
        mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        return out
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugates: the inverse rotations of unit quaternions."""
    out = np.array(q, dtype=float, copy=True)
    out[..., 1:] *= -1.0
    return out


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Quaternions scaled to unit length over the last axis."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v by unit quaternions q (broadcasting over leading axes)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    if q.ndim == 1 and v.ndim == 1:
        # The per-step hot path: one vector, one quaternion.
        out = np.empty(3)
        mujoco.mju_rotVecQuat(out, v, q)
        return out
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross is slow on small batches (axis juggling); this is 5x faster there.
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v by the inverse of unit quaternions q (world -> body)."""
    return quat_rotate(quat_conj(q), v)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (normalized first)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rot6d(q: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrix (..., 6): a continuous orientation code."""
    m = quat_to_mat(q)
    return m[..., :, :2].reshape(*np.shape(q)[:-1], 6)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions with w >= 0."""
    m = np.asarray(m, dtype=float)
    if m.shape == (3, 3):
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, m.reshape(9))
        return q if q[0] >= 0 else -q
    flat = m.reshape(-1, 9)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = flat.T
    tr = r00 + r11 + r22
    # Shepperd's method: solve for the largest of w, x, y, z first (4 · it² is
    # the largest of these four), so no row divides by a small number.
    d = np.stack([tr + 1.0, 1.0 + r00 - r11 - r22, 1.0 + r11 - r00 - r22, 1.0 + r22 - r00 - r11])
    # The clamp only touches branches a row does not choose (theirs are >= 1).
    s = np.sqrt(np.maximum(d, 1e-300)) * 2
    wx, wy, wz = r21 - r12, r02 - r20, r10 - r01
    xy, xz, yz = r01 + r10, r02 + r20, r12 + r21
    branches = np.stack([
        np.stack([0.25 * s[0], wx / s[0], wy / s[0], wz / s[0]], -1),
        np.stack([wx / s[1], 0.25 * s[1], xy / s[1], xz / s[1]], -1),
        np.stack([wy / s[2], xy / s[2], 0.25 * s[2], yz / s[2]], -1),
        np.stack([wz / s[3], xz / s[3], yz / s[3], 0.25 * s[3]], -1),
    ])  # (branch, row, 4)
    pick = np.where(tr > 0, 0, np.where((r00 > r11) & (r00 > r22), 1, np.where(r11 > r22, 2, 3)))
    q = branches[pick, np.arange(len(flat))]
    q = np.where(q[:, :1] < 0, -q, q)
    return quat_normalize(q).reshape(m.shape[:-2] + (4,))


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Heading angle (rotation about world z) of body quaternions."""
    q = np.asarray(q)
    if q.shape == (4,):  # the per-step path: one quaternion
        w, x, y, z = (float(c) for c in q)
        return np.float64(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quat(yaw: np.ndarray | float) -> np.ndarray:
    """Quaternions of rotations by ``yaw`` (rad) about world z."""
    if np.ndim(yaw) == 0:  # the per-step path: one heading
        half = 0.5 * float(yaw)
        return np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    yaw = np.asarray(yaw, dtype=float)
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zeros, zeros, np.sin(yaw / 2)], axis=-1)


def heading_quat(q: np.ndarray) -> np.ndarray:
    """The heading (yaw-only) frames of body quaternions: their roll and pitch dropped."""
    return yaw_quat(yaw_of(q))


def tilt_of(q: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, π]) between each body's z axis and world z."""
    up = quat_rotate(q, _UP)
    return np.arccos(np.clip(up[..., 2], -1, 1))


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, π] of unit quaternions."""
    w = np.clip(np.abs(q[..., 0]), 0.0, 1.0)
    return 2.0 * np.arccos(w)


def quat_geodesic(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle between orientations a and b, in [0, π]."""
    return quat_angle(quat_mul(quat_conj(a), b))


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis · angle, angle in [0, π]) of quaternions (..., 3).

    ``2 · atan2(|v|, w)`` keeps full precision at small angles, where the
    ``arccos(w)`` of ``quat_angle`` loses half the digits."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    small = s < 1e-12
    # angle / |v| tends to 2 / w as |v| → 0 (w is then 1 for a unit quaternion).
    scale = np.where(small, 2.0 / np.where(small, w, 1.0),
                     2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return v * scale[..., None]


def quat_to_euler_xyz(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (intrinsic z-y'-x'' convention, as ``atan2`` formulas)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_xyz_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Quaternions of roll, pitch, yaw (..., 3) in rad, ``Rz(yaw) · Ry(pitch) · Rx(roll)``:
    the inverse of ``quat_to_euler_xyz``."""
    rpy = np.asarray(rpy, dtype=float)
    c, s = np.cos(rpy / 2), np.sin(rpy / 2)
    zero = np.zeros_like(c[..., 0])
    qx = np.stack([c[..., 0], s[..., 0], zero, zero], axis=-1)
    qy = np.stack([c[..., 1], zero, s[..., 1], zero], axis=-1)
    qz = np.stack([c[..., 2], zero, zero, s[..., 2]], axis=-1)
    return quat_mul(quat_mul(qz, qy), qx)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-π, π)."""
    if isinstance(a, float):  # the per-step path: one angle (the same arithmetic)
        return np.float64((a + math.pi) % (2 * math.pi) - math.pi)
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, shortest path."""
    a = quat_normalize(np.asarray(a, dtype=float))
    b = quat_normalize(np.asarray(b, dtype=float))
    t = np.asarray(t, dtype=float)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-6
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)
