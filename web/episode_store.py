"""Lazy reading of haul's LeRobot v3.0 datasets for the viewer.

Opening a dataset reads only its metadata, through haul's one dataset reader
(:func:`datagen.dataset.reader.open_dataset`, on lerobot's own metadata API),
so a dataset of hundreds of episodes opens at once; an episode's frames are
read when it is picked, only its rows of the one data file that holds it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from datagen.dataset.errors import DatasetError
from datagen.dataset.reader import open_dataset
from web.errors import ViewerError

log = logging.getLogger(__name__)

# Features the viewer draws or plots (the names of datagen.dataset.writer.FEATURES).
REQUIRED = ("observation.root_pose", "observation.state")
OPTIONAL = (
    "observation.effort",
    "observation.object_pose",
    "observation.hand_poses",
    "observation.grasp_targets",
    "observation.foot_poses",
    "observation.contacts",
    "observation.com",
    "observation.capture_point",
    "observation.support_margin",
    "observation.anchor_pose",
    "observation.hand_state",
    "observation.task_phase",
    "observation.wrist_wrench",
    "action",
)


@dataclass(frozen=True)
class EpisodeSummary:
    """What the episode picker shows, from metadata only."""

    index: int
    length: int
    task: str
    object: str
    mass: float | None
    gates: dict[str, float]
    meta: dict[str, Any]

    def label(self, fps: float) -> str:
        mass = f"{self.mass:.3g} kg" if self.mass is not None else "? kg"
        return f"#{self.index} {self.object} {mass}, {self.length / fps:.1f} s"


@dataclass
class Episode:
    """One episode's frames as (T, n) float arrays keyed by feature name."""

    index: int
    fps: float
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.arrays["observation.root_pose"])

    def get(self, name: str) -> np.ndarray | None:
        return self.arrays.get(name)

    def from_frame(self, start: int) -> Episode:
        """The same episode from frame ``start`` on (to line a reference up with a
        policy rollout that started part-way into it)."""
        return Episode(self.index, self.fps, {k: v[start:] for k, v in self.arrays.items()},
                       dict(self.meta))

    @property
    def root_pose(self) -> np.ndarray:
        return self.arrays["observation.root_pose"]

    @property
    def joint_pos(self) -> np.ndarray:
        return self.arrays["observation.state"]

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.n_frames) / self.fps


class EpisodeStore:
    """A dataset folder opened for browsing; episodes load on demand."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.exists():
            raise ViewerError(f"dataset {str(self.root)!r} does not exist; pass a dataset folder "
                              "written by `haul generate` (it holds meta/info.json)")
        try:
            self.dataset = open_dataset(self.root)
        except DatasetError as exc:
            raise ViewerError(str(exc)) from None
        self.info = self.dataset.info
        feats = self.dataset.features
        missing = [f for f in REQUIRED if f not in feats]
        if missing:
            raise ViewerError(f"{str(self.root)!r} lacks the features {', '.join(missing)}; "
                              "it is not a haul dataset")
        self.features: dict[str, dict] = feats
        self.fps = self.dataset.fps
        n = self.dataset.num_episodes
        if [int(e["episode_index"]) for e in self.dataset.episodes] != list(range(n)):
            raise ViewerError(f"{str(self.root)!r}: meta/episodes does not index episodes "
                              f"0..{n - 1} contiguously")
        if not self.dataset.haul_episodes:
            log.warning("%s has no meta/haul_episodes.jsonl: no object or gate figures", self.root)
        self.summaries = [self._summary(i) for i in range(n)]

    # -- metadata ------------------------------------------------------------
    def _summary(self, i: int) -> EpisodeSummary:
        facts = self.dataset.facts(i)
        doc = facts.haul
        task = doc.get("task") or (facts.tasks[0] if facts.tasks else "")
        mass = doc.get("nominal_mass")
        return EpisodeSummary(
            index=i,
            length=facts.length,
            task=str(task),
            object=str(doc.get("object", "object")),
            mass=float(mass) if mass is not None else None,
            gates={k: float(v) for k, v in doc.get("gates", {}).items()
                   if isinstance(v, int | float)},
            meta=doc,
        )

    def __len__(self) -> int:
        return len(self.summaries)

    @property
    def name(self) -> str:
        return self.root.name

    def check_index(self, i: int) -> int:
        n = len(self)
        if not isinstance(i, int | np.integer) or not 0 <= int(i) < n:
            raise ViewerError(f"episode {i} is out of range: {self.root.name} has {n} episodes "
                              f"(0..{n - 1})")
        return int(i)

    # -- frames --------------------------------------------------------------
    def episode_file(self, i: int) -> Path:
        return self.dataset.data_file(self.check_index(i))

    def load(self, i: int) -> Episode:
        """Read only episode ``i``'s rows (and only the viewer's columns)."""
        i = self.check_index(i)
        want = [c for c in (*REQUIRED, *OPTIONAL) if c in self.features]
        try:
            frames = self.dataset.episode_frames(i, want)
        except DatasetError as exc:
            raise ViewerError(f"cannot read episode {i}: {exc}") from None
        n = self.summaries[i].length
        arrays = {c: np.asarray(a, dtype=np.float64).reshape(n, -1) for c, a in frames.items()}
        log.debug("episode %d: %d frames from %s", i, n, self.episode_file(i))
        return Episode(index=i, fps=self.fps, arrays=arrays, meta=self.summaries[i].meta)

    # -- objects -------------------------------------------------------------
    def object_build_dir(self, build_hash: str | None) -> Path | None:
        """The dataset's own copy of a build (``meta/objects/<hash>``), or None.

        Only a plain hexadecimal name is looked up, and only inside the
        dataset: a dataset from elsewhere cannot point the viewer at a folder
        anywhere on disk."""
        if not isinstance(build_hash, str) or not build_hash \
                or not all(c in "0123456789abcdef" for c in build_hash):
            return None
        d = self.root / "meta" / "objects" / build_hash
        return d if d.is_dir() and not d.is_symlink() else None

    @cached_property
    def total_frames(self) -> int:
        return self.dataset.num_frames
