"""Replay a reference with an exported tracker on haul's own rig (``haul rig track``).

One MuJoCo world, the rig exactly as the demonstrations and training use it,
the tracker run from its ONNX through ``datagen.sim.tracking_policy``. The robot
starts in the reference's state at ``start`` and follows it until the end
(or ``seconds``); a fall ends it early. Reported: torso (anchor) position
error in metres (global, so drift counts), joint position error (L2 over the
29 joints, rad), and whether and when it fell (the training terminations:
torso height off by 0.25 m or tilt off by 0.8).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.rig import DECIMATION, RigBuilder
from datagen.sim.tracking_policy import TrackerInputs, TrackingPolicy
from learning import terms
from learning.motion import Motion
from learning.track_env import TRACKED_BODIES, TrackTerminationConfig, tracker_rig_config


@dataclass
class ReplayResult:
    episode_index: int
    start_s: float
    seconds: float  # simulated before the end or the fall
    reference_seconds: float  # what was asked
    fell: bool
    anchor_pos_error: float  # m, mean
    anchor_pos_error_max: float
    joint_pos_error: float  # rad, mean L2 over 29 joints
    steps_per_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def replay(policy: TrackingPolicy | str | Path, motion: Motion, *, start: int = 0,
           seconds: float | None = None, record: bool = False
           ) -> tuple[ReplayResult, dict[str, np.ndarray] | None]:
    import time

    if not isinstance(policy, TrackingPolicy):
        policy = TrackingPolicy(policy, num_envs=1)
    if "body_pos" not in motion.arrays:
        motion.add_body_kinematics(TRACKED_BODIES)
    rc = tracker_rig_config()
    rig = RigBuilder(rc).compile()
    m = rig.model
    if not (np.allclose(policy.kp, rig.kp, rtol=1e-4) and np.allclose(policy.kd, rig.kd, rtol=1e-4)):
        raise ValueError(f"{policy.path}: its kp/kd differ from the rig's PD gains")
    d = mujoco.MjData(m)
    A = TRACKED_BODIES.index(g1.ANCHOR_BODY)
    arr = motion.arrays
    start = int(np.clip(start, 0, motion.length - 2))
    end = motion.length - 1 if seconds is None else min(motion.length - 1,
                                                        start + int(round(seconds * 50)))
    a, v = rig.root_qpos_adr, rig.root_qvel_adr
    d.qpos[a:a + 7] = arr["root_pose"][start]
    d.qpos[rig.qpos_adr] = arr["joint_pos"][start]
    d.qvel[v:v + 6] = arr["root_vel"][start]
    d.qvel[rig.qvel_adr] = arr["joint_vel"][start]
    d.ctrl[rig.ctrl_idx] = arr["joint_pos"][start]
    mujoco.mj_forward(m, d)
    policy.reset()
    tc = TrackTerminationConfig()
    anchor_err, joint_err = [], []
    rec: dict[str, list] = {"root_pose": [], "joint_pos": [], "action": []}
    fell = False
    t_wall = time.perf_counter()
    k = start
    for k in range(start, end):
        ref_anchor = arr["body_pos"][k, A]
        ref_quat = arr["body_quat"][k, A]
        inputs = TrackerInputs(
            root_quat=d.qpos[None, a + 3:a + 7].copy(), root_lin_vel=d.qvel[None, v:v + 3].copy(),
            root_ang_vel=d.qvel[None, v + 3:v + 6].copy(),
            joint_pos=d.qpos[None, rig.qpos_adr], joint_vel=d.qvel[None, rig.qvel_adr],
            anchor_pos=d.xpos[None, rig.torso_id].copy(),
            anchor_quat=d.xquat[None, rig.torso_id].copy(),
            ref_joint_pos=arr["joint_pos"][None, k], ref_joint_vel=arr["joint_vel"][None, k],
            ref_anchor_pos=ref_anchor[None], ref_anchor_quat=ref_quat[None])
        anchor_err.append(float(np.linalg.norm(d.xpos[rig.torso_id] - ref_anchor)))
        joint_err.append(float(np.linalg.norm(d.qpos[rig.qpos_adr] - arr["joint_pos"][k])))
        if (abs(d.xpos[rig.torso_id][2] - ref_anchor[2]) > tc.anchor_height
                or terms.tilt_deviation(d.xquat[rig.torso_id], ref_quat) > tc.anchor_tilt):
            fell = True
            break
        targets = policy.act(inputs)[0]
        if record:
            rec["root_pose"].append(d.qpos[a:a + 7].copy())
            rec["joint_pos"].append(d.qpos[rig.qpos_adr].copy())
            rec["action"].append(targets.copy())
        d.ctrl[rig.ctrl_idx] = targets
        for _ in range(DECIMATION):
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
    wall = time.perf_counter() - t_wall
    steps = len(anchor_err)
    res = ReplayResult(
        episode_index=motion.episode_index, start_s=start / 50, seconds=steps / 50,
        reference_seconds=(end - start) / 50, fell=fell,
        anchor_pos_error=float(np.mean(anchor_err)), anchor_pos_error_max=float(np.max(anchor_err)),
        joint_pos_error=float(np.mean(joint_err)), steps_per_s=steps / max(wall, 1e-9))
    return res, ({k2: np.array(v2) for k2, v2 in rec.items()} if record else None)


def evaluate_tracker(policy_path: str | Path, motions: list[Motion], *, window_s: float = 10.0
                     ) -> dict:
    """Held-out tracking: each motion replayed whole, and in ``window_s`` windows
    starting every ``window_s`` seconds. Means over runs; fall rate over runs."""
    policy = TrackingPolicy(policy_path, num_envs=1)
    full = [replay(policy, mo)[0] for mo in motions]
    windows = []
    for mo in motions:
        step = int(window_s * 50)
        for s in range(0, mo.length - step, step):
            windows.append(replay(policy, mo, start=s, seconds=window_s)[0])

    def summary(rs: list[ReplayResult]) -> dict:
        return {
            "runs": len(rs),
            "fall_rate": float(np.mean([r.fell for r in rs])) if rs else float("nan"),
            "anchor_pos_error": float(np.mean([r.anchor_pos_error for r in rs])),
            "joint_pos_error": float(np.mean([r.joint_pos_error for r in rs])),
            "seconds_tracked": float(np.mean([r.seconds for r in rs])),
            "reference_seconds": float(np.mean([r.reference_seconds for r in rs])),
        }

    return {"policy": str(policy_path), "episodes": [mo.episode_index for mo in motions],
            "full": summary(full), f"windows_{window_s:g}s": summary(windows),
            "full_runs": [r.to_dict() for r in full]}


def tracker_table(doc: dict) -> str:
    """Markdown table of an ``evaluate_tracker`` result."""
    rows = ["| runs | references | fall rate | tracked (s) | of (s) | anchor pos error (m) "
            "| joint pos error (rad) |", "|---|---|---|---|---|---|---|"]
    for key in [k for k in doc if k == "full" or k.startswith("windows_")]:
        s = doc[key]
        label = "whole episodes" if key == "full" else key.replace("windows_", "") + " windows"
        rows.append(f"| {s['runs']} | {label} | {s['fall_rate']:.0%} | {s['seconds_tracked']:.1f} "
                    f"| {s['reference_seconds']:.1f} | {s['anchor_pos_error']:.3f} "
                    f"| {s['joint_pos_error']:.3f} |")
    return "\n".join(rows)


def learning_curves(run_meta: dict, path: Path) -> Path:
    """PNG of a run's curve (reward, episode length, fall rate against env-steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = run_meta.get("curve", [])
    x = np.array([c["env_steps"] for c in curve]) / 1e6
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, label in zip(axes, ("reward", "episode_length_s", "fall_rate"),
                              ("mean episode return", "mean episode length (s)",
                               "episodes ending in a fall"), strict=True):
        ax.plot(x, [c[key] for c in curve])
        ax.set_xlabel("env-steps (M), warm start included")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"haul base tracker: {run_meta.get('iterations')} PPO iterations, "
                 f"{run_meta.get('wall_s', 0) / 3600:.2f} h on {run_meta.get('device')}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
