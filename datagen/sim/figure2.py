"""The reference paper's Figure-2 angles: the carried object's orientation
relative to the robot, as roll, pitch and yaw.

They are measured in the robot's heading (yaw-only) frame, the frame the
Stage-3 object errors and ``haul eval`` use: the pelvis sways and pitches with
every step, and measuring against it would count the gait as object motion.
``haul eval``'s figure and the viewer's plot both take them from here.
"""

from __future__ import annotations

import numpy as np

from datagen.sim.rotations import heading_quat, quat_conj, quat_mul, quat_to_euler_xyz

FRAME = "relative to the robot's heading frame"
TITLE = f"object roll / pitch / yaw {FRAME}"


def object_angles(root_quat: np.ndarray, object_quat: np.ndarray) -> np.ndarray:
    """Object roll, pitch, yaw (rad, ``Rz · Ry · Rx``) in the heading frame of
    the robot's pelvis, for quaternions (..., 4) of both: (..., 3)."""
    rel = quat_mul(quat_conj(heading_quat(root_quat)), object_quat)
    return quat_to_euler_xyz(rel)
