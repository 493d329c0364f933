"""Forward kinematics of recorded G1 states, on the rig's own model.

Datasets store the root pose and joint positions; body poses (for export,
the viewer and the motion library) are recomputed here with ``mj_kinematics``
on exactly the model that simulated them.
"""

from __future__ import annotations

from functools import cache

import mujoco
import numpy as np

from datagen.sim.rig import Rig, RigBuilder


@cache
def robot_rig() -> Rig:
    """The bare G1 rig (no object), built once per process."""
    return RigBuilder().compile()


def robot_body_names(rig: Rig | None = None) -> list[str]:
    rig = rig or robot_rig()
    return [rig.model.body(int(i)).name for i in rig.robot_body_ids]


def body_poses(root_pose: np.ndarray, joint_pos: np.ndarray, *, rig: Rig | None = None,
               bodies: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, B, 3) and quaternions wxyz (T, B, 4) of robot bodies.

    ``root_pose`` (T, 7) is the pelvis position + quaternion, ``joint_pos``
    (T, 29) in haul's joint order; ``bodies`` defaults to every robot body in
    model order (pelvis first)."""
    rig = rig or robot_rig()
    m = rig.model
    ids = (rig.robot_body_ids if bodies is None
           else np.array([m.body(b).id for b in bodies]))
    T = len(np.atleast_2d(root_pose))
    pos = np.empty((T, len(ids), 3))
    quat = np.empty((T, len(ids), 4))
    for t, d in _posed(rig, root_pose, joint_pos):
        pos[t] = d.xpos[ids]
        quat[t] = d.xquat[ids]
    return pos, quat


def _posed(rig: Rig, root_pose: np.ndarray, joint_pos: np.ndarray):
    """Yield (frame index, MjData with that frame's kinematics)."""
    m = rig.model
    d = mujoco.MjData(m)
    root_pose = np.atleast_2d(root_pose)
    joint_pos = np.atleast_2d(joint_pos)
    a = rig.root_qpos_adr
    for t in range(len(root_pose)):
        d.qpos[a:a + 7] = root_pose[t]
        d.qpos[rig.qpos_adr] = joint_pos[t]
        mujoco.mj_kinematics(m, d)
        yield t, d

