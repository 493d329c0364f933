"""Writing Stage-1 episodes as LeRobot v3.0 datasets, through lerobot's own writer.

Crash safety comes from shards: each accepted episode is written as its own
small, finalized LeRobot dataset in a temporary folder and renamed into the
run's work folder only when complete. The published dataset is assembled from
complete shards with lerobot's ``aggregate_datasets`` into a staging folder
and swapped into place, so a reader never sees a half-written dataset.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import types
import warnings
from pathlib import Path

import numpy as np

from datagen.sim import g1

log = logging.getLogger(__name__)

FPS = 50
ROBOT_TYPE = "unitree_g1_29dof"
POSE = ["x", "y", "z", "qw", "qx", "qy", "qz"]
TWIST = ["vx", "vy", "vz", "wx", "wy", "wz"]


def _joint_names(suffix: str = "") -> list[str]:
    return [f"{j}{suffix}" for j in g1.JOINT_NAMES]


def _pair(prefix_l: str, prefix_r: str, fields: list[str]) -> list[str]:
    return [f"{prefix_l}_{f}" for f in fields] + [f"{prefix_r}_{f}" for f in fields]


# feature name -> (frames key, names, unit/meaning for the dataset card)
FEATURES: dict[str, tuple[str, list[str], str]] = {
    "observation.state": ("joint_pos", _joint_names(), "joint positions (rad)"),
    "observation.velocity": ("joint_vel", _joint_names(), "joint velocities (rad/s)"),
    "observation.effort": ("torque", _joint_names(), "joint torques from the PD actuators (N·m)"),
    "observation.root_pose": ("root_pose", POSE, "pelvis position (m) + quaternion wxyz, world"),
    "observation.root_velocity": ("root_vel", TWIST,
                                  "pelvis linear velocity (world, m/s) + angular (body, rad/s)"),
    "observation.anchor_pose": ("anchor_pose", POSE, "torso_link pose, world"),
    "observation.anchor_velocity": ("anchor_vel", TWIST, "torso_link velocity, world"),
    "observation.object_pose": ("object_pose", POSE, "object origin position + quaternion, world"),
    "observation.object_velocity": ("object_vel", TWIST,
                                    "object linear + angular velocity, world"),
    "observation.hand_poses": ("hand_poses", _pair("left_palm", "right_palm", POSE),
                               "palm site poses, world"),
    "observation.grasp_targets": ("targets", _pair("left_target", "right_target", POSE),
                                  "IK targets of the palm sites, world"),
    "observation.foot_poses": ("foot_poses", _pair("left_foot", "right_foot", POSE),
                               "ankle-roll link poses, world"),
    "observation.contacts": ("contacts", ["left_foot", "right_foot"], "foot in contact (0/1)"),
    "observation.command": ("command", ["vx", "vy", "yaw_rate"],
                            "path velocity command, heading frame (m/s, rad/s)"),
    "observation.policy_command": ("policy_command", ["vx", "vy", "yaw_rate"],
                                   "command sent to the locomotion policy after path tracking"),
    "observation.hand_state": ("hands_closed", ["closed"], "hands closed (grasp welds on)"),
    "observation.task_phase": ("phase", ["phase"], "task-script phase index (see card)"),
    "observation.com": ("combined_com", ["x", "y", "z"],
                        "combined robot + object CoM at the nominal mass (m)"),
    "observation.robot_com": ("robot_com", ["x", "y", "z"], "robot-only CoM (m)"),
    "observation.robot_com_velocity": ("robot_com_vel", ["vx", "vy", "vz"],
                                       "robot-only CoM velocity (m/s)"),
    "observation.capture_point": ("capture_point", ["x", "y"],
                                  "combined capture point ξ = c + ċ/ω₀ (m)"),
    "observation.support_margin": ("support_margin", ["margin"],
                                   "signed distance of ξ to the support polygon (m, + inside)"),
    "action": ("action", _joint_names(), "joint position targets sent to the PD actuators (rad)"),
}


def features() -> dict[str, dict]:
    return {
        name: {"dtype": "float32", "shape": (len(names),), "names": names}
        for name, (_, names, _) in FEATURES.items()
    }


def frame_arrays(frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    n = len(frames["timestamp"])
    out = {}
    for name, (key, names, _) in FEATURES.items():
        v = np.asarray(frames[key], dtype=np.float32).reshape(n, -1)
        if v.shape[1] != len(names):
            raise ValueError(f"{name}: {v.shape[1]} values per frame, expected {len(names)}")
        out[name] = v
    return out


_PATCHED = False


def quiet_lerobot() -> None:
    """Keep lerobot's torchcodec fallback traceback and datasets' progress bars
    out of haul's output, and skip lerobot's per-row image embedding when a
    dataset has no image features."""
    global _PATCHED
    warnings.filterwarnings("ignore", message=".*torchcodec.*")
    for name in ("lerobot", "datasets", "torchcodec", "huggingface_hub"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if _PATCHED:
        return
    from lerobot.datasets import dataset_writer

    import datasets

    datasets.disable_progress_bars()
    embed = dataset_writer.embed_images

    def embed_if_images(ds):
        # lerobot 0.6.1 maps every row through embed_table_storage even with
        # no images (≈ 2 ms a frame here, the writer's ceiling); with no Image
        # feature that map is the identity, so it is skipped.
        if any(isinstance(f, datasets.Image) for f in ds.features.values()):
            return embed(ds)
        return ds

    dataset_writer.embed_images = embed_if_images
    _PATCHED = True


def write_shard(shard_dir: Path, *, repo_id: str, frames: dict[str, np.ndarray], task: str,
                extra_features: dict | None = None, videos: dict | None = None) -> None:
    """Write one episode as a complete LeRobot dataset at ``shard_dir`` (atomically)."""
    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp = shard_dir.with_name(shard_dir.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    feats = features()
    if extra_features:
        feats.update(extra_features)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=feats, root=tmp,
                               robot_type=ROBOT_TYPE, use_videos=bool(videos))
    arrays = frame_arrays(frames)
    n = len(frames["timestamp"])
    for i in range(n):
        frame = {k: v[i] for k, v in arrays.items()}
        if videos:
            for k, imgs in videos.items():
                frame[k] = imgs[i]
        frame["task"] = task
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    os.replace(tmp, shard_dir)


def aggregate(shards: list[Path], out: Path, *, repo_id: str) -> Path:
    """Aggregate complete shards (in order) into ``out``, swapped in atomically."""
    quiet_lerobot()
    from lerobot.datasets.aggregate import aggregate_datasets

    staging = out.with_name(out.name + ".staging")
    if staging.exists():
        shutil.rmtree(staging)
    import functools

    import tqdm as tqdm_mod
    from lerobot.datasets import aggregate as agg_mod

    # lerobot's aggregation draws its own bars; haul shows one bar for the run.
    quiet = types.SimpleNamespace(tqdm=functools.partial(tqdm_mod.tqdm, disable=True))
    saved = agg_mod.tqdm
    agg_mod.tqdm = quiet
    try:
        aggregate_datasets(
            repo_ids=[f"{repo_id}_shard{i}" for i in range(len(shards))],
            aggr_repo_id=repo_id,
            roots=list(shards),
            aggr_root=staging,
        )
    finally:
        agg_mod.tqdm = saved
    return staging


def swap_in(staging: Path, out: Path) -> None:
    """Replace ``out`` with ``staging``; a crash in between leaves ``out.old``."""
    old = out.with_name(out.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if out.exists():
        os.replace(out, old)
    os.replace(staging, out)
    if old.exists():
        shutil.rmtree(old)


def recover(out: Path) -> None:
    """Undo a swap interrupted between its two renames."""
    old = out.with_name(out.name + ".old")
    if not out.exists() and old.exists():
        os.replace(old, out)


def write_json(path: Path, doc) -> None:
    from datagen.dataset.reader import json_default

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=json_default) + "\n")
    os.replace(tmp, path)
