"""Recording an episode's frames from a simulated scene.

Stage 1 records its demonstrations with it and the policy evaluation records
its rollouts with it, so both give a dataset the same columns.
"""

from __future__ import annotations

import mujoco
import numpy as np

from datagen.sim import g1, stability
from datagen.sim.rig import CONTROL_DT
from datagen.sim.rotations import mat_to_quat, quat_rotate
from datagen.sim.scene import Scene, weld_pose_errors


def site_pose(data: mujoco.MjData, sid: int) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion wxyz) of site ``sid``, world frame."""
    return data.site_xpos[sid].copy(), mat_to_quat(data.site_xmat[sid].reshape(3, 3))


class Contacts:
    """Classifies the active contacts of a scene by what touches what."""

    def __init__(self, scene: Scene) -> None:
        m = scene.rig.model
        self.m = m
        body = m.geom_bodyid
        robot = set(int(b) for b in scene.rig.robot_body_ids)
        hands = set(m.body(b).id for b in g1.ANKLE_AND_HAND_BODIES if "wrist" in b)
        self.is_floor = np.zeros(m.ngeom, dtype=bool)
        self.is_floor[scene.rig.floor_geom] = True
        self.is_stand = np.zeros(m.ngeom, dtype=bool)
        self.is_stand[scene.stand_geoms] = True
        self.is_object = np.zeros(m.ngeom, dtype=bool)
        self.is_object[scene.object_geoms] = True
        self.is_robot_body = np.array([int(body[g]) in robot and int(body[g]) not in hands
                                       for g in range(m.ngeom)])
        self.foot_of = np.full(m.ngeom, -1)
        for i, fb in enumerate(scene.rig.foot_ids):
            self.foot_of[body == fb] = i
        self._ground = self.is_floor | self.is_stand

    def read(self, data: mujoco.MjData) -> tuple[np.ndarray, float, bool]:
        """(foot contact flags (2,), deepest object-robot penetration m, object on floor)."""
        feet = np.zeros(2, dtype=bool)
        if data.ncon == 0:
            return feet, 0.0, False
        # Every contact at once, in both orders (a contact names its geoms
        # in either order): one pass of array work instead of a Python loop.
        pair = data.contact.geom
        a = np.concatenate([pair[:, 0], pair[:, 1]])
        b = np.concatenate([pair[:, 1], pair[:, 0]])
        foot = self.foot_of[a]
        feet[foot[(foot >= 0) & self._ground[b]]] = True
        obj = self.is_object[a]
        hit = obj & self.is_robot_body[b]
        pen = max(0.0, float(-np.min(np.tile(data.contact.dist, 2)[hit]))) if hit.any() else 0.0
        obj_floor = bool(np.any(obj & self.is_floor[b]))
        return feet, pen, obj_floor


class EpisodeRecorder:
    """Per-frame arrays of one episode, filled one control step at a time.

    The caller writes what only it knows (action, command, targets, phase, ...)
    into the arrays directly; :meth:`observe` reads the simulated state, and
    :meth:`finish` adds the figures computed in bulk after the episode
    (combined CoM, capture point, support polygons and margin)."""

    def __init__(self, T: int) -> None:
        z = np.zeros
        self.n = T
        self.joint_pos = z((T, 29))
        self.joint_vel = z((T, 29))
        self.action = z((T, 29))
        self.torque = z((T, 29))
        self.root_pose = z((T, 7))
        self.root_vel = z((T, 6))
        self.anchor_pose = z((T, 7))
        self.anchor_vel = z((T, 6))
        self.object_pose = z((T, 7))
        self.object_vel = z((T, 6))
        self.hand_poses = z((T, 14))
        self.targets = z((T, 14))
        self.foot_poses = z((T, 14))
        self.contacts = z((T, 2))
        self.command = z((T, 3))
        self.policy_command = z((T, 3))
        self.hands_closed = z(T, dtype=bool)
        self.phase = z(T, dtype=np.int16)
        self.robot_com = z((T, 3))
        self.robot_com_vel = z((T, 3))
        self.penetration = z(T)
        self.object_floor = z(T, dtype=bool)
        # Weld error inputs; the errors themselves are computed in bulk by finish.
        self.wrist_pose = z((T, 2, 7))
        self.weld_rel = z((T, 2, 7))
        self.weld_active = z((T, 2), dtype=bool)
        self.ik_error = z(T)
        self.ref_pose = z((T, 3))

    def observe(self, k: int, scene: Scene, d: mujoco.MjData, contacts: Contacts) -> None:
        """Record the state in ``d`` as frame ``k``."""
        rig = scene.rig
        m = rig.model
        self.joint_pos[k] = rig.joint_pos(d)
        self.joint_vel[k] = rig.joint_vel(d)
        self.root_pose[k] = rig.root_pose(d)
        self.root_vel[k, :3] = rig.root_lin_vel_world(d)
        self.root_vel[k, 3:] = rig.root_ang_vel_body(d)
        tid = rig.torso_id
        self.anchor_pose[k, :3] = d.xpos[tid]
        self.anchor_pose[k, 3:] = d.xquat[tid]
        v6 = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, tid, v6, 0)
        self.anchor_vel[k, :3] = v6[3:]
        self.anchor_vel[k, 3:] = v6[:3]
        ob = scene.object_body
        self.object_pose[k, :3] = d.xpos[ob]
        self.object_pose[k, 3:] = d.xquat[ob]
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, ob, v6, 0)
        self.object_vel[k, :3] = v6[3:]
        self.object_vel[k, 3:] = v6[:3]
        for i, sid in enumerate(rig.palm_site_ids):
            p, q = site_pose(d, sid)
            self.hand_poses[k, 7 * i:7 * i + 3] = p
            self.hand_poses[k, 7 * i + 3:7 * i + 7] = q
        self.wrist_pose[k, :, :3] = d.xpos[rig.hand_ids]
        self.wrist_pose[k, :, 3:] = d.xquat[rig.hand_ids]
        self.weld_rel[k] = m.eq_data[scene.weld_ids, 3:10]
        self.weld_active[k] = d.eq_active[scene.weld_ids]
        feet_k = self.foot_poses[k].reshape(2, 7)  # a view: (foot, pos + quat)
        feet_k[:, :3] = d.xpos[rig.foot_ids]
        feet_k[:, 3:] = d.xquat[rig.foot_ids]
        feet, pen, obj_floor = contacts.read(d)
        self.contacts[k] = feet
        self.penetration[k] = pen
        self.object_floor[k] = obj_floor
        mujoco.mj_subtreeVel(m, d)
        self.robot_com[k] = d.subtree_com[rig.pelvis_id]
        self.robot_com_vel[k] = d.subtree_linvel[rig.pelvis_id]

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` frames (an episode that ended early)."""
        for k, v in list(vars(self).items()):
            if isinstance(v, np.ndarray) and len(v) == self.n:
                setattr(self, k, v[:n])
        self.n = n

    def finish(self, scene: Scene, build, *, mass: float) -> dict[str, np.ndarray]:
        """Every recorded array plus the stability figures, with the object at
        ``mass`` kg (its nominal mass: the demo simulates it massless)."""

        n = self.n
        out = {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        out["timestamp"] = np.arange(n) * CONTROL_DT
        out["weld"] = weld_pose_errors(self.wrist_pose, self.weld_rel, self.object_pose,
                                       self.weld_active)
        # Stability with the object's nominal (not simulated) mass.
        com_local = np.broadcast_to(build.com, (n, 3))
        oq = self.object_pose[:, 3:]
        r = quat_rotate(oq, com_local)
        obj_com = self.object_pose[:, :3] + r
        obj_com_vel = self.object_vel[:, :3] + np.cross(self.object_vel[:, 3:], r)
        c = stability.combined_com(scene.robot_mass, self.robot_com, mass, obj_com)
        cv = stability.combined_com(scene.robot_mass, self.robot_com_vel, mass, obj_com_vel)
        xi = stability.capture_point(c, cv)
        fp = self.foot_poses.reshape(n, 2, 7)
        corners = stability.foot_corners(fp[..., :3], fp[..., 3:])
        polys = [stability.support_polygon(corners[i], self.contacts[i] > 0) for i in range(n)]
        out["combined_com"] = c
        out["capture_point"] = xi
        out["support_margin"] = stability.margins(xi, polys)
        out["object_com"] = obj_com
        out["object_com_vel"] = obj_com_vel
        out["_polygons"] = polys  # type: ignore[assignment]
        # The static support polygon (both soles, as the reference method's
        # definition of unwieldy uses) for the critical mass.
        # A frame with both feet down (or neither) already has it.
        both = np.ones(2, dtype=bool)
        down = self.contacts > 0
        same = down.all(axis=1) | ~down.any(axis=1)
        out["_static_polygons"] = [polys[i] if same[i]  # type: ignore[assignment]
                                   else stability.support_polygon(corners[i], both)
                                   for i in range(n)]
        out["robot_mass"] = np.array(scene.robot_mass)
        return out
