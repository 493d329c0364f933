"""The G1 under the locomotion policy with its arms held in a fixed carrying pose: the
pose, the policy's view of the robot, the arms' gravity feed-forward, and one control
step of all three."""

from __future__ import annotations

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.locomotion import RobotState
from datagen.sim.rig import DECIMATION, Rig

# A fixed forward carrying pose for both arms (shoulder pitch, roll, yaw,
# elbow, wrist roll, pitch, yaw): forearms level in front of the chest, palms
# about 0.4 m apart, as if holding a bar.
CARRY_ARM_LEFT = (-0.45, 0.25, 0.0, 0.65, 0.0, 0.0, 0.0)
CARRY_ARM_RIGHT = (-0.45, -0.25, 0.0, 0.65, 0.0, 0.0, 0.0)


def carry_arm_targets() -> np.ndarray:
    return np.array(CARRY_ARM_LEFT + CARRY_ARM_RIGHT)


def robot_state(rig: Rig, data: mujoco.MjData) -> RobotState:
    root = rig.root_pose(data)
    return RobotState(
        joint_pos=rig.joint_pos(data)[None],
        joint_vel=rig.joint_vel(data)[None],
        root_quat=root[None, 3:7],
        root_ang_vel=rig.root_ang_vel_body(data)[None],
        root_lin_vel=rig.root_lin_vel_world(data)[None],
    )


def apply_arm_gravity_compensation(rig: Rig, data: mujoco.MjData) -> None:
    """Feed-forward the arm joints' bias forces (gravity, Coriolis) as applied forces."""
    data.qfrc_applied[:] = 0.0
    data.qfrc_applied[rig.arm_dofs] = data.qfrc_bias[rig.arm_dofs]


def walk_step(rig: Rig, data: mujoco.MjData, loco, *, desired: np.ndarray | None = None,
              tracker=None, arm_targets: np.ndarray | None = None) -> None:
    """One control step of the locomotion policy ``loco`` on ``rig``: its command closed
    on ``desired`` through ``tracker`` when one is given, the arms held at
    ``arm_targets`` (masked from the policy, gravity fed forward) when given."""
    state = robot_state(rig, data)
    if tracker is not None:
        loco.set_command(tracker.command(desired, state.root_quat, state.root_lin_vel))
    targets = loco.act(state)[0]
    if arm_targets is not None:
        targets[list(g1.ARM_JOINTS)] = arm_targets
    rig.set_targets(data, targets)
    for _ in range(DECIMATION):
        if arm_targets is not None:
            apply_arm_gravity_compensation(rig, data)
        mujoco.mj_step(rig.model, data)
