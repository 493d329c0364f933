"""Reference motions from haul LeRobot datasets, sampled in batches.

Each episode becomes arrays at the control rate (50 Hz): root pose and
velocity, joint positions and velocities, torso (anchor) pose, object pose and
velocity, hand state, and the heading-frame path command. Start times are
drawn with BeyondMimic's adaptive sampling: time bins where episodes failed
are drawn more often.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learning.errors import LearningError

FPS = 50
COLUMNS = {
    "root_pose": "observation.root_pose",
    "root_vel": "observation.root_velocity",
    "joint_pos": "observation.state",
    "joint_vel": "observation.velocity",
    "anchor_pose": "observation.anchor_pose",
    "object_pose": "observation.object_pose",
    "object_vel": "observation.object_velocity",
    "hands_closed": "observation.hand_state",
    "command": "observation.command",
    "action": "action",
}
# Columns a motion may lack (imported motions): filled with zeros.
OPTIONAL_COLUMNS = {"policy_command": ("observation.policy_command", 3),
                    "hand_poses": ("observation.hand_poses", 14)}


POSE_COLUMNS = ("root_pose", "anchor_pose", "object_pose")  # position + wxyz quaternion



class MotionError(LearningError):
    """A dataset cannot be used as reference motions."""


@dataclass
class Motion:
    episode_index: int
    seed: int | None
    object: str
    arrays: dict[str, np.ndarray]

    @property
    def length(self) -> int:
        return len(self.arrays["root_pose"])

    @property
    def duration(self) -> float:
        return self.length / FPS

    def at(self, k: np.ndarray | int) -> dict[str, np.ndarray]:
        k = np.clip(np.asarray(k), 0, self.length - 1)
        return {name: a[k] for name, a in self.arrays.items()}

    def add_body_kinematics(self, bodies: tuple[str, ...]) -> None:
        """Poses of ``bodies`` from the rig's forward kinematics of the recorded
        root pose and joints, and their world velocities by central differences:
        ``body_pos`` (T, B, 3), ``body_quat`` (T, B, 4), ``body_lin_vel``, ``body_ang_vel``."""
        from datagen.sim.kinematics import body_poses

        pos, quat = body_poses(self.arrays["root_pose"], self.arrays["joint_pos"],
                               bodies=list(bodies))
        self.arrays["body_pos"] = pos
        self.arrays["body_quat"] = quat
        self.arrays["body_lin_vel"] = np.gradient(pos, 1.0 / FPS, axis=0)
        self.arrays["body_ang_vel"] = angular_velocity(quat, FPS)


def angular_velocity(quat: np.ndarray, fps: float) -> np.ndarray:
    """World angular velocity (T, ..., 3) of a quaternion track (T, ..., 4), by
    central differences (one-sided at the ends)."""
    from datagen.sim.rotations import quat_conj, quat_mul

    if len(quat) < 2:
        return np.zeros(quat.shape[:-1] + (3,))
    nxt = np.concatenate([quat[1:], quat[-1:]])
    prv = np.concatenate([quat[:1], quat[:-1]])
    span = np.full(len(quat), 2.0)
    span[0] = span[-1] = 1.0
    dq = quat_mul(nxt, quat_conj(prv))
    dq = np.where(dq[..., :1] < 0, -dq, dq)  # shortest rotation
    s = np.linalg.norm(dq[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, dq[..., :1])
    axis = np.divide(dq[..., 1:], s, out=np.zeros_like(dq[..., 1:]), where=s > 1e-12)
    dt = (span / fps).reshape((-1,) + (1,) * (quat.ndim - 1))
    return axis * angle / dt


def resample(arrays: dict[str, np.ndarray], fps_in: float, fps_out: float = FPS
             ) -> dict[str, np.ndarray]:
    """Arrays recorded at ``fps_in`` at ``fps_out``: linear for vectors, slerp for
    the quaternion halves of poses, nearest for the hand state."""
    from datagen.sim.rotations import quat_slerp

    n = len(arrays["root_pose"])
    t_in = np.arange(n) / fps_in
    t_out = np.arange(int(np.floor(t_in[-1] * fps_out)) + 1) / fps_out
    i = np.clip(np.searchsorted(t_in, t_out, side="right") - 1, 0, n - 1)
    j = np.minimum(i + 1, n - 1)
    w = np.where(j > i, (t_out - t_in[i]) * fps_in, 0.0)
    out = {}
    for name, a in arrays.items():
        if name == "hands_closed":
            out[name] = a[np.where(w < 0.5, i, j)]
            continue
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        out[name] = (1 - ww) * a[i] + ww * a[j]
        if name in POSE_COLUMNS:
            out[name][:, 3:] = quat_slerp(a[i, 3:], a[j, 3:], w)
    return out


def load_motions(root: str | Path, *, episodes: list[int] | None = None) -> list[Motion]:
    """The episodes of a haul dataset (all, or those listed) as reference motions
    at the control rate, read through haul's dataset reader."""
    from datagen.dataset.errors import DatasetError
    from datagen.dataset.reader import open_dataset

    root = Path(root)
    try:
        ds = open_dataset(root)
    except DatasetError as exc:
        raise MotionError(str(exc)) from None
    missing = [c for c in COLUMNS.values() if c not in ds.features]
    if missing:
        raise MotionError(f"{root} lacks the columns {missing}; is it a haul dataset?")
    optional = [col for col, _ in OPTIONAL_COLUMNS.values() if col in ds.features]
    out = []
    for e in ds.episodes:
        ep = int(e["episode_index"])
        if episodes is not None and ep not in episodes:
            continue
        try:
            frames = ds.episode_frames(ep, [*COLUMNS.values(), *optional])
        except DatasetError as exc:
            raise MotionError(str(exc)) from None
        n = int(e["length"])
        arrays = {name: frames[col].astype(np.float64) for name, col in COLUMNS.items()}
        for name, (col, width) in OPTIONAL_COLUMNS.items():
            arrays[name] = (frames[col].astype(np.float64) if col in frames
                            else np.zeros((n, width)))
        arrays["hands_closed"] = arrays["hands_closed"].reshape(-1)
        if abs(ds.fps - FPS) > 1e-9:
            arrays = resample(arrays, ds.fps)
        meta = ds.haul_episode(ep)
        out.append(Motion(ep, meta.get("seed"), meta.get("object", "unknown"), arrays))
    if not out:
        raise MotionError(f"no episodes {episodes} in {root}")
    return out


