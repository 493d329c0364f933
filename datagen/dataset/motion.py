"""Robot motions in and out of haul datasets: mjlab's motion npz, Unitree's CSV.

Formats:

- ``mjlab-npz`` — the motion file mjlab's tracking task loads
  (``mjlab.tasks.tracking.mdp.commands.MotionLoader``): ``fps`` (1,),
  ``joint_pos``/``joint_vel`` (T, 29) in the G1's joint order, and
  ``body_pos_w``/``body_quat_w`` (wxyz)/``body_lin_vel_w``/``body_ang_vel_w``
  (T, B, ·) for every body of mjlab's G1 model, in that model's body order
  (pelvis first), all in the world frame. One file per episode. haul's export
  names the columns (``joint_names``, ``body_names``) and, for an episode with
  an object, adds its trajectory as holosoma writes one (``object_pos_w``,
  ``object_quat_w``, ``object_lin_vel_w``, ``object_ang_vel_w``), with
  ``object_name`` and the grip state ``hands_closed``. Import also reads
  holosoma's retargeted motions, whose ``joint_pos`` is (T, 36) with the root
  in front (:mod:`datagen.dataset.motion_npz`).
- ``unitree-csv`` — as Unitree's retargeted LAFAN1 release: no header, one row
  per frame: root position (3), root quaternion (x, y, z, w), the 29 joint
  angles in the G1's joint order; 30 fps by default. One file per episode.

Resampling between frame rates interpolates positions and joint angles
linearly and root orientations by slerp.

Importing a motion writes a haul dataset so it can train the base policy. A
motion with an object trajectory keeps it (``observation.object_pose``,
``observation.object_velocity`` and so ``observation.environment_state``);
its velocities, when the file has none, are central differences of the
poses. The convention for the features a motion file lacks:

- without an object trajectory: object pose = zeros with an identity
  quaternion (1, 0, 0, 0), object velocity zeros, ``meta/haul_episodes.jsonl``
  says ``object: "none"``; with one, the object is named by the file's
  ``object_name``, else its one non-robot body, else ``"imported_object"``;
- the mass is unknown: 0, so the combined CoM is the robot's;
- hands open (``observation.hand_state`` 0) unless the file has haul's
  ``hands_closed``; task phase 0;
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

from datagen.dataset.motion_npz import NPZ_KEYS, Motion, ObjectTrack, read_npz
from datagen.dataset.provenance import HAUL_FORMAT, package_versions
from datagen.dataset.reader import NO_OBJECT, DatasetError, open_dataset, write_jsonl
from datagen.sim import g1
from datagen.sim.rotations import (
    heading_quat,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate_inverse,
    quat_slerp,
    quat_to_rotvec,
    yaw_of,
)

log = logging.getLogger(__name__)

FORMATS = ("mjlab-npz", "unitree-csv")
CSV_FPS = 30.0
CONTACT_HEIGHT = 0.03
CONTACT_SPEED = 0.25
IMPORTED_OBJECT = "imported_object"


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
OBJECT_FEATURES = ["observation.object_pose", "observation.object_velocity",
                   "observation.hand_state"]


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
        obj_name = str(ds.haul_episode(i).get("object", NO_OBJECT))
        with_object = (fmt == "mjlab-npz" and obj_name != NO_OBJECT
                       and all(n in ds.features for n in OBJECT_FEATURES))
        a = ds.episode_frames(i, need + (OBJECT_FEATURES if with_object else []))
        rp, jp = a["observation.root_pose"].astype(float), a["observation.state"].astype(float)
        if fmt == "mjlab-npz":
            p = out / f"episode_{i:06d}.npz"
            obj = None
            if with_object:
                obj = ObjectTrack(pose=a["observation.object_pose"],
                                  velocity=a["observation.object_velocity"],
                                  hands_closed=a["observation.hand_state"].reshape(-1),
                                  name=obj_name)
            write_mjlab_npz(p, root_pose=rp, joint_pos=jp, fps=ds.fps,
                            root_vel=a["observation.root_velocity"].astype(float),
                            joint_vel=a["observation.velocity"].astype(float), obj=obj)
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
                    joint_vel: np.ndarray | None = None,
                    obj: ObjectTrack | None = None) -> None:
    """One motion as mjlab's tracking npz (recorded velocities when given), with the
    object's trajectory under holosoma's keys when ``obj`` is given."""
    from datagen.sim.kinematics import robot_body_names, robot_rig

    rig = robot_rig()
    qvel = None
    if root_vel is not None and joint_vel is not None:
        qvel = np.zeros((len(root_pose), rig.model.nv))
        a = rig.root_qvel_adr
        qvel[:, a:a + 6] = root_vel  # linear world, angular body: MuJoCo's free joint
        qvel[:, rig.qvel_adr] = joint_vel
    kin = body_kinematics(root_pose, joint_pos, qvel=qvel, fps=fps, rig=rig)
    jv = joint_vel if joint_vel is not None else qvel_joints(rig, root_pose, joint_pos, fps)
    arrays = {k: kin[k].astype(np.float32) for k in NPZ_KEYS[3:]}
    if obj is not None:
        pose = np.asarray(obj.pose, np.float32)
        vel = (np.asarray(obj.velocity, np.float32) if obj.velocity is not None
               else object_velocity(pose.astype(float), fps).astype(np.float32))
        arrays |= {"object_pos_w": pose[:, :3], "object_quat_w": pose[:, 3:7],
                   "object_lin_vel_w": vel[:, :3], "object_ang_vel_w": vel[:, 3:6],
                   "object_name": np.array(obj.name or IMPORTED_OBJECT)}
        if obj.hands_closed is not None:
            arrays["hands_closed"] = np.asarray(obj.hands_closed, np.float32)
    np.savez(path, fps=np.array([fps]), joint_pos=np.asarray(joint_pos, np.float32),
             joint_vel=np.asarray(jv, np.float32), joint_names=np.array(g1.JOINT_NAMES),
             body_names=np.array(robot_body_names(rig)), **arrays)


def object_velocity(pose: np.ndarray, fps: float) -> np.ndarray:
    """(T, 6) world linear and angular velocity of a (T, 7) pose path, central
    differences (one-sided at the ends)."""
    n = len(pose)
    if n < 2:
        return np.zeros((n, 6))
    lo = np.maximum(np.arange(n) - 1, 0)
    hi = np.minimum(np.arange(n) + 1, n - 1)
    dt = ((hi - lo) / fps)[:, None]
    lin = (pose[hi, :3] - pose[lo, :3]) / dt
    q = quat_normalize(pose[:, 3:7])
    ang = quat_to_rotvec(quat_mul(q[hi], quat_conj(q[lo]))) / dt
    return np.concatenate([lin, ang], axis=1)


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


def read_motion(path: Path, fmt: str, *, fps: float | None = None) -> Motion:
    """One motion file: root pose (T, 7) wxyz, joints (T, 29) in haul's order, its fps
    and, for an npz with one, the object's trajectory."""
    _check_format(fmt)
    if fmt == "mjlab-npz":
        return read_npz(path, fps=fps)
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is not a numeric CSV ({exc})") from None
    if rows.shape[1] != 7 + g1.NUM_JOINTS:
        raise DatasetError(f"{path} has {rows.shape[1]} columns; unitree-csv rows are root "
                           f"position (3), quaternion xyzw (4) and {g1.NUM_JOINTS} joints")
    root = np.concatenate([rows[:, :3], rows[:, [6, 3, 4, 5]]], axis=1)
    return Motion(root_pose=root, joint_pos=rows[:, 7:], fps=float(fps or CSV_FPS),
                  layout="unitree")


