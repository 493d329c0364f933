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
STAGING_SUFFIX = ".staging"  # a dataset being assembled, beside where it will be swapped in
ROBOT_TYPE = "unitree_g1_29dof"
POSE = ["x", "y", "z", "qw", "qx", "qy", "qz"]
TWIST = ["vx", "vy", "vz", "wx", "wy", "wz"]


def _joint_names(suffix: str = "") -> list[str]:
    return [f"{j}{suffix}" for j in g1.JOINT_NAMES]


def _pair(prefix_l: str, prefix_r: str, fields: list[str]) -> list[str]:
    return [f"{prefix_l}_{f}" for f in fields] + [f"{prefix_r}_{f}" for f in fields]


# feature name -> (frames key, names, unit/meaning for the dataset card)
ENVIRONMENT_STATE = ["object_x", "object_y", "object_z", "object_qw", "object_qx",
                     "object_qy", "object_qz", "object_vx", "object_vy", "object_vz",
                     "object_wx", "object_wy", "object_wz", "grip_closed"]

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
    "observation.environment_state": (
        "environment_state", ENVIRONMENT_STATE,
        "the object in the robot's heading frame (position from the pelvis, height from the "
        "floor, orientation, linear and angular velocity) and the grip state: LeRobot's "
        "non-robot state"),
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


WRENCH = ["fx", "fy", "fz", "tx", "ty", "tz"]

# Heavy-payload demonstrations (``haul generate --policy``, ``haul carry``) add
# the grip's loads and the massless reference the carrying policy followed.
HEAVY_FEATURES: dict[str, tuple[str, list[str], str]] = {
    "observation.wrist_wrench": (
        "wrist_wrench", _pair("left", "right", WRENCH),
        "each hand's force (N) and torque (N·m) on the object through the grip, world frame, "
        "torque about that hand's grasp point on the object; the mean over the control step "
        "that follows the frame (heavy demos)"),
    "observation.reference_root_pose": ("ref_root_pose", POSE,
                                        "the massless reference's pelvis pose, world (heavy demos)"),
    "observation.reference_state": ("ref_joint_pos", _joint_names(),
                                    "the massless reference's joint positions (rad, heavy demos)"),
    "observation.reference_object_pose": ("ref_object_pose", POSE,
                                          "the massless reference's object pose, world "
                                          "(heavy demos)"),
    "observation.reference_action": ("ref_action", _joint_names(),
                                     "the massless reference's joint targets (rad, heavy demos)"),
}


def feature_table(*, heavy: bool) -> dict[str, tuple[str, list[str], str]]:
    """``FEATURES``, and with ``heavy`` the ``HEAVY_FEATURES`` too."""
    return FEATURES | HEAVY_FEATURES if heavy else FEATURES


def is_heavy(names) -> bool:
    """Whether a dataset's (or frames') feature names are a heavy demonstration's."""
    return "observation.wrist_wrench" in names or "wrist_wrench" in names


def environment_state(frames: dict[str, np.ndarray]) -> np.ndarray:
    """(T, 14) ``ENVIRONMENT_STATE`` from the recorded world-frame root and object
    states: what a policy that sees the robot's own frame needs of the object."""
    from datagen.sim.rotations import heading_quat, quat_conj, quat_mul, quat_rotate

    root = np.asarray(frames["root_pose"], float)
    obj = np.asarray(frames["object_pose"], float)
    vel = np.asarray(frames["object_vel"], float)
    inv = quat_conj(heading_quat(root[:, 3:7]))
    rel = obj[:, :3] - root[:, :3]
    pos = quat_rotate(inv, rel)
    pos[:, 2] = obj[:, 2]  # height above the floor, as the carry pose gives it
    quat = quat_mul(inv, obj[:, 3:7])
    quat *= np.where(quat[:, :1] < 0, -1.0, 1.0)  # one hemisphere: w >= 0
    grip = np.asarray(frames["hands_closed"], float).reshape(len(root), 1)
    return np.concatenate([pos, quat, quat_rotate(inv, vel[:, :3]), quat_rotate(inv, vel[:, 3:]),
                           grip], axis=1)


def features(*, heavy: bool = False) -> dict[str, dict]:
    return {
        name: {"dtype": "float32", "shape": (len(names),), "names": names}
        for name, (_, names, _) in feature_table(heavy=heavy).items()
    }