class MotionFrames:
    """Every motion's arrays stacked, for batched lookups of (motion, frame)."""

    def __init__(self, motions: list[Motion]) -> None:
        self.lengths = np.array([mo.length for mo in motions])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        self.arrays = {k: np.concatenate([mo.arrays[k] for mo in motions])
                       for k in motions[0].arrays}

    def at(self, motion_idx: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        """Frame ``t`` (clamped to the motion) of each ``motion_idx``."""
        flat = self.offsets[motion_idx] + np.clip(t, 0, self.lengths[motion_idx] - 1)
        return {k: v[flat] for k, v in self.arrays.items()}

    def ended(self, motion_idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        return t >= self.lengths[motion_idx] - 1


def vec_env_counters(env, num_envs: int, episode_s: float, seed: int, device: str) -> None:
    """The attributes rsl-rl's runner reads off a VecEnv, plus the env's RNG."""
    import torch

    from datagen.sim import g1
    from datagen.sim.rig import CONTROL_DT

    env.device = torch.device(device)
    env.num_envs = num_envs
    env.num_actions = g1.NUM_JOINTS
    env.max_episode_length = int(round(episode_s / CONTROL_DT))
    env.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
    env.rng = np.random.default_rng(seed)


class AdaptiveSampler:
    """Failure-weighted start-time sampling over (motion, time-bin) cells."""

    def __init__(self, motions: list[Motion], *, bin_s: float = 1.0, horizon_s: float = 0.0,
                 alpha: float = 0.001, uniform_mix: float = 0.1,
                 rng: np.random.Generator | None = None) -> None:
        self.motions = motions
        self.bin = int(round(bin_s * FPS))
        self.rng = rng or np.random.default_rng(0)
        self.uniform_mix = uniform_mix
        self.alpha = alpha
        cells = []
        for mi, m in enumerate(motions):
            last = max(m.length - int(horizon_s * FPS) - 1, 1)
            for b in range(0, last, self.bin):
                cells.append((mi, b, min(b + self.bin, last)))
        if not cells:
            raise MotionError("reference motions are shorter than the episode horizon")
        self.cells = cells
        self.failure = np.zeros(len(cells))

    def probabilities(self) -> np.ndarray:
        w = self.failure + 1e-3
        p = w / w.sum()
        return (1 - self.uniform_mix) * p + self.uniform_mix / len(self.cells)

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(motion index, start frame, cell index) for n episodes."""
        idx = self.rng.choice(len(self.cells), size=n, p=self.probabilities())
        mi = np.array([self.cells[i][0] for i in idx])
        lo = np.array([self.cells[i][1] for i in idx])
        hi = np.array([self.cells[i][2] for i in idx])
        start = lo + (self.rng.random(n) * (hi - lo)).astype(int)
        return mi, start, idx

    def update(self, cells: np.ndarray, failed: np.ndarray) -> None:
        """Exponential average of the failure rate of each cell."""
        for c, f in zip(cells, failed, strict=True):
            self.failure[c] = (1 - 0.1) * self.failure[c] + 0.1 * float(f)
        self.failure *= 1 - self.alpha


def standing_motion(seconds: float = 20.0) -> Motion:
    """A standing reference at the default pose, for benches and exports that
    need a motion but no dataset."""
    from datagen.sim import g1

    T = int(round(seconds * 50))
    root = np.tile([0.0, 0.0, 0.76, 1.0, 0.0, 0.0, 0.0], (T, 1))
    arrays = {
        "root_pose": root, "root_vel": np.zeros((T, 6)),
        "joint_pos": np.tile(g1.DEFAULT_JOINT_POS, (T, 1)), "joint_vel": np.zeros((T, 29)),
        "anchor_pose": root.copy(), "object_pose": root.copy(), "object_vel": np.zeros((T, 6)),
        "hands_closed": np.zeros(T), "command": np.zeros((T, 3)),
        "policy_command": np.zeros((T, 3)),
        "action": np.tile(g1.DEFAULT_JOINT_POS, (T, 1)),
    }
    return Motion(0, None, "none", arrays)
