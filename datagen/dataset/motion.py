"""Robot motions in and out of haul datasets: mjlab's motion npz, Unitree's CSV.

Formats:

- ``mjlab-npz`` — the motion file mjlab's tracking task loads
  (``mjlab.tasks.tracking.mdp.commands.MotionLoader``): ``fps`` (1,),
  ``joint_pos``/``joint_vel`` (T, 29) in the G1's joint order, and
  ``body_pos_w``/``body_quat_w`` (wxyz)/``body_lin_vel_w``/``body_ang_vel_w``
  (T, B, ·) for every body of mjlab's G1 model, in that model's body order
  (pelvis first), all in the world frame. One file per episode.
- ``unitree-csv`` — as Unitree's retargeted LAFAN1 release: no header, one row
  per frame: root position (3), root quaternion (x, y, z, w), the 29 joint
  angles in the G1's joint order; 30 fps by default. One file per episode.

Resampling between frame rates interpolates positions and joint angles
linearly and root orientations by slerp.

Importing a motion writes a haul dataset *without an object* so it can train
the base policy. The convention for the features a motion file lacks:

- object pose = zeros with an identity quaternion (1, 0, 0, 0), object
  velocity zeros, hands open (``observation.hand_state`` 0), task phase 0,
  ``meta/haul_episodes.jsonl`` says ``object: "none"``, mass 0;
- anchor, palm and foot poses, the robot CoM and its velocity come from
  forward kinematics on the rig's model; velocities from central differences
  of the (resampled) poses (``mj_differentiatePos``);
- ``action`` = the joint positions (a tracking target), effort zeros;
- foot contact = the ankle-roll link within 3 cm of its lowest height in the
  episode and moving slower than 0.25 m/s horizontally;
- command and policy command = the root's planar velocity in its heading frame
  and its yaw rate; capture point and support margin computed from those.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import mujoco
import numpy as np

from datagen.dataset.provenance import HAUL_FORMAT, package_versions
from datagen.dataset.reader import NO_OBJECT, DatasetError, open_dataset, write_jsonl
from datagen.sim import g1
from datagen.sim.rotations import (
    heading_quat,
    quat_normalize,
    quat_rotate_inverse,
    quat_slerp,
    yaw_of,
)

log = logging.getLogger(__name__)

FORMATS = ("mjlab-npz", "unitree-csv")
CSV_FPS = 30.0
CONTACT_HEIGHT = 0.03
CONTACT_SPEED = 0.25
NPZ_KEYS = ("fps", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w",
            "body_ang_vel_w")


def _check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise DatasetError(f"unknown motion format {fmt!r}; formats: {', '.join(FORMATS)}")


# -- resampling -------------------------------------------------------------------
def resample(t_in: np.ndarray, t_out: np.ndarray, *, pos: np.ndarray, quat: np.ndarray,
             joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Root position and joints linearly, root quaternion (wxyz) by slerp, at ``t_out``."""
    t_in = np.asarray(t_in, float)
    t_out = np.clip(np.asarray(t_out, float), t_in[0], t_in[-1])
    if len(t_in) == 1:
        n = len(t_out)
        return (np.repeat(pos[:1], n, 0), np.repeat(quat[:1], n, 0),
                np.repeat(joints[:1], n, 0))
    k = np.clip(np.searchsorted(t_in, t_out, side="right") - 1, 0, len(t_in) - 2)
    w = (t_out - t_in[k]) / (t_in[k + 1] - t_in[k])

    def lerp(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, float)
        return a[k] * (1 - w)[:, None] + a[k + 1] * w[:, None]

    return lerp(pos), quat_slerp(quat[k], quat[k + 1], w), lerp(joints)


def _times(n: int, fps: float) -> np.ndarray:
    return np.arange(n) / float(fps)


def _out_times(duration: float, fps: float) -> np.ndarray:
    return np.arange(int(np.floor(duration * fps + 1e-6)) + 1) / float(fps)


