"""The one reader of haul datasets, built on lerobot's ``LeRobotDatasetMetadata``.

Every part of haul that reads a dataset (the dataset tools, training's
reference motions, evaluation, the viewer) opens it with :func:`open_dataset`:
lerobot's metadata (``meta/info.json``, ``meta/episodes/``, ``meta/tasks.parquet``)
loaded by lerobot itself from the local folder, plus haul's own
(``meta/haul.json``, ``meta/haul_episodes.jsonl``). An episode's frames are read
from the data file lerobot's metadata names for it, rows
``dataset_from_index`` to ``dataset_to_index``. A missing, truncated or corrupt
file raises :class:`DatasetError` naming the file and what is wrong with it.

lerobot downloads a dataset's metadata from the Hugging Face Hub when a file it
needs is missing locally; :func:`open_dataset` checks those files first, so a
local dataset is never looked up on the network.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from datagen.dataset.errors import DatasetError

if TYPE_CHECKING:  # lerobot (and torch with it) is imported only when a dataset is opened
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

log = logging.getLogger(__name__)

NO_OBJECT = "none"


def read_json(path: Path) -> object:
    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DatasetError(f"{path} is not valid JSON ({exc})") from None


def read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    out = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path} cannot be read ({exc})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except ValueError as exc:
            raise DatasetError(f"{path} line {n} is not valid JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise DatasetError(f"{path} line {n} is not a JSON object")
        out.append(doc)
    return out


def write_jsonl(path: Path, docs: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        for d in docs:
            fh.write(json.dumps(d, default=json_default) + "\n")
    tmp.replace(path)


def json_default(o):
    """JSON fallback for numpy arrays and scalars (anything else as its str)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def read_parquet(path: Path, columns: list[str] | None = None, *,
                 filters: list[tuple] | None = None):
    """A pyarrow table, or DatasetError saying which file is unreadable and why."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    try:
        return pq.read_table(path, columns=columns, filters=filters)
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise DatasetError(f"{path} is not a readable parquet file "
                           f"(truncated or corrupt: {exc})") from None


def column_array(table, name: str) -> np.ndarray:
    """A (N, D) array of a fixed-size list column, or (N,) for a scalar column."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) \
            or pa.types.is_large_list(col.type):
        n = len(col)
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


# Columns lerobot adds to every frame; they stay 1-D when read.
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class EpisodeFacts:
    """One episode as the metadata describes it: LeRobot's row and haul's."""

    index: int
    length: int
    start: int  # first global frame index (lerobot's dataset_from_index)
    stop: int  # one past the last (dataset_to_index)
    tasks: tuple[str, ...]
    data_file: Path
    haul: dict  # the episode's meta/haul_episodes.jsonl object ({} when absent)


