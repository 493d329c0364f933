"""Grasp candidates checked on the rig: the arms' reach under IK and collisions over the gait.

``objects.grasps`` ranks candidates from geometry alone. Here each of the best is
tried on the G1: the robot is posed as it is while walking, turning and
side-stepping under the locomotion policy (poses recorded once from the real
policy), the arms are solved onto the palms with the episode's own bimanual IK,
and MuJoCo's collision detection measures how deep the object's hulls go into
the robot (hands excluded: they hold it) and how far the arm joints stay from
their limits. A candidate whose object touches the body is moved forward, up to
the arms' reach, before it is given up. :func:`plan_build` builds a mesh with
the best candidate that passes and records every check in the build.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.command_tracking import CommandTracker
from datagen.sim.ik import BimanualIK, IKConfig, pose_matrix
from datagen.sim.locomotion import LocomotionPolicy
from datagen.sim.policy_config import resolve_policy
from datagen.sim.recorder import Contacts
from datagen.sim.rig import DECIMATION, RigBuilder, RigConfig
from datagen.sim.rotations import heading_quat, mat_to_quat, quat_conj, quat_mul
from datagen.sim.scene import build_scene

log = logging.getLogger(__name__)

#: Gait segments whose poses the object must clear: (vx, vy, yaw rate), seconds.
GAIT = (((0.5, 0.0, 0.0), 3.0), ((0.0, 0.0, 0.6), 3.0), ((0.0, 0.25, 0.0), 2.0),
        ((0.0, -0.25, 0.0), 2.0))
SAMPLE_EVERY = 10  # control steps (0.2 s)
#: Pass marks, as the Stage-1 gates bound them (datagen.demos.recipe.GateSpec).
MAX_PENETRATION = 0.005
MAX_IK_POSITION = 0.03
MAX_IK_ORIENTATION = 0.35
FORWARD_STEP = 0.04
HANDS_X_MAX = 0.50
CHECKED = 6  # candidates tried on the rig, best geometric cost first


@dataclass(frozen=True)
class GaitPose:
    root_height: float
    root_quat: np.ndarray  # heading removed: roll and pitch only
    joints: np.ndarray  # (29,)


@functools.lru_cache(maxsize=1)
def gait_poses() -> tuple[GaitPose, ...]:
    """Poses of the G1 under the locomotion policy, arms masked in a carrying pose,
    while it walks, turns and side-steps (deterministic: no randomisation)."""
    from datagen.sim.carry_arms import carry_arm_targets, walk_step

    cfg = resolve_policy("ppo")
    rig = RigBuilder(RigConfig(kp=cfg.kp, kd=cfg.kd)).compile()
    data = rig.make_data()
    rig.reset(data)
    loco = LocomotionPolicy(cfg, num_envs=1, arm_mask=True)
    tracker = CommandTracker(1, dt=rig.model.opt.timestep * DECIMATION)
    arms = carry_arm_targets()
    out = [GaitPose(float(data.qpos[2]), np.array([1.0, 0, 0, 0]), rig.joint_pos(data).copy())]
    step = 0
    for command, seconds in GAIT:
        desired = np.asarray(command, float)[None]
        for _ in range(int(round(seconds * 50))):
            walk_step(rig, data, loco, desired=desired, tracker=tracker, arm_targets=arms)
            step += 1
            if step % SAMPLE_EVERY == 0:
                root = rig.root_pose(data)
                q = root[3:7]
                level = quat_mul(quat_conj(heading_quat(q)), q)  # roll and pitch only
                out.append(GaitPose(float(root[2]), level / np.linalg.norm(level),
                                    rig.joint_pos(data).copy()))
    return tuple(out)


def _object_pose(build, cand: dict[str, Any], hands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``build``'s body in the heading frame that realises candidate ``cand``
    (whose rotation is from the mesh's input frame; the build is already turned by its
    own chosen rotation, ``build_rot``)."""
    build_rot = np.asarray(build.meta["grasp_plan"]["chosen"]["rotation"], float)
    rel = np.asarray(cand["rotation"], float) @ build_rot.T
    quat = mat_to_quat(rel)
    mid = (np.asarray(cand["left"]) + np.asarray(cand["right"])) / 2
    return hands - mid, quat


