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
import pandas as pd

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


class MotionError(ValueError):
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


def load_motions(root: str | Path, *, episodes: list[int] | None = None) -> list[Motion]:
    root = Path(root)
    data = sorted((root / "data").rglob("*.parquet"))
    if not data:
        raise MotionError(f"{root} holds no LeRobot data files (data/**/*.parquet)")
    from datagen.dataset_io import read_jsonl

    jl = root / "meta" / "haul_episodes.jsonl"
    metas = {int(e["episode_index"]): e for e in read_jsonl(jl)} if jl.is_file() else {}
    frames = pd.concat([pd.read_parquet(f) for f in data]).sort_values("index")
    missing = [c for c in COLUMNS.values() if c not in frames.columns]
    if missing:
        raise MotionError(f"{root} lacks the columns {missing}; is it a haul dataset?")
    out = []
    for ep, group in frames.groupby("episode_index"):
        ep = int(ep)
        if episodes is not None and ep not in episodes:
            continue
        arrays = {name: np.stack(group[col].to_numpy()).astype(np.float64)
                  for name, col in COLUMNS.items()}
        arrays["hands_closed"] = arrays["hands_closed"].reshape(-1)
        meta = metas.get(ep, {})
        out.append(Motion(ep, meta.get("seed"), meta.get("object", "unknown"), arrays))
    if not out:
        raise MotionError(f"no episodes {episodes} in {root}")
    return out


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
