"""Reward and observation terms: pure functions of batched numpy state.

Each takes arrays with a leading env axis and returns one value per env, so
each can be unit-tested on hand-built states (tests/test_learning_terms.py).
"""

from __future__ import annotations

import numpy as np

from datagen.rotations import (
    quat_conj,
    quat_geodesic,
    quat_mul,
    quat_rotate_inverse,
    quat_to_mat,
    yaw_of,
    yaw_quat,
)


def gaussian(err: np.ndarray, sigma: float) -> np.ndarray:
    """BeyondMimic's tracking kernel exp(−e²/σ²) ∈ (0, 1]; e is a per-env error."""
    return np.exp(-np.square(err) / sigma**2)


def object_tracking(pos_err: np.ndarray, rot_err: np.ndarray, *, lam_p: float, lam_w: float,
                    lam_theta: float) -> np.ndarray:
    """The reference method's r_o = exp(−λp‖p − p̂‖) + λw·exp(−λθ‖θ ⊖ θ̂‖)."""
    return np.exp(-lam_p * pos_err) + lam_w * np.exp(-lam_theta * rot_err)


def action_rate(a: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
    return np.sum(np.square(a - a_prev), axis=-1)


def joint_limit_violation(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Radians beyond the (soft) joint limits, summed over joints."""
    return np.sum(np.maximum(q - hi, 0.0) + np.maximum(lo - q, 0.0), axis=-1)


def heading_frame(root_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin on the floor below the pelvis, yaw-only quaternion) per env."""
    origin = root_pose[:, :3].copy()
    origin[:, 2] = 0.0
    return origin, yaw_quat(yaw_of(root_pose[:, 3:7]))


def in_heading_frame(root_pose: np.ndarray, pos: np.ndarray, quat: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A world pose expressed in the robot's heading frame."""
    o, q = heading_frame(root_pose)
    return quat_rotate_inverse(q, pos - o), quat_mul(quat_conj(q), quat)


def relative_object_errors(root_pose: np.ndarray, obj_pose: np.ndarray, ref_root: np.ndarray,
                           ref_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Object position (m) and orientation (rad) errors, each measured in its own
    robot's heading frame, so the base's global drift does not count as sag."""
    p, q = in_heading_frame(root_pose, obj_pose[:, :3], obj_pose[:, 3:7])
    rp, rq = in_heading_frame(ref_root, ref_obj[:, :3], ref_obj[:, 3:7])
    return np.linalg.norm(p - rp, axis=-1), quat_geodesic(q, rq)


def rot6d(q: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrix: a continuous orientation code."""
    m = quat_to_mat(q)
    return m[..., :, :2].reshape(*q.shape[:-1], 6)


def projected_gravity(root_quat: np.ndarray) -> np.ndarray:
    return quat_rotate_inverse(root_quat, np.array([0.0, 0.0, -1.0]))
