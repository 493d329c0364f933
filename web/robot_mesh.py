"""The G1's visual meshes, taken from the rig's compiled MuJoCo model, and the
forward kinematics that places them.

Each robot body gets one mesh per material (its visual mesh geoms merged and
expressed in the body frame), so a frame of playback is one pose per body.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.kinematics import body_poses, robot_rig
from datagen.sim.rig import Rig
from datagen.sim.rotations import quat_rotate, quat_to_mat

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BodyMesh:
    body: str
    vertices: np.ndarray  # (V, 3) float32, body frame
    faces: np.ndarray  # (F, 3) uint32
    rgb: tuple[int, int, int]


@cache
def robot_meshes() -> tuple[BodyMesh, ...]:
    """Visual meshes of every robot body of the rig, in body frames."""
    rig = robot_rig()
    m = rig.model
    robot = set(int(b) for b in rig.robot_body_ids)
    parts: dict[tuple[int, tuple[int, int, int]], list[tuple[np.ndarray, np.ndarray]]] = {}
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or int(m.geom_bodyid[g]) not in robot:
            continue
        if m.geom_contype[g] or m.geom_conaffinity[g]:
            continue  # collision geoms; the visual ones do not collide
        mid = int(m.geom_dataid[g])
        v0, nv = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        f0, nf = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        verts = m.mesh_vert[v0:v0 + nv] @ quat_to_mat(m.geom_quat[g]).T + m.geom_pos[g]
        faces = m.mesh_face[f0:f0 + nf]
        rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
        rgb = tuple(int(round(255 * c)) for c in rgba[:3])
        parts.setdefault((int(m.geom_bodyid[g]), rgb), []).append((verts, faces))
    out = []
    for (bid, rgb), items in sorted(parts.items()):
        offset = 0
        vs, fs = [], []
        for v, f in items:
            vs.append(v)
            fs.append(f + offset)
            offset += len(v)
        out.append(BodyMesh(m.body(bid).name, np.concatenate(vs).astype(np.float32),
                            np.concatenate(fs).astype(np.uint32), rgb))
    log.debug("G1 meshes: %d parts, %d faces", len(out), sum(len(b.faces) for b in out))
    return tuple(out)


def body_names() -> list[str]:
    """Robot bodies in model order (pelvis first)."""
    rig = robot_rig()
    return [rig.model.body(int(i)).name for i in rig.robot_body_ids]


@dataclass
class RobotTrajectory:
    """Body poses of a whole episode, from the recorded root and joint states."""

    bodies: list[str]
    pos: np.ndarray  # (T, B, 3)
    wxyz: np.ndarray  # (T, B, 4)
    joint_anchor: np.ndarray  # (T, 29, 3) world position of each joint axis

    @property
    def n_frames(self) -> int:
        return len(self.pos)


def robot_trajectory(root_pose: np.ndarray, joint_pos: np.ndarray, *,
                     rig: Rig | None = None) -> RobotTrajectory:
    """Forward kinematics of every frame (datagen.sim.kinematics.body_poses)."""
    rig = rig or robot_rig()
    m = rig.model
    names = [m.body(int(i)).name for i in rig.robot_body_ids]
    pos, quat = body_poses(root_pose, joint_pos, rig=rig)
    col = {int(b): k for k, b in enumerate(rig.robot_body_ids)}
    jids = [m.joint(j).id for j in g1.JOINT_NAMES]
    child = np.array([col[int(m.jnt_bodyid[j])] for j in jids])
    local = m.jnt_pos[jids]  # (29, 3) in the child body frame
    q = quat[:, child]  # (T, 29, 4)
    anchor = pos[:, child] + quat_rotate(q, np.broadcast_to(local, q.shape[:-1] + (3,)))
    return RobotTrajectory(names, pos, quat, anchor)