# -- forward kinematics with velocities -------------------------------------------
def _qpos_traj(rig, root_pose: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    m = rig.model
    q = np.tile(m.qpos0, (len(root_pose), 1))
    a = rig.root_qpos_adr
    q[:, a:a + 7] = root_pose
    q[:, a + 3:a + 7] = quat_normalize(q[:, a + 3:a + 7])
    q[:, rig.qpos_adr] = joint_pos
    return q


def finite_difference_qvel(rig, qpos: np.ndarray, fps: float) -> np.ndarray:
    """Central-difference generalized velocities (MuJoCo's convention) of a qpos path."""
    m = rig.model
    n = len(qpos)
    out = np.zeros((n, m.nv))
    if n < 2:
        return out
    dt = 1.0 / fps
    for t in range(n):
        lo, hi = max(t - 1, 0), min(t + 1, n - 1)
        mujoco.mj_differentiatePos(m, out[t], (hi - lo) * dt, qpos[lo], qpos[hi])
    return out


def body_kinematics(root_pose: np.ndarray, joint_pos: np.ndarray, *, qvel: np.ndarray | None,
                    fps: float, rig=None) -> dict[str, np.ndarray]:
    """World poses and velocities of every robot body, the palms, and the robot CoM."""
    from datagen.sim.kinematics import robot_rig

    rig = rig or robot_rig()
    m = rig.model
    d = mujoco.MjData(m)
    qpos = _qpos_traj(rig, np.atleast_2d(root_pose), np.atleast_2d(joint_pos))
    if qvel is None:
        qvel = finite_difference_qvel(rig, qpos, fps)
    ids = rig.robot_body_ids
    T, B = len(qpos), len(ids)
    out = {
        "body_pos_w": np.empty((T, B, 3)), "body_quat_w": np.empty((T, B, 4)),
        "body_lin_vel_w": np.empty((T, B, 3)), "body_ang_vel_w": np.empty((T, B, 3)),
        "palm_pos": np.empty((T, 2, 3)), "palm_quat": np.empty((T, 2, 4)),
        "robot_com": np.empty((T, 3)), "robot_com_vel": np.empty((T, 3)),
    }
    v6 = np.zeros(6)
    for t in range(T):
        d.qpos[:] = qpos[t]
        d.qvel[:] = qvel[t]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        out["body_pos_w"][t] = d.xpos[ids]
        out["body_quat_w"][t] = d.xquat[ids]
        for j, b in enumerate(ids):
            # XBODY: the link frame origin (mjOBJ_BODY would be the body CoM).
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, int(b), v6, 0)
            out["body_ang_vel_w"][t, j] = v6[:3]
            out["body_lin_vel_w"][t, j] = v6[3:]
        for i, sid in enumerate(rig.palm_site_ids):
            out["palm_pos"][t, i] = d.site_xpos[sid]
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, d.site_xmat[sid])
            out["palm_quat"][t, i] = q
        mujoco.mj_subtreeVel(m, d)
        out["robot_com"][t] = d.subtree_com[rig.pelvis_id]
        out["robot_com_vel"][t] = d.subtree_linvel[rig.pelvis_id]
    return out