def check_candidate(build, cand: dict[str, Any], *, index: int) -> dict[str, Any]:
    """One candidate on the rig: the nearest carry pose (moving the hands forward from
    the planned one) at which the object clears the robot over every gait pose and
    the IK reaches both palms; the figures of the best pose tried."""
    hands0 = np.asarray(cand["hands"], float)
    tried: dict[str, Any] = {}
    x = float(hands0[0])
    while x <= HANDS_X_MAX + 1e-9:
        hands = np.array([x, hands0[1], hands0[2]])
        res = _check_at(build, cand, hands)
        res |= {"index": index, "hands": hands.round(4).tolist()}
        if not tried or res["max_penetration"] < tried["max_penetration"]:
            tried = res
        if res["passed"] or res["ik_position_error"] > MAX_IK_POSITION:
            return res  # passed, or out of reach: further forward only reaches worse
        x += FORWARD_STEP
    return tried


def _check_at(build, cand: dict[str, Any], hands: np.ndarray) -> dict[str, Any]:
    pos, quat = _object_pose(build, cand, hands)
    scene = _scene(build)
    rig, m = scene.rig, scene.rig.model
    data = mujoco.MjData(m)
    ik = BimanualIK(rig, IKConfig(), dt=0.02)
    # Palms level and aligned with the heading frame, as the candidates assume;
    # targets and object stay fixed in the heading frame while the pelvis rolls,
    # pitches and bobs through the gait, as in an episode.
    mid = (np.asarray(cand["left"], float) + np.asarray(cand["right"], float)) / 2
    targets = {side: pose_matrix(hands + np.asarray(cand[side], float) - mid,
                                 np.array([1.0, 0.0, 0.0, 0.0])) for side in ("left", "right")}
    contacts = Contacts(scene)
    arm_adr = rig.qpos_adr[list(g1.ARM_JOINTS)]
    lim = m.jnt_range[[m.joint(g1.JOINT_NAMES[i]).id for i in g1.ARM_JOINTS]]
    depth, pe, oe, margin = 0.0, 0.0, 0.0, np.inf
    for k, pose in enumerate(gait_poses()):
        _pose_scene(scene, data, pose, pos, quat)
        _solve_arms(ik, data, targets, 40 if k == 0 else 8)
        data.qpos[arm_adr] = ik.arm_q
        mujoco.mj_forward(m, data)
        depth = max(depth, contacts.read(data)[1])
        p_err, o_err = ik.errors(targets)
        pe, oe = max(pe, p_err), max(oe, o_err)
        margin = min(margin, float(np.min(np.minimum(ik.arm_q - lim[:, 0], lim[:, 1] - ik.arm_q))))
    passed = depth <= MAX_PENETRATION and pe <= MAX_IK_POSITION and oe <= MAX_IK_ORIENTATION
    reason = ""
    if depth > MAX_PENETRATION:
        reason = f"the object goes {depth * 100:.1f} cm into the robot over the gait"
    elif pe > MAX_IK_POSITION or oe > MAX_IK_ORIENTATION:
        reason = f"the arms miss the palms by {pe * 100:.1f} cm / {oe:.2f} rad"
    return {"passed": passed, "max_penetration": round(depth, 5),
            "ik_position_error": round(pe, 5), "ik_orientation_error": round(oe, 4),
            "joint_limit_margin": round(float(margin), 4), "reason": reason}


def _pose_scene(scene, data: mujoco.MjData, pose: GaitPose, obj_pos: np.ndarray,
                obj_quat: np.ndarray) -> None:
    """The robot in ``pose`` at the origin, facing +x, and the object at its pose."""
    rig = scene.rig
    rig.reset(data, pos=(0.0, 0.0, pose.root_height), yaw=0.0)
    data.qpos[rig.root_qpos_adr + 3:rig.root_qpos_adr + 7] = pose.root_quat
    data.qpos[rig.qpos_adr] = pose.joints
    oq = scene.object_qpos_adr
    data.qpos[oq:oq + 3] = obj_pos
    data.qpos[oq + 3:oq + 7] = obj_quat


