"""``haul rig walk``: the G1 walking on a velocity command under the locomotion policy."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from datagen.sim.carry_arms import carry_arm_targets, walk_step
from datagen.sim.command_tracking import CommandTracker
from datagen.sim.locomotion import LocomotionPolicy
from datagen.sim.policy_config import LocoPolicyConfig, resolve_policy
from datagen.sim.rig import DECIMATION, Rig, RigBuilder, RigConfig
from datagen.sim.rotations import wrap_angle, yaw_of

ARM_MODES = ("default", "carry")


@dataclass
class WalkResult:
    command: list[float]
    seconds: float
    arms: str
    policy: str
    closed_loop: bool
    distance: float
    mean_speed: float
    heading_drift: float
    min_pelvis_height: float
    fell: bool
    final_position: list[float]
    wall_s: float
    real_time_factor: float

    def to_dict(self) -> dict:
        return asdict(self)


def simulate_walk(
    command: tuple[float, float, float],
    *,
    seconds: float = 20.0,
    arms: str = "default",
    policy: str | LocoPolicyConfig = "ppo",
    fall_height: float = 0.5,
    closed_loop: bool = True,
) -> WalkResult:
    """Walk on a desired (vx, vy, yaw rate); ``closed_loop`` wraps the policy in a
    ``CommandTracker`` so the robot reaches the desired speed and heading."""
    if arms not in ARM_MODES:
        raise ValueError(f"unknown arm mode {arms!r}; choose one of {', '.join(ARM_MODES)}")
    if not seconds > 0:
        raise ValueError(f"--seconds must be > 0, got {seconds}")
    cfg = policy if isinstance(policy, LocoPolicyConfig) else resolve_policy(policy)
    rig = RigBuilder(RigConfig(kp=cfg.kp, kd=cfg.kd)).compile()
    data = rig.make_data()
    rig.reset(data)
    loco = LocomotionPolicy(cfg, num_envs=1, arm_mask=(arms == "carry"))
    desired = np.asarray(command, dtype=float)[None]
    loco.set_command(desired, strict=True)
    tracker = CommandTracker(1, dt=rig.model.opt.timestep * DECIMATION)
    carry = carry_arm_targets()
    start = rig.root_pose(data)
    start_yaw = float(yaw_of(start[3:7]))
    n_ctrl = int(round(seconds / (rig.model.opt.timestep * DECIMATION)))
    min_h = float("inf")
    fell = False
    t0 = time.perf_counter()
    for _ in range(n_ctrl):
        walk_step(rig, data, loco, desired=desired, tracker=tracker if closed_loop else None,
                  arm_targets=carry if arms == "carry" else None)
        h = float(data.qpos[rig.root_qpos_adr + 2])
        min_h = min(min_h, h)
        if h < fall_height:
            fell = True
            break
    wall = time.perf_counter() - t0
    end = rig.root_pose(data)
    sim_s = float(data.time)
    # Heading drift: how far the heading has turned beyond what the yaw-rate
    # command asked for.
    expected_yaw = start_yaw + command[2] * sim_s
    drift = float(abs(wrap_angle(yaw_of(end[3:7]) - expected_yaw)))
    dist = float(np.linalg.norm(end[:2] - start[:2]))
    return WalkResult(
        command=[float(c) for c in command],
        seconds=sim_s,
        arms=arms,
        policy=cfg.name,
        closed_loop=closed_loop,
        distance=dist,
        mean_speed=dist / sim_s if sim_s > 0 else 0.0,
        heading_drift=drift,
        min_pelvis_height=min_h,
        fell=fell,
        final_position=end[:3].tolist(),
        wall_s=wall,
        real_time_factor=sim_s / wall if wall > 0 else float("inf"),
    )


def bare_step_rate(rig: Rig | None = None, *, steps: int = 4000) -> float:
    """Physics steps per second of plain ``mj_step`` on the rig's model, standing."""
    rig = rig or RigBuilder().compile()
    data = rig.make_data()
    rig.reset(data)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(rig.model, data)
    return steps / (time.perf_counter() - t0)