# -- export -----------------------------------------------------------------------
def export_dataset(path: str | Path, out: str | Path, *, fmt: str,
                   fps: float | None = None) -> dict:
    """Write one motion file per episode of a dataset into ``out``."""
    from datagen.dataset.output_dir import check_output

    _check_format(fmt)
    out = check_output(out, kind="export")
    ds = open_dataset(path)
    need = ["observation.root_pose", "observation.state"]
    if fmt == "mjlab-npz":
        need += ["observation.root_velocity", "observation.velocity"]
    for n in need:
        if n not in ds.features:
            raise DatasetError(f"{ds.root}: feature {n!r} is missing; {fmt} export needs "
                               f"{', '.join(need)}")
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for e in ds.episodes:
        i = int(e["episode_index"])
        a = ds.episode_frames(i, need)
        rp, jp = a["observation.root_pose"].astype(float), a["observation.state"].astype(float)
        if fmt == "mjlab-npz":
            p = out / f"episode_{i:06d}.npz"
            write_mjlab_npz(p, root_pose=rp, joint_pos=jp, fps=ds.fps,
                            root_vel=a["observation.root_velocity"].astype(float),
                            joint_vel=a["observation.velocity"].astype(float))
        else:
            p = out / f"episode_{i:06d}.csv"
            write_unitree_csv(p, root_pose=rp, joint_pos=jp, fps_in=ds.fps,
                              fps_out=fps or CSV_FPS)
        files.append(str(p))
    log.info("exported %d episodes as %s to %s", len(files), fmt, out)
    return {"format": fmt, "out": str(out), "files": files,
            "fps": ds.fps if fmt == "mjlab-npz" else (fps or CSV_FPS)}


def write_mjlab_npz(path: Path, *, root_pose: np.ndarray, joint_pos: np.ndarray, fps: float,
                    root_vel: np.ndarray | None = None,
                    joint_vel: np.ndarray | None = None) -> None:
    """One motion as mjlab's tracking npz (recorded velocities when given)."""
    from datagen.sim.kinematics import robot_rig

    rig = robot_rig()
    qvel = None
    if root_vel is not None and joint_vel is not None:
        qvel = np.zeros((len(root_pose), rig.model.nv))
        a = rig.root_qvel_adr
        qvel[:, a:a + 6] = root_vel  # linear world, angular body: MuJoCo's free joint
        qvel[:, rig.qvel_adr] = joint_vel
    kin = body_kinematics(root_pose, joint_pos, qvel=qvel, fps=fps, rig=rig)
    jv = joint_vel if joint_vel is not None else qvel_joints(rig, root_pose, joint_pos, fps)
    np.savez(path, fps=np.array([fps]), joint_pos=np.asarray(joint_pos, np.float32),
             joint_vel=np.asarray(jv, np.float32),
             **{k: kin[k].astype(np.float32) for k in NPZ_KEYS[3:]})


def qvel_joints(rig, root_pose, joint_pos, fps) -> np.ndarray:
    qv = finite_difference_qvel(rig, _qpos_traj(rig, root_pose, joint_pos), fps)
    return qv[:, rig.qvel_adr]


def write_unitree_csv(path: Path, *, root_pose: np.ndarray, joint_pos: np.ndarray,
                      fps_in: float, fps_out: float = CSV_FPS) -> None:
    if not fps_out > 0:
        raise DatasetError(f"--fps must be > 0, got {fps_out}")
    t_in = _times(len(root_pose), fps_in)
    t_out = _out_times(t_in[-1], fps_out)
    pos, quat, jp = resample(t_in, t_out, pos=root_pose[:, :3], quat=root_pose[:, 3:7],
                             joints=joint_pos)
    rows = np.concatenate([pos, quat[:, [1, 2, 3, 0]], jp], axis=1)
    np.savetxt(path, rows, delimiter=",", fmt="%.7f")


# -- import -----------------------------------------------------------------------
def _motion_files(path: Path, fmt: str) -> list[Path]:
    ext = ".npz" if fmt == "mjlab-npz" else ".csv"
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ext and p.is_file())
        if not files:
            raise DatasetError(f"{path} holds no {ext} files for --format {fmt}")
        return files
    if not path.is_file():
        raise DatasetError(f"motion path {str(path)!r} does not exist")
    if path.suffix.lower() != ext:
        raise DatasetError(f"{path} does not end in {ext}, as --format {fmt} files do")
    return [path]


