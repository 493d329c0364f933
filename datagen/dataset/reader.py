"""Reading haul LeRobot datasets without tracebacks: one error type, clear messages.

Every dataset tool (info, validate, export, split, merge, push) opens a
dataset through :func:`open_dataset`, which reads LeRobot's metadata and
haul's own (``meta/haul.json``, ``meta/haul_episodes.jsonl``). A missing,
truncated or corrupt file raises :class:`DatasetError` naming the file and
what is wrong with it.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from datagen.dataset.errors import DatasetError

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


def read_parquet(path: Path, columns: list[str] | None = None):
    """A pyarrow table, or DatasetError saying which file is unreadable and why."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DatasetError(f"{path} is missing")
    try:
        return pq.read_table(path, columns=columns)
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


@dataclass
class Dataset:
    """A haul (or plain LeRobot v3.0) dataset folder, its metadata read and checked."""

    root: Path
    info: dict
    episodes: list[dict]  # LeRobot's meta/episodes rows (dicts), by episode_index
    haul: dict = field(default_factory=dict)  # meta/haul.json ({} when absent)
    haul_episodes: list[dict] = field(default_factory=list)

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(sum(int(e["length"]) for e in self.episodes))

    @property
    def repo_id(self) -> str:
        name = (self.haul.get("recipe") or {}).get("name") or self.root.name
        return f"haul/{name}"

    def data_files(self) -> list[Path]:
        """The data parquet files the episode metadata points at, in order."""
        tpl = self.info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
        seen: list[Path] = []
        for e in self.episodes:
            p = self.root / tpl.format(chunk_index=int(e["data/chunk_index"]),
                                       file_index=int(e["data/file_index"]))
            if p not in seen:
                seen.append(p)
        return seen

    def video_file(self, key: str, episode: dict) -> Path:
        tpl = self.info.get("video_path") or \
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        return self.root / tpl.format(video_key=key,
                                      chunk_index=int(episode[f"videos/{key}/chunk_index"]),
                                      file_index=int(episode[f"videos/{key}/file_index"]))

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
        if name not in self.table.column_names:
            raise DatasetError(f"{self.root}: the data has no column {name!r}; columns: "
                               f"{', '.join(self.table.column_names)}")
        a = column_array(self.table, name)
        shape = self.features.get(name, {}).get("shape")
        if a.ndim == 1 and shape is not None and list(shape) == [1] \
                and self.features[name].get("dtype") not in ("int64",) \
                and name not in ("timestamp", "frame_index", "episode_index", "index",
                                 "task_index"):
            a = a.reshape(-1, 1)
        return a

    def episode_slices(self) -> dict[int, slice]:
        """Row ranges of each episode in :attr:`table` (rows sorted by index)."""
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

    def episode_arrays(self, episode_index: int, names: list[str]) -> dict[str, np.ndarray]:
        sl = self.episode_slices().get(int(episode_index))
        if sl is None:
            raise DatasetError(f"{self.root}: no data for episode {episode_index}; episodes: "
                               f"0..{self.num_episodes - 1}")
        return {n: self.column(n)[sl] for n in names}

    def haul_episode(self, episode_index: int) -> dict:
        for e in self.haul_episodes:
            if int(e.get("episode_index", -1)) == int(episode_index):
                return e
        return {}


def open_dataset(path: str | Path, *, need_haul: bool = False) -> Dataset:
    """Open a dataset folder's metadata (the data files are read lazily)."""
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"dataset folder {str(root)!r} does not exist")
    if not root.is_dir():
        raise DatasetError(f"{str(root)!r} is not a folder (a dataset is a folder with meta/ "
                           "and data/)")
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"{str(root)!r} is not a LeRobot dataset: {info_path} is missing")
    info = read_json(info_path)
    if not isinstance(info, dict) or "features" not in info or "fps" not in info:
        raise DatasetError(f"{info_path} is not a LeRobot info file (no 'features' or 'fps')")
    if str(info.get("codebase_version", "")) != "v3.0":
        raise DatasetError(f"{info_path}: codebase_version {info.get('codebase_version')!r} is "
                           "not supported; haul reads LeRobot v3.0 datasets")
    ep_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not ep_files:
        raise DatasetError(f"{root / 'meta' / 'episodes'} holds no episode metadata files")
    rows: list[dict] = []
    for f in ep_files:
        rows.extend(read_parquet(f).to_pylist())
    rows.sort(key=lambda r: int(r["episode_index"]))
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
    return Dataset(root=root, info=info, episodes=rows, haul=haul, haul_episodes=haul_eps)


def finite_or_none(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