class HaulDataset:
    """A haul (or plain LeRobot v3.0) dataset folder, its metadata read and checked.

    ``meta`` is lerobot's own metadata object; ``info``, ``episodes`` and
    ``features`` are its contents as plain dicts. Whole-dataset columns
    (:attr:`table`, :meth:`column`) serve scans over every frame; one
    episode's frames come from :meth:`episode_frames`.
    """

    def __init__(self, root: Path, meta: LeRobotDatasetMetadata, *, haul: dict,
                 haul_episodes: list[dict]) -> None:
        self.root = root
        self.meta = meta
        self.info: dict = meta.info.to_dict()
        rows = meta.episodes.to_list() if meta.episodes is not None else []
        self._positions = [int(r["episode_index"]) for r in rows]
        # LeRobot's meta/episodes rows (dicts), by episode_index
        self.episodes: list[dict] = sorted(rows, key=lambda r: int(r["episode_index"]))
        self.haul = haul  # meta/haul.json ({} when absent)
        self.haul_episodes = haul_episodes

    @property
    def fps(self) -> float:
        return float(self.meta.fps)

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return list(self.meta.video_keys)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(sum(int(e["length"]) for e in self.episodes))

    @property
    def repo_id(self) -> str:
        return self.meta.repo_id

    # -- episodes --------------------------------------------------------------
    def _check_episode(self, episode_index: int) -> int:
        n = self.num_episodes
        i = int(episode_index)
        if not 0 <= i < n:
            raise DatasetError(f"{self.root}: episode {episode_index} is out of range; the "
                               f"dataset has {n} episodes (0..{n - 1})")
        # lerobot looks an episode up by its row in meta/episodes.
        if self._positions[i] != i:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'} lists episode "
                               f"{self._positions[i]} in row {i}; LeRobot needs episodes "
                               f"0..{n - 1} in order")
        return i

    def data_file(self, episode_index: int) -> Path:
        """The data parquet file that holds an episode's frames."""
        i = self._check_episode(episode_index)
        return self.root / self.meta.get_data_file_path(i)

    def data_files(self) -> list[Path]:
        """The data parquet files the episode metadata points at, in order."""
        seen: list[Path] = []
        for e in self.episodes:
            p = self.root / self.meta.data_path.format(chunk_index=int(e["data/chunk_index"]),
                                                       file_index=int(e["data/file_index"]))
            if p not in seen:
                seen.append(p)
        return seen

    def video_file(self, key: str, episode_index: int) -> Path:
        """An episode's video file for ``key`` (KeyError when meta/episodes has no entry)."""
        i = self._check_episode(episode_index)
        return self.root / self.meta.get_video_file_path(i, key)

    def haul_episode(self, episode_index: int) -> dict:
        for e in self.haul_episodes:
            if int(e.get("episode_index", -1)) == int(episode_index):
                return e
        return {}

    def facts(self, episode_index: int) -> EpisodeFacts:
        """What LeRobot's and haul's metadata say about one episode."""
        i = self._check_episode(episode_index)
        row = self.episodes[i]
        return EpisodeFacts(index=i, length=int(row["length"]),
                            start=int(row["dataset_from_index"]),
                            stop=int(row["dataset_to_index"]),
                            tasks=tuple(str(t) for t in row.get("tasks") or ()),
                            data_file=self.data_file(i), haul=self.haul_episode(i))

    def episode_frames(self, episode_index: int, columns: list[str] | None = None
                       ) -> dict[str, np.ndarray]:
        """One episode's frames in frame order, as arrays keyed by feature name:
        (T, D) for vector features, (T,) for lerobot's index columns.

        Only the episode's rows (``dataset_from_index`` to ``dataset_to_index``)
        of the file lerobot's metadata names are decoded, and only ``columns``
        (every non-video feature when None)."""
        f = self.facts(episode_index)
        names = list(columns) if columns is not None else [
            k for k, v in self.features.items() if v.get("dtype") not in ("video", "image")]
        unknown = [c for c in names if c not in self.features]
        if unknown:
            raise DatasetError(f"{self.root}: no feature {', '.join(map(repr, unknown))}; "
                               f"features: {', '.join(self.features)}")
        if not f.data_file.is_file():
            raise DatasetError(f"episode {f.index}'s data file {f.data_file} is missing")
        read = list(dict.fromkeys([*names, "index"]))
        table = read_parquet(f.data_file, columns=read,
                             filters=[("index", ">=", f.start), ("index", "<", f.stop)])
        if table.num_rows != f.length:
            raise DatasetError(f"{f.data_file} holds {table.num_rows} frames of episode "
                               f"{f.index} (index {f.start}..{f.stop - 1}); meta/episodes "
                               f"says {f.length}")
        table = table.sort_by("index")
        return {n: self._as_array(table, n) for n in names}

    # -- every frame -----------------------------------------------------------
    @cached_property
    def table(self):
        """All data rows (pyarrow), concatenated in file order and sorted by ``index``."""
        import pyarrow as pa

        tables = [read_parquet(p) for p in self.data_files()]
        if not tables:
            raise DatasetError(f"{self.root} has no data files")
        t = pa.concat_tables(tables, promote_options="default")
        return t.sort_by("index")

    def column(self, name: str) -> np.ndarray:
        """One column over every frame of the dataset, in ``index`` order."""
        if name not in self.table.column_names:
            raise DatasetError(f"{self.root}: the data has no column {name!r}; columns: "
                               f"{', '.join(self.table.column_names)}")
        return self._as_array(self.table, name)

    def _as_array(self, table, name: str) -> np.ndarray:
        a = column_array(table, name)
        shape = self.features.get(name, {}).get("shape")
        if a.ndim == 1 and shape is not None and list(shape) == [1] \
                and self.features[name].get("dtype") not in ("int64",) \
                and name not in INDEX_COLUMNS:
            a = a.reshape(-1, 1)
        return a

    def episode_slices(self) -> dict[int, slice]:
        """Row ranges of each episode in :attr:`table`, by the data's own
        ``episode_index`` column (which a validator checks against the metadata)."""
        ep = self.column("episode_index")
        out: dict[int, slice] = {}
        if len(ep) == 0:
            return out
        change = np.flatnonzero(np.diff(ep)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(ep)]])
        for s, e in zip(starts, ends, strict=True):
            out[int(ep[s])] = slice(int(s), int(e))
        return out