def read_motion(path: Path, fmt: str, *, fps: float | None = None) -> tuple[np.ndarray,
                                                                           np.ndarray, float]:
    """(root_pose (T, 7) wxyz, joint_pos (T, 29), fps) of one motion file."""
    _check_format(fmt)
    if fmt == "unitree-csv":
        try:
            rows = np.loadtxt(path, delimiter=",", ndmin=2)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path} is not a numeric CSV ({exc})") from None
        if rows.shape[1] != 7 + g1.NUM_JOINTS:
            raise DatasetError(f"{path} has {rows.shape[1]} columns; unitree-csv rows are root "
                               f"position (3), quaternion xyzw (4) and {g1.NUM_JOINTS} joints")
        root = np.concatenate([rows[:, :3], rows[:, [6, 3, 4, 5]]], axis=1)
        return root, rows[:, 7:], float(fps or CSV_FPS)
    try:
        with np.load(path) as z:
            missing = [k for k in ("fps", "joint_pos", "body_pos_w", "body_quat_w")
                       if k not in z.files]
            if missing:
                raise DatasetError(f"{path} lacks {', '.join(missing)}; an mjlab motion npz "
                                   f"has {', '.join(NPZ_KEYS)}")
            f = float(np.asarray(z["fps"]).reshape(-1)[0])
            jp = np.asarray(z["joint_pos"], float)
            root = np.concatenate([z["body_pos_w"][:, 0], z["body_quat_w"][:, 0]], axis=1)
    except (OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"{path} is not a readable npz file ({exc})") from None
    if jp.ndim != 2 or jp.shape[1] != g1.NUM_JOINTS:
        raise DatasetError(f"{path}: joint_pos has shape {jp.shape}, expected (T, "
                           f"{g1.NUM_JOINTS})")
    return root.astype(float), jp, float(fps or f)


def motion_frames(root_pose: np.ndarray, joint_pos: np.ndarray, *, fps_in: float,
                  fps_out: float) -> dict[str, np.ndarray]:
    """All of haul's frame arrays for a bare robot motion (conventions in the module doc)."""
    from datagen.sim import stability
    from datagen.sim.kinematics import robot_rig

    rig = robot_rig()
    if len(root_pose) < 2:
        raise DatasetError("a motion needs at least 2 frames")
    t_in = _times(len(root_pose), fps_in)
    t_out = _out_times(t_in[-1], fps_out)
    pos, quat, jp = resample(t_in, t_out, pos=root_pose[:, :3], quat=root_pose[:, 3:7],
                             joints=joint_pos)
    rp = np.concatenate([pos, quat], axis=1)
    qpos = _qpos_traj(rig, rp, jp)
    qvel = finite_difference_qvel(rig, qpos, fps_out)
    kin = body_kinematics(rp, jp, qvel=qvel, fps=fps_out, rig=rig)
    names = [rig.model.body(int(b)).name for b in rig.robot_body_ids]
    ti, fl, fr = (names.index(n) for n in (g1.ANCHOR_BODY, *g1.FOOT_BODIES))
    n = len(t_out)
    a = rig.root_qvel_adr
    root_vel = qvel[:, a:a + 6]
    joint_vel = qvel[:, rig.qvel_adr]

    def pose(j: int) -> np.ndarray:
        return np.concatenate([kin["body_pos_w"][:, j], kin["body_quat_w"][:, j]], 1)

    def twist(j: int) -> np.ndarray:
        return np.concatenate([kin["body_lin_vel_w"][:, j], kin["body_ang_vel_w"][:, j]], 1)

    feet = np.concatenate([pose(fl), pose(fr)], axis=1)
    hands = np.concatenate([kin["palm_pos"][:, 0], kin["palm_quat"][:, 0],
                            kin["palm_pos"][:, 1], kin["palm_quat"][:, 1]], axis=1)
    contacts = np.zeros((n, 2))
    for i, j in enumerate((fl, fr)):
        z = kin["body_pos_w"][:, j, 2]
        v = np.linalg.norm(kin["body_lin_vel_w"][:, j, :2], axis=1)
        contacts[:, i] = (z <= z.min() + CONTACT_HEIGHT) & (v < CONTACT_SPEED)
    heading_vel = quat_rotate_inverse(heading_quat(quat), root_vel[:, :3])
    yaw_rate = np.gradient(np.unwrap(yaw_of(quat)), 1.0 / fps_out) if n > 1 else np.zeros(n)
    command = np.stack([heading_vel[:, 0], heading_vel[:, 1], yaw_rate], axis=1)
    com, com_vel = kin["robot_com"], kin["robot_com_vel"]
    xi = stability.capture_point(com, com_vel)
    fp = feet.reshape(n, 2, 7)
    corners = stability.foot_corners(fp[..., :3], fp[..., 3:])
    polys = [stability.support_polygon(corners[i], contacts[i] > 0) for i in range(n)]
    obj_pose = np.zeros((n, 7))
    obj_pose[:, 3] = 1.0
    return {
        "timestamp": t_out,
        "joint_pos": jp, "joint_vel": joint_vel, "torque": np.zeros((n, g1.NUM_JOINTS)),
        "root_pose": rp, "root_vel": root_vel,
        "anchor_pose": pose(ti), "anchor_vel": twist(ti),
        "object_pose": obj_pose, "object_vel": np.zeros((n, 6)),
        "hand_poses": hands, "targets": hands.copy(), "foot_poses": feet,
        "contacts": contacts, "command": command, "policy_command": command.copy(),
        "hands_closed": np.zeros(n), "phase": np.zeros(n),
        "combined_com": com, "robot_com": com, "robot_com_vel": com_vel,
        "capture_point": xi, "support_margin": stability.margins(xi, polys),
        "action": jp.copy(),
    }


