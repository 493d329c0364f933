"""Reading robot motions from NPZ files of mjlab's and holosoma's layouts.

Both layouts hold ``fps`` (1,) and per-body world states ``body_pos_w``,
``body_quat_w`` (wxyz), ``body_lin_vel_w``, ``body_ang_vel_w`` (T, B, ·).
They differ in what ``joint_pos`` holds:

- **mjlab** (``mjlab.tasks.tracking.mdp.commands.MotionLoader``): ``joint_pos``
  and ``joint_vel`` (T, 29), the joints only; the root is the pelvis body of
  ``body_pos_w``/``body_quat_w`` (body 0 when no ``body_names`` says otherwise).
- **holosoma** (its retargeting's ``convert_data_format_mj``): ``joint_pos``
  (T, 36) is MuJoCo's qpos of the robot, root position (3), root quaternion
  wxyz (4) and the 29 joints; ``joint_vel`` (T, 35) the matching qvel; body 0
  is ``world``; float64.

Either may name its columns: ``joint_names`` (the joints, without the free
root joint) and ``body_names``. Where they are present the joints and the
pelvis are found by name, so a file whose model orders its joints differently
still imports right. An object trajectory, when the motion has one, is
``object_pos_w`` (T, 3), ``object_quat_w`` (T, 4, wxyz), ``object_lin_vel_w``
and ``object_ang_vel_w`` (T, 3), all in the world frame. haul's own export adds
``object_name`` and ``hands_closed`` (T,) beside them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.dataset.errors import DatasetError
from datagen.sim import g1

log = logging.getLogger(__name__)

NPZ_KEYS = ("fps", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w",
            "body_ang_vel_w")
OBJECT_KEYS = ("object_pos_w", "object_quat_w", "object_lin_vel_w", "object_ang_vel_w")
ROOT_WIDTH = 7  # free joint qpos: position + quaternion


@dataclass(frozen=True)
class ObjectTrack:
    """An object's world trajectory; velocities None when the file has none."""

    pose: np.ndarray  # (T, 7) position + quaternion wxyz
    velocity: np.ndarray | None  # (T, 6) linear + angular
    hands_closed: np.ndarray | None  # (T,) grip state, haul's own key
    name: str | None


@dataclass(frozen=True)
class Motion:
    """One robot motion in haul's joint order."""

    root_pose: np.ndarray  # (T, 7) pelvis position + quaternion wxyz, world
    joint_pos: np.ndarray  # (T, 29)
    fps: float
    layout: str  # "mjlab" or "holosoma"
    obj: ObjectTrack | None = None


def _names(z, key: str) -> list[str] | None:
    if key not in z.files:
        return None
    return [str(n) for n in np.asarray(z[key]).reshape(-1)]


def _joint_columns(path: Path, names: list[str] | None, width: int) -> tuple[str, np.ndarray]:
    """The layout and the ``joint_pos`` columns of haul's joints, in haul's order."""
    n = len(names) if names is not None else g1.NUM_JOINTS
    if width == n:
        layout, offset = "mjlab", 0
    elif width == n + ROOT_WIDTH:
        layout, offset = "holosoma", ROOT_WIDTH
    else:
        named = f"{n} joint_names" if names is not None else f"{g1.NUM_JOINTS} G1 joints"
        raise DatasetError(
            f"{path}: joint_pos has {width} columns; with {named} it must have {n} "
            f"(mjlab: joints only) or {n + ROOT_WIDTH} (holosoma: root position, root "
            "quaternion wxyz, joints)")
    if names is None:
        return layout, offset + np.arange(g1.NUM_JOINTS)
    missing = [j for j in g1.JOINT_NAMES if j not in names]
    if missing:
        raise DatasetError(f"{path}: joint_names lacks {', '.join(missing)}; a G1 motion "
                           f"names all of {', '.join(g1.JOINT_NAMES)}")
    extra = [j for j in names if j not in g1.JOINT_NAMES]
    if extra:
        log.info("%s: ignoring joints the G1 lacks: %s", path, ", ".join(extra))
    return layout, offset + np.array([names.index(j) for j in g1.JOINT_NAMES])