def frame_arrays(frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The feature arrays of recorded ``frames``; a heavy demonstration's
    (frames with ``wrist_wrench``) have the ``HEAVY_FEATURES`` as well."""
    n = len(frames["timestamp"])
    if "environment_state" not in frames:
        frames = frames | {"environment_state": environment_state(frames)}
    out = {}
    for name, (key, names, _) in feature_table(heavy=is_heavy(frames)).items():
        v = np.asarray(frames[key], dtype=np.float32).reshape(n, -1)
        if v.shape[1] != len(names):
            raise ValueError(f"{name}: {v.shape[1]} values per frame, expected {len(names)}")
        out[name] = v
    return out


def quiet_lerobot() -> None:
    """Keep lerobot's torchcodec fallback traceback, datasets' progress bars and
    the video codecs' banners out of haul's output."""
    import av.logging

    warnings.filterwarnings("ignore", message=".*torchcodec.*")
    av.logging.set_libav_level(av.logging.ERROR)
    for name in ("lerobot", "datasets", "torchcodec", "huggingface_hub"):
        logging.getLogger(name).setLevel(logging.ERROR)
    import datasets

    datasets.disable_progress_bars()


def video_encoder():
    """lerobot's encoder settings for haul's camera streams: H.264 at lerobot's
    GOP of 2 (a stream of held renders gets a keyframe per render instead), preset
    ``ultrafast``. lerobot's default AV1 encoder took 0.9x the time of generating
    the episode for its two 224x224 streams; H.264 ultrafast a fifth of that
    (``haul bench render``)."""
    from lerobot.configs.video import RGBEncoderConfig

    return RGBEncoderConfig(vcodec="h264", g=2, crf=23, preset="ultrafast")


def load_backends() -> None:
    """Import what writing a shard loads lazily (lerobot, Hugging Face datasets,
    pyarrow, PyAV): seconds of a process's first shard, which ``haul generate``
    pays when a worker starts rather than inside its first episode."""
    import lerobot.datasets.compute_stats  # noqa: F401
    import lerobot.datasets.dataset_metadata  # noqa: F401
    import lerobot.datasets.feature_utils  # noqa: F401
    import lerobot.datasets.io_utils  # noqa: F401
    import lerobot.datasets.video_utils  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    import datagen.dataset.video  # noqa: F401

    quiet_lerobot()


def write_shard(shard_dir: Path, *, repo_id: str, frames: dict[str, np.ndarray], task: str,
                extra_features: dict | None = None, videos: dict | None = None) -> None:
    """Write one episode as a complete LeRobot dataset at ``shard_dir`` (atomically).

    ``videos``: ``{feature key: uint8 array (T, H, W, 3) or video.HeldImages}``,
    one image per frame, for the ``video`` features among ``extra_features``."""
    quiet_lerobot()
    tmp = shard_dir.with_name(shard_dir.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    feats = features(heavy=is_heavy(frames))
    if extra_features:
        feats.update(extra_features)
    videos = dict(videos or {})
    wanted = sorted(k for k, f in feats.items() if f["dtype"] == "video")
    if sorted(videos) != wanted:
        raise ValueError(f"videos hold {sorted(videos) or 'none'}, the features name "
                         f"{wanted or 'no video'}; pass one image stream per video feature")
    _write_episode(tmp, repo_id=repo_id, features=feats, arrays=frame_arrays(frames), task=task,
                   videos=videos)
    os.replace(tmp, shard_dir)


def arrow_table(columns: dict[str, np.ndarray], hf_features):
    """The frame table as arrow straight from numpy columns, under the schema
    (and its Hugging Face metadata) of ``hf_features``; None when a column is
    of a kind this does not build (the caller goes through ``datasets`` then).

    ``datasets.Dataset.from_dict`` walks the arrays row by row, about 0.6 s an
    episode of 3,700 frames; this is about a millisecond, and the table is the
    same (tests/test_dataset_writer.py)."""
    import pyarrow as pa

    schema = hf_features.arrow_schema
    arrays = []
    for field in schema:
        v, t = np.asarray(columns[field.name]), field.type
        if pa.types.is_fixed_size_list(t) and v.ndim == 2 and v.shape[1] == t.list_size \
                and _numeric(t.value_type):
            flat = v.ravel().astype(t.value_type.to_pandas_dtype())
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat), t.list_size))
        elif v.ndim == 1 and _numeric(t):
            arrays.append(pa.array(v.astype(t.to_pandas_dtype())))
        else:
            return None
    return pa.Table.from_arrays(arrays, schema=schema)


def _numeric(t) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)


def _write_episode(root: Path, *, repo_id: str, features: dict,
                   arrays: dict[str, np.ndarray], task: str, videos: dict) -> None:
    """Through lerobot's metadata writer, with the frames written as one table
    and each camera's images encoded as one video.

    ``LeRobotDataset.save_episode`` maps every row through image embedding
    even when a dataset has no images (≈ 1.1 ms a frame here, the writer's
    ceiling), and validates each frame as it is added; with cameras, its
    frame-by-frame path (validation, PIL conversion, an image file per frame)
    cost 6x the episode's generation. Here the episode is one batch: lerobot
    computes its stats and writes its metadata, the frame table gets the
    schema lerobot derives from the features, and each video is lerobot's
    layout, probed by lerobot (``update_video_info``). The result equals
    ``LeRobotDataset``'s file for file (tests/test_dataset_writer.py), but for
    the image stats of frames of ``video.STATS_THRESHOLD`` px and more, which
    count each channel's values over the sampled frames, and for streams of
    held renders, whose keyframes fall on the renders and whose held frames are
    skip pictures (``video.encode_video``)."""
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import compute_episode_stats
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import write_info
    from lerobot.datasets.video_utils import get_video_duration_in_s

    import datasets
    from datagen.dataset.video import encode_video, image_stats

    meta = LeRobotDatasetMetadata.create(repo_id=repo_id, fps=FPS, features=features,
                                         root=root, robot_type=ROBOT_TYPE,
                                         use_videos=bool(videos))
    n = len(arrays["action"])
    meta.save_episode_tasks([task])
    values = {
        "timestamp": np.arange(n) / FPS,
        "frame_index": np.arange(n),
        "episode_index": np.zeros(n, dtype=np.int64),
        "index": np.arange(n),
        "task_index": np.full(n, meta.get_task_index(task), dtype=np.int64),
    }
    for key, v in arrays.items():
        # One-value features are stored as scalars (lerobot's datasets.Value).
        values[key] = v.reshape(n) if tuple(meta.features[key]["shape"]) == (1,) else v
    # In lerobot's feature order: the stats (and so the metadata columns) follow it.
    episode = {key: values[key] for key in meta.features if key not in videos}
    stats = compute_episode_stats(episode, meta.features)
    hf_features = get_hf_features_from_features(meta.features)
    arrow = arrow_table(episode, hf_features)
    if arrow is None:
        arrow = datasets.Dataset.from_dict({k: episode[k] for k in hf_features},
                                           features=hf_features,
                                           split="train").with_format("arrow")[:]
    path = root / meta.data_path.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(path, schema=arrow.schema, compression="snappy",
                          use_dictionary=True) as writer:
        writer.write_table(arrow)
    ep_meta = {"data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": 0, "dataset_to_index": n}
    encoder = video_encoder()
    for key in meta.video_keys:
        images = videos[key]
        if len(images) != n:
            raise ValueError(f"{key}: {len(images)} images for {n} frames")
        video = root / meta.video_path.format(video_key=key, chunk_index=0, file_index=0)
        encode_video(images, video, fps=FPS, encoder=encoder)
        stats[key] = image_stats(images)
        ep_meta |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": 0.0,
                    f"videos/{key}/to_timestamp": get_video_duration_in_s(video)}
        meta.update_video_info(key, video_encoder=encoder)
    if videos:
        write_info(meta.info, meta.root)
    stats = {key: stats[key] for key in meta.features if key in stats}
    meta.save_episode(0, n, [task], stats, ep_meta)
    meta.finalize()


def aggregate(shards: list[Path], out: Path, *, repo_id: str) -> Path:
    """Aggregate complete shards (in order) into ``out``, swapped in atomically."""
    quiet_lerobot()
    from lerobot.datasets.aggregate import aggregate_datasets

    staging = out.with_name(out.name + STAGING_SUFFIX)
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
