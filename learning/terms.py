"""Reward and observation terms: pure functions of batched numpy state.

Each takes arrays with a leading env axis and returns one value per env, so
each can be unit-tested on hand-built states (tests/test_learning_terms.py).
"""

from __future__ import annotations

import numpy as np

from datagen.sim.rotations import (
    heading_quat,
    quat_conj,
    quat_geodesic,
    quat_mul,
    quat_rotate,
    quat_rotate_inverse,
)
from datagen.sim.rotations import rot6d as rot6d  # re-exported: observations are built from terms


def gaussian(err: np.ndarray, sigma: float) -> np.ndarray:
    """BeyondMimic's tracking kernel exp(−e²/σ²) ∈ (0, 1]; e is a per-env error."""
    return np.exp(-np.square(err) / sigma**2)


def object_tracking(pos_err: np.ndarray, rot_err: np.ndarray, *, lam_p: float, lam_w: float,
                    lam_theta: float) -> np.ndarray:
    """The reference method's r_o = exp(−λp‖p − p̂‖) + λw·exp(−λθ‖θ ⊖ θ̂‖)."""
    return np.exp(-lam_p * pos_err) + lam_w * np.exp(-lam_theta * rot_err)


def action_rate(a: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
    return np.sum(np.square(a - a_prev), axis=-1)


def grip_overload(load: np.ndarray, *, onset: float) -> np.ndarray:
    """Penalty on how close each hand's grip is to letting go, summed over hands.

    ``load`` (n, hands) is each hand's wrench over its grip strength (the larger
    of force and torque ratios; 1 = the grip slips). Zero below ``onset``, then
    quadratic, one per hand at the limit, so the policy learns to keep the
    load off the grip before a drop ends the episode."""
    x = np.maximum(np.asarray(load, dtype=float) - onset, 0.0) / (1.0 - onset)
    return np.sum(np.square(x), axis=-1)


def joint_limit_violation(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Radians beyond the (soft) joint limits, summed over joints."""
    return np.sum(np.maximum(q - hi, 0.0) + np.maximum(lo - q, 0.0), axis=-1)


def heading_frame(root_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin on the floor below the pelvis, yaw-only quaternion) per env."""
    origin = root_pose[:, :3].copy()
    origin[:, 2] = 0.0
    return origin, heading_quat(root_pose[:, 3:7])


def in_heading_frame(root_pose: np.ndarray, pos: np.ndarray, quat: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A world pose expressed in the robot's heading frame."""
    o, q = heading_frame(root_pose)
    return quat_rotate_inverse(q, pos - o), quat_mul(quat_conj(q), quat)


def relative_object_errors(root_pose: np.ndarray, obj_pose: np.ndarray, ref_root: np.ndarray,
                           ref_obj: np.ndarray, *, about: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Object position (m) and orientation (rad) errors, each measured in its own
    robot's heading frame, so the base's global drift does not count as sag.

    ``about``: the point of the object (its own frame, (3,) or (n, 3)) whose
    position is compared, its origin by default. The grasp midpoint makes the
    figure the hands' own: an object whose origin lies far from where it is held
    would otherwise count each tilt of the hands a lever's length over."""
    pos, ref_pos = obj_pose[:, :3], ref_obj[:, :3]
    if about is not None:
        pos = pos + quat_rotate(obj_pose[:, 3:7], about)
        ref_pos = ref_pos + quat_rotate(ref_obj[:, 3:7], about)
    p, q = in_heading_frame(root_pose, pos, obj_pose[:, 3:7])
    rp, rq = in_heading_frame(ref_root, ref_pos, ref_obj[:, 3:7])
    return np.linalg.norm(p - rp, axis=-1), quat_geodesic(q, rq)


def projected_gravity(root_quat: np.ndarray) -> np.ndarray:
    return quat_rotate_inverse(root_quat, np.array([0.0, 0.0, -1.0]))


# -- Stage-2 motion tracking (BeyondMimic) -----------------------------------------------
def exp_sq(err_sq: np.ndarray, std: float) -> np.ndarray:
    """exp(−e²/σ²) from an already squared (or mean squared) error."""
    return np.exp(-err_sq / std**2)


def align_reference_bodies(anchor_pos: np.ndarray, anchor_quat: np.ndarray,
                           ref_anchor_pos: np.ndarray, ref_anchor_quat: np.ndarray,
                           ref_body_pos: np.ndarray, ref_body_quat: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Reference bodies carried rigidly so the reference anchor sits at the robot's
    anchor (x, y and yaw; the reference keeps its own height, roll and pitch).

    BeyondMimic scores body poses relative to the anchor this way, so global
    drift is scored once (by the anchor terms) and not again by every body."""
    dq = heading_quat(quat_mul(anchor_quat, quat_conj(ref_anchor_quat)))  # (N, 4)
    origin = anchor_pos.copy()
    origin[:, 2] = ref_anchor_pos[:, 2]
    B = ref_body_pos.shape[1]
    dqb = np.repeat(dq[:, None, :], B, axis=1)
    pos = origin[:, None, :] + quat_rotate(dqb, ref_body_pos - ref_anchor_pos[:, None, :])
    return pos, quat_mul(dqb, ref_body_quat)


def mean_sq_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean over bodies of the squared distance: (N, B, 3) × 2 → (N,)."""
    return np.mean(np.sum(np.square(a - b), axis=-1), axis=-1)


def mean_sq_angle(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Mean over bodies of the squared geodesic angle: (N, B, 4) × 2 → (N,)."""
    return np.mean(np.square(quat_geodesic(q, q_ref)), axis=-1)


def undesired_contacts(contact: np.ndarray) -> np.ndarray:
    """Number of watched bodies (all but ankles and hands) touching something."""
    return np.sum(contact, axis=-1).astype(float)


def tilt_deviation(quat: np.ndarray, ref_quat: np.ndarray) -> np.ndarray:
    """|g_z − ĝ_z| of the projected gravity: how differently the two frames tilt."""
    return np.abs(projected_gravity(quat)[..., 2] - projected_gravity(ref_quat)[..., 2])