def _root_from_bodies(path: Path, z, body_names: list[str] | None) -> np.ndarray:
    missing = [k for k in ("body_pos_w", "body_quat_w") if k not in z.files]
    if missing:
        raise DatasetError(f"{path} lacks {', '.join(missing)}; an mjlab motion npz (joints "
                           f"only in joint_pos) has {', '.join(NPZ_KEYS)}")
    b = 0
    if body_names is not None:
        if g1.ROOT_BODY not in body_names:
            raise DatasetError(f"{path}: body_names has no {g1.ROOT_BODY!r}; bodies: "
                               f"{', '.join(body_names)}")
        b = body_names.index(g1.ROOT_BODY)
    return np.concatenate([z["body_pos_w"][:, b], z["body_quat_w"][:, b]], axis=1)


def _array(path: Path, z, key: str, width: int, frames: int) -> np.ndarray:
    a = np.asarray(z[key], float)
    if a.shape != (frames, width):
        raise DatasetError(f"{path}: {key} has shape {a.shape}, expected ({frames}, {width})")
    return a


def _object_track(path: Path, z, frames: int, body_names: list[str] | None) -> ObjectTrack | None:
    present = [k for k in OBJECT_KEYS if k in z.files]
    if not present:
        return None
    for group in (OBJECT_KEYS[:2], OBJECT_KEYS[2:]):
        have = [k for k in group if k in z.files]
        if have and len(have) != len(group):
            raise DatasetError(f"{path} has {have[0]} without "
                               f"{', '.join(k for k in group if k not in have)}")
    if "object_pos_w" not in z.files:
        raise DatasetError(f"{path} has object velocities without object_pos_w and "
                           "object_quat_w")
    pose = np.concatenate([_array(path, z, "object_pos_w", 3, frames),
                           _array(path, z, "object_quat_w", 4, frames)], axis=1)
    vel = None
    if "object_lin_vel_w" in z.files:
        vel = np.concatenate([_array(path, z, "object_lin_vel_w", 3, frames),
                              _array(path, z, "object_ang_vel_w", 3, frames)], axis=1)
    grip = None
    if "hands_closed" in z.files:
        grip = np.asarray(z["hands_closed"], float).reshape(-1)
        if grip.shape != (frames,):
            raise DatasetError(f"{path}: hands_closed has {grip.size} values for {frames} "
                               "frames")
    name = _names(z, "object_name")
    if name:
        obj_name = name[0]
    else:
        # holosoma's scene holds the robot's bodies, the world and the object.
        from datagen.sim.kinematics import robot_body_names

        robot = set(robot_body_names()) | {"world"}
        others = [b for b in body_names or () if b not in robot]
        obj_name = others[0] if len(others) == 1 else None
    return ObjectTrack(pose=pose, velocity=vel, hands_closed=grip, name=obj_name)


def read_npz(path: Path, *, fps: float | None = None) -> Motion:
    """The motion in an NPZ file of either layout (``fps`` overrides the file's)."""
    try:
        with np.load(path) as z:
            missing = [k for k in ("fps", "joint_pos") if k not in z.files]
            if missing:
                raise DatasetError(f"{path} lacks {', '.join(missing)}; a motion npz has "
                                   f"{', '.join(NPZ_KEYS)}")
            f = float(np.asarray(z["fps"]).reshape(-1)[0])
            jp = np.asarray(z["joint_pos"], float)
            if jp.ndim != 2:
                raise DatasetError(f"{path}: joint_pos has shape {jp.shape}, expected (T, "
                                   f"{g1.NUM_JOINTS}) or (T, {g1.NUM_JOINTS + ROOT_WIDTH})")
            body_names = _names(z, "body_names")
            layout, cols = _joint_columns(path, _names(z, "joint_names"), jp.shape[1])
            if layout == "holosoma":
                root = jp[:, :ROOT_WIDTH]
            else:
                root = np.asarray(_root_from_bodies(path, z, body_names), float)
                if len(root) != len(jp):
                    raise DatasetError(f"{path}: body_pos_w has {len(root)} frames, "
                                       f"joint_pos {len(jp)}")
            obj = _object_track(path, z, len(jp), body_names)
    except DatasetError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"{path} is not a readable npz file ({exc})") from None
    rate = float(fps or f)
    if not rate > 0:
        raise DatasetError(f"{path}: fps must be > 0, got {rate:g}")
    return Motion(root_pose=root.astype(float), joint_pos=jp[:, cols], fps=rate, layout=layout,
                  obj=obj)