def import_motions(path: str | Path, out: str | Path, *, fmt: str,
                   fps: float | None = None, task: str = "track the reference motion") -> dict:
    """Motion file(s) → a haul dataset without objects at haul's 50 fps."""
    from datagen.dataset.card import write_card
    from datagen.dataset.ops import quiet_tools
    from datagen.dataset.output_dir import check_output
    from datagen.dataset.writer import FPS, aggregate, swap_in, write_json, write_shard

    _check_format(fmt)
    out = check_output(out, kind="dataset")
    src = Path(path)
    files = _motion_files(src, fmt)
    t0 = time.perf_counter()
    # Every file is read (and refused) before anything is written.
    motions = [(f, *read_motion(f, fmt, fps=fps)) for f in files]
    work = out.parent / f".{out.name}.haul-import"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    repo_id = f"haul/{out.name}"
    shards, episodes = [], []
    try:
        for i, (f, root, jp, f_in) in enumerate(motions):
            frames = motion_frames(root, jp, fps_in=f_in, fps_out=FPS)
            shard = work / f"ep_{i:06d}"
            write_shard(shard, repo_id=repo_id, frames=frames, task=task)
            shards.append(shard)
            n = len(frames["timestamp"])
            episodes.append({
                "episode_index": i, "object": NO_OBJECT, "build_hash": None,
                "nominal_mass": 0.0, "simulated_mass": 0.0, "task": task, "mode": "motion",
                "source_file": f.name, "source_format": fmt, "source_fps": f_in,
                "frames": n, "duration_s": n / FPS, "gates": {},
                "min_support_margin": float(np.nanmin(frames["support_margin"])),
                "critical_mass": None, "stands": [],
            })
        with quiet_tools():
            staging = aggregate(shards, out, repo_id=repo_id)
        meta = staging / "meta"
        write_jsonl(meta / "haul_episodes.jsonl", episodes)
        write_json(meta / "haul.json", {
            "format": HAUL_FORMAT, "recipe": None, "seed": None,
            "episodes_requested": len(episodes), "complete": True,
            "versions": package_versions(),
            "source": f"imported from {len(files)} {fmt} file(s) at {src}",
            "generation": {"imported": len(episodes), "wall_s": time.perf_counter() - t0},
        })
        write_card(staging)
        swap_in(staging, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"out": str(out), "episodes": len(episodes),
            "frames": int(sum(e["frames"] for e in episodes)), "format": fmt,
            "files": [str(f) for f in files]}