def _object_frames(obj: ObjectTrack | None, t_in: np.ndarray, t_out: np.ndarray,
                   fps_out: float) -> dict[str, np.ndarray]:
    """Object pose, velocity and grip state at ``t_out`` (the no-object convention
    when ``obj`` is None)."""
    n = len(t_out)
    if obj is None:
        pose = np.zeros((n, 7))
        pose[:, 3] = 1.0
        return {"object_pose": pose, "object_vel": np.zeros((n, 6)), "hands_closed": np.zeros(n)}
    extra = [np.zeros((len(t_in), 0))]
    if obj.velocity is not None:
        extra.append(np.asarray(obj.velocity, float))
    if obj.hands_closed is not None:
        extra.append(np.asarray(obj.hands_closed, float)[:, None])
    pos, quat, rest = resample(t_in, t_out, pos=obj.pose[:, :3], quat=obj.pose[:, 3:7],
                               joints=np.concatenate(extra, axis=1))
    pose = np.concatenate([pos, quat], axis=1)
    vel = rest[:, :6] if obj.velocity is not None else object_velocity(pose, fps_out)
    # A resampled grip state between open and closed frames is open.
    grip = (np.floor(rest[:, -1] + 1e-9) if obj.hands_closed is not None else np.zeros(n))
    return {"object_pose": pose, "object_vel": vel, "hands_closed": grip}


def motion_frames(motion: Motion, *, fps_out: float) -> dict[str, np.ndarray]:
    """All of haul's frame arrays for a motion (conventions in the module doc)."""
    from datagen.sim import stability
    from datagen.sim.kinematics import robot_rig

    rig = robot_rig()
    root_pose, joint_pos, fps_in = motion.root_pose, motion.joint_pos, motion.fps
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
    return {
        "timestamp": t_out,
        "joint_pos": jp, "joint_vel": joint_vel, "torque": np.zeros((n, g1.NUM_JOINTS)),
        "root_pose": rp, "root_vel": root_vel,
        "anchor_pose": pose(ti), "anchor_vel": twist(ti),
        **_object_frames(motion.obj, t_in, t_out, fps_out),
        "hand_poses": hands, "targets": hands.copy(), "foot_poses": feet,
        "contacts": contacts, "command": command, "policy_command": command.copy(),
        "phase": np.zeros(n),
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
    motions = [(f, read_motion(f, fmt, fps=fps)) for f in files]
    work = out.parent / f".{out.name}.haul-import"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    repo_id = f"haul/{out.name}"
    shards, episodes = [], []
    try:
        for i, (f, motion) in enumerate(motions):
            frames = motion_frames(motion, fps_out=FPS)
            shard = work / f"ep_{i:06d}"
            write_shard(shard, repo_id=repo_id, frames=frames, task=task)
            shards.append(shard)
            n = len(frames["timestamp"])
            obj = motion.obj
            episodes.append({
                "episode_index": i,
                "object": NO_OBJECT if obj is None else (obj.name or IMPORTED_OBJECT),
                "build_hash": None,
                "nominal_mass": 0.0, "simulated_mass": 0.0, "task": task, "mode": "motion",
                "source_file": f.name, "source_format": fmt, "source_layout": motion.layout,
                "source_fps": motion.fps,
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

