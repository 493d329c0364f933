"""What the arm motors must hold of an object carried still, and the mass where that
exceeds their effort limits.

At a carry pose (a reference frame: robot joints, root and object pose) each hand
holds a share of the object's weight: the vertical forces split by the lever rule
along the line between the grasp sites, and the moment that split leaves (a centre
of mass ahead of or behind that line) shared equally as torques. Through each
grasp site's Jacobian those wrenches are the static torques the arm joints must
apply per kilogram. The arms' own weight is carried by the feed-forward
(``qfrc_bias`` on the arm joints), so the motors' effort limits bound the payload
alone: the heaviest mass is the smallest effort / (torque per kg) over the arm
joints. Past it no policy can hold the object still in that pose, however it walks.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.rig import RigConfig
from datagen.sim.scene import build_scene

GRAVITY = 9.81
ARMS = list(g1.ARM_JOINTS)


@dataclass(frozen=True)
class ArmLoad:
    """Static arm-joint torques of a carried object, per kilogram, at one pose."""

    torque_per_kg: np.ndarray  # (len(ARM_JOINTS),) N m/kg, |torque| per arm joint
    effort: np.ndarray  # (len(ARM_JOINTS),) N m, the joints' effort limits
    hand_force_per_kg: np.ndarray  # (2,) N/kg, left and right hand's vertical share

    def _masses(self) -> np.ndarray:
        """Per arm joint, the mass whose static torque reaches its effort limit."""
        with np.errstate(divide="ignore"):
            return np.where(self.torque_per_kg > 0, self.effort / self.torque_per_kg, np.inf)

    @property
    def max_mass(self) -> float:
        """The heaviest object the arms hold still at this pose (kg; inf if none binds)."""
        return float(self._masses().min())

    @property
    def limiting_joint(self) -> str:
        return g1.JOINT_NAMES[ARMS[int(np.argmin(self._masses()))]]

    def explain(self, mass: float) -> str:
        """One sentence on why ``mass`` is beyond the arms (empty when it is not)."""
        if mass <= self.max_mass:
            return ""
        j = int(np.argmin(self._masses()))
        need = mass * float(self.torque_per_kg[j])
        return (f"holding it still at {mass:g} kg takes {need:.1f} N·m of "
                f"{self.limiting_joint}, past its {self.effort[j]:.0f} N·m effort limit "
                f"(the arms hold at most {self.max_mass:.1f} kg in the carry pose)")


def hand_wrenches(p_left: np.ndarray, p_right: np.ndarray, com: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per kilogram: each hand's force (2, 3) and torque (2, 3) on the object that
    hold it still. Vertical forces by the lever rule along the hands' horizontal
    line; the moment left (about that line) shared equally."""
    u = (p_right - p_left)[:2]
    span = float(np.linalg.norm(u))
    s = float(np.clip(np.dot(com[:2] - p_left[:2], u) / span**2, 0.0, 1.0)) if span > 0 else 0.5
    force = np.zeros((2, 3))
    force[0, 2], force[1, 2] = GRAVITY * (1 - s), GRAVITY * s
    # About the centre of mass, where the weight acts: the hands' forces leave this.
    moment = np.cross(p_left - com, force[0]) + np.cross(p_right - com, force[1])
    torque = np.repeat((-moment / 2)[None], 2, axis=0)
    return force, torque


def static_arm_load(build, frames: list[dict], *, rig_config: RigConfig | None = None) -> ArmLoad:
    """``ArmLoad`` of ``build`` at the reference ``frames`` (``Motion.at`` dicts:
    root_pose, joint_pos, object_pose): each joint's median torque per kg over them."""
    config = rig_config or RigConfig()
    f0 = frames[0]
    scene = build_scene(build, config=config, object_pos=f0["object_pose"][:3],
                        object_quat=f0["object_pose"][3:], mass=1.0)
    rig, m = scene.rig, scene.rig.model
    d = mujoco.MjData(m)
    a, oq = rig.root_qpos_adr, scene.object_qpos_adr
    dofs = rig.qvel_adr[ARMS]
    per_frame, shares = [], []
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for f in frames:
        d.qpos[:] = m.qpos0
        d.qpos[a:a + 7] = f["root_pose"]
        d.qpos[rig.qpos_adr] = f["joint_pos"]
        d.qpos[oq:oq + 7] = f["object_pose"]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        sites = d.site_xpos[scene.grasp_site_ids]
        force, torque = hand_wrenches(sites[0], sites[1], d.xipos[scene.object_body])
        tau = np.zeros(m.nv)
        for h, hand in enumerate(rig.hand_ids):
            # The grasp sites sit on the object: the hand's own Jacobian at that point.
            mujoco.mj_jac(m, d, jp, jr, sites[h], hand)
            tau += jp.T @ force[h] + jr.T @ torque[h]
        per_frame.append(np.abs(tau[dofs]))
        shares.append(force[:, 2])
    return ArmLoad(np.median(per_frame, axis=0), np.asarray(rig.effort_limit[ARMS], dtype=float),
                   np.median(shares, axis=0))


def reference_arm_load(build, motion, *, frames: int = 12,
                       rig_config: RigConfig | None = None) -> ArmLoad:
    """``static_arm_load`` of ``build`` over ``frames`` frames spread along one
    reference ``motion`` (a ``learning.motion.Motion``)."""
    picks = [motion.at(int(t)) for t in np.linspace(0, motion.length - 1, frames)]
    return static_arm_load(build, picks, rig_config=rig_config)