def _solve_arms(ik: BimanualIK, data: mujoco.MjData, targets: dict[str, np.ndarray],
                iterations: int) -> None:
    """``iterations`` IK steps of the arms onto ``targets`` from the posed robot."""
    ik.set_posture(data.qpos.copy())
    for _ in range(iterations):
        ik.solve(data.qpos, targets)


@functools.lru_cache(maxsize=4)
def _scene_for(build_dir: str, build_hash: str):
    from objects import load_build

    cfg = resolve_policy("ppo")
    return build_scene(load_build(build_dir), config=RigConfig(kp=cfg.kp, kd=cfg.kd),
                       object_pos=(0.5, 0.0, 1.0), object_quat=(1.0, 0.0, 0.0, 0.0))


def _scene(build):
    return _scene_for(str(build.dir), build.build_hash)


def check_candidates(build, *, count: int = CHECKED, enough: int = 2) -> list[dict[str, Any]]:
    """Rig checks of ``build``'s planned candidates in rank order, at most ``count``,
    stopping once ``enough`` have passed (the choice and its runner-up)."""
    out = []
    for i, cand in enumerate(build.meta["grasp_plan"]["candidates"][:count]):
        res = check_candidate(build, cand, index=i)
        log.info("grasp candidate %d (%s, %s): %s", i, cand["kind"], cand["orientation"],
                 "passed" if res["passed"] else res["reason"])
        out.append(res)
        if sum(c["passed"] for c in out) >= enough:
            break
    return out


def choose(checks: list[dict[str, Any]]) -> int | None:
    """The best-ranked candidate that passed, else None."""
    return next((c["index"] for c in checks if c["passed"]), None)


def plan_build(source: str | Path, **build_kwargs: Any):
    """Build ``source``; a mesh without given grasps gets the best planned grasp that
    passes the rig checks (the checks recorded in its build metadata)."""
    from objects import ObjectError, build_object

    first = build_object(source, **build_kwargs)
    if first.meta.get("grasp_source") != "planned":
        return first
    checks = check_candidates(first)
    choice = choose(checks)
    if choice is None:
        why = "; ".join(f"{c['index']}: {c['reason']}" for c in checks)
        raise ObjectError(
            f"no planned grasp of {first.name!r} passes on the rig ({why}); pass grasps "
            "(--grasp left=X,Y,Z --grasp right=X,Y,Z) or --rotate the mesh"
        )
    return build_object(source, **build_kwargs, grasp_choice=choice, grasp_checks=checks)


@dataclass(frozen=True)
class StandingCarry:
    """The G1 standing with ``build`` held in its planned carry pose (world frame,
    robot at the origin facing +x)."""

    root_pose: np.ndarray  # (7,) pelvis position + quaternion
    joint_pos: np.ndarray  # (29,)
    object_pose: np.ndarray  # (7,)
    palm_targets: dict[str, np.ndarray]  # 4x4 palm-site poses
    ik_position_error: float


def standing_carry(build, *, hands: np.ndarray | None = None) -> StandingCarry:
    """Solve the arms onto ``build``'s grasp frames at its carry pose (or ``hands``)."""
    pose = gait_poses()[0]
    hands = build.carry_hands if hands is None else np.asarray(hands, float)
    grasp = build.grasp_frames
    mid = (grasp["left"][0] + grasp["right"][0]) / 2
    obj_pos = hands - mid
    obj_quat = np.array([1.0, 0.0, 0.0, 0.0])
    scene = _scene(build)
    data = mujoco.MjData(scene.rig.model)
    _pose_scene(scene, data, pose, obj_pos, obj_quat)
    targets = {s: pose_matrix(obj_pos + grasp[s][0], grasp[s][1]) for s in ("left", "right")}
    ik = BimanualIK(scene.rig, IKConfig(), dt=0.02)
    _solve_arms(ik, data, targets, 60)
    joints = pose.joints.copy()
    joints[list(g1.ARM_JOINTS)] = ik.arm_q
    root = np.concatenate([[0.0, 0.0, pose.root_height], [1.0, 0.0, 0.0, 0.0]])
    return StandingCarry(root, joints, np.concatenate([obj_pos, obj_quat]), targets,
                         ik.errors(targets)[0])
