"""Lazy reading of haul's LeRobot v3.0 datasets for the viewer.

Opening a dataset reads only its small metadata (``meta/info.json``, the index
columns of ``meta/episodes/*.parquet`` and ``meta/haul_episodes.jsonl``), so a
dataset of hundreds of episodes opens at once; an episode's frames are read
when it is picked, from the one data file that holds it, filtered on
``episode_index`` so only its row groups are decoded.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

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
    "action",
)
_INDEX_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index",
                  "dataset_from_index", "dataset_to_index")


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
        if not self.root.is_dir():
            raise ViewerError(f"dataset {str(self.root)!r} is a file, not a dataset folder")
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise ViewerError(f"{str(self.root)!r} is not a LeRobot dataset: no meta/info.json")
        try:
            self.info = json.loads(info_path.read_text())
        except (OSError, ValueError) as exc:
            raise ViewerError(f"cannot read {str(info_path)!r}: {exc}") from None
        version = self.info.get("codebase_version")
        if version != "v3.0":
            raise ViewerError(f"{str(self.root)!r} is a LeRobot {version} dataset; the viewer "
                              "reads v3.0 only")
        feats = self.info.get("features", {})
        missing = [f for f in REQUIRED if f not in feats]
        if missing:
            raise ViewerError(f"{str(self.root)!r} lacks the features {', '.join(missing)}; "
                              "it is not a haul dataset")
        self.features: dict[str, dict] = feats
        self.fps = float(self.info.get("fps", 50))
        self.data_path: str = self.info.get(
            "data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
        self._index = self._read_index()
        self._haul = self._read_haul_episodes()
        self.summaries = [self._summary(i) for i in range(len(self._index["episode_index"]))]

    # -- metadata ------------------------------------------------------------
    def _read_index(self) -> dict[str, np.ndarray]:
        import pyarrow.parquet as pq

        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise ViewerError(f"{str(self.root)!r} has no meta/episodes/*.parquet; is the "
                              "dataset finalized?")
        cols: dict[str, list] = {c: [] for c in (*_INDEX_COLUMNS, "tasks")}
        for f in files:
            try:
                names = pq.read_schema(f).names
                want = [c for c in cols if c in names]
                t = pq.read_table(f, columns=want)
            except Exception as exc:  # pyarrow raises several types for bad files
                raise ViewerError(f"cannot read episode index {str(f)!r}: {exc}") from None
            for c in cols:
                cols[c].extend(t.column(c).to_pylist() if c in want else [None] * t.num_rows)
        out = {c: np.asarray(v) for c, v in cols.items() if c != "tasks"}
        order = np.argsort(out["episode_index"])
        out = {c: v[order] for c, v in out.items()}
        out["tasks"] = [cols["tasks"][i] for i in order]
        if not np.array_equal(out["episode_index"], np.arange(len(order))):
            raise ViewerError(f"{str(self.root)!r}: meta/episodes does not index episodes "
                              f"0..{len(order) - 1} contiguously")
        return out

    def _read_haul_episodes(self) -> dict[int, dict]:
        path = self.root / "meta" / "haul_episodes.jsonl"
        if not path.is_file():
            log.warning("%s has no meta/haul_episodes.jsonl: no object or gate figures", self.root)
            return {}
        from datagen.dataset.reader import DatasetError, read_jsonl

        try:
            docs = read_jsonl(path)
        except DatasetError as exc:
            raise ViewerError(str(exc)) from None
        return {int(doc.get("episode_index", n)): doc for n, doc in enumerate(docs)}

    def _summary(self, i: int) -> EpisodeSummary:
        doc = self._haul.get(i, {})
        tasks = self._index["tasks"][i]
        task = doc.get("task") or (tasks[0] if tasks else "")
        mass = doc.get("nominal_mass")
        return EpisodeSummary(
            index=i,
            length=int(self._index["length"][i]),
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
        i = self.check_index(i)
        chunk = int(self._index["data/chunk_index"][i])
        file = int(self._index["data/file_index"][i])
        return self.root / self.data_path.format(chunk_index=chunk, file_index=file)

    def load(self, i: int) -> Episode:
        """Read only episode ``i``'s rows (and only the viewer's columns)."""
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        i = self.check_index(i)
        path = self.episode_file(i)
        if not path.is_file():
            raise ViewerError(f"episode {i}'s data file {str(path)!r} is missing")
        want = [c for c in (*REQUIRED, *OPTIONAL) if c in self.features]
        try:
            table = pq.read_table(path, columns=[*want, "frame_index"],
                                  filters=[("episode_index", "==", i)])
        except Exception as exc:
            raise ViewerError(f"cannot read episode {i} from {str(path)!r}: {exc}") from None
        table = table.sort_by("frame_index")
        n = table.num_rows
        expected = int(self._index["length"][i])
        if n != expected:
            raise ViewerError(f"episode {i}: {str(path)!r} holds {n} frames, meta/episodes says "
                              f"{expected}")
        arrays = {}
        for c in want:
            col = table.column(c).combine_chunks()
            if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
                col = pc.list_flatten(col)
            flat = col.to_numpy(zero_copy_only=False)
            arrays[c] = np.asarray(flat, dtype=np.float64).reshape(n, -1)
        log.debug("episode %d: %d frames from %s", i, n, path)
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
        return int(np.sum(self._index["length"]))