def _read_haul_meta(root: Path, *, need_haul: bool) -> tuple[dict, list[dict]]:
    haul: dict = {}
    haul_eps: list[dict] = []
    hj = root / "meta" / "haul.json"
    if hj.is_file():
        doc = read_json(hj)
        if not isinstance(doc, dict):
            raise DatasetError(f"{hj} is not a JSON object")
        haul = doc
    elif need_haul:
        raise DatasetError(f"{str(root)!r} is a LeRobot dataset but not a haul one: {hj} is "
                           "missing")
    he = root / "meta" / "haul_episodes.jsonl"
    if he.is_file():
        haul_eps = read_jsonl(he)
    elif need_haul:
        raise DatasetError(f"{he} is missing")
    return haul, haul_eps


def _check_lerobot_files(root: Path) -> dict:
    """meta/info.json, read and checked, once every file lerobot's metadata
    loads is known to be there (a missing one would send lerobot to the Hub)."""
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"{str(root)!r} is not a LeRobot dataset: {info_path} is missing")
    info = read_json(info_path)
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path} is not a LeRobot info file (not a JSON object)")
    if str(info.get("codebase_version", "")) != "v3.0":
        raise DatasetError(f"{info_path}: codebase_version {info.get('codebase_version')!r} is "
                           "not supported; haul reads LeRobot v3.0 datasets")
    if "features" not in info or "fps" not in info:
        raise DatasetError(f"{info_path} is not a LeRobot info file (no 'features' or 'fps')")
    episodes_dir = root / "meta" / "episodes"
    if not sorted(episodes_dir.glob("*/*.parquet")):
        raise DatasetError(f"{episodes_dir} holds no episode metadata files")
    tasks = root / "meta" / "tasks.parquet"
    if int(info.get("total_tasks") or 0) > 0 and not tasks.is_file():
        raise DatasetError(f"{tasks} is missing")
    return info


def open_dataset(path: str | Path, *, need_haul: bool = False) -> HaulDataset:
    """Open a dataset folder's metadata (the data files are read lazily)."""
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"dataset folder {str(root)!r} does not exist")
    if not root.is_dir():
        raise DatasetError(f"{str(root)!r} is not a folder (a dataset is a folder with meta/ "
                           "and data/)")
    _check_lerobot_files(root)
    haul, haul_eps = _read_haul_meta(root, need_haul=need_haul)
    name = (haul.get("recipe") or {}).get("name") or root.name
    meta = _lerobot_metadata(f"haul/{name}", root)
    return HaulDataset(root, meta, haul=haul, haul_episodes=haul_eps)


def _lerobot_metadata(repo_id: str, root: Path) -> LeRobotDatasetMetadata:
    import pyarrow as pa
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    try:
        return LeRobotDatasetMetadata(repo_id, root=root)
    except (OSError, pa.ArrowException, ValueError, KeyError, TypeError) as exc:
        # datasets/pyarrow/json name the bad file in their messages only sometimes
        raise DatasetError(f"{root / 'meta'} cannot be read as LeRobot metadata "
                           f"({type(exc).__name__}: {exc})") from None


def finite_or_none(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
