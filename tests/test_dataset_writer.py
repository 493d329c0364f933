"""haul's shard writer against lerobot's own frame-by-frame writer."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen.dataset.writer import FEATURES, FPS, ROBOT_TYPE, features, frame_arrays, write_shard


def random_frames(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = {key: rng.normal(size=(n, len(names))) for key, names, _ in FEATURES.values()}
    frames["hands_closed"] = rng.random((n, 1)) > 0.5
    frames["phase"] = rng.integers(0, 9, size=(n, 1))
    frames["timestamp"] = np.arange(n) / FPS
    return frames


def lerobot_shard(root, frames, task: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id="haul/ref", fps=FPS, features=features(), root=root,
                               robot_type=ROBOT_TYPE, use_videos=False)
    arrays = frame_arrays(frames)
    for i in range(len(frames["timestamp"])):
        ds.add_frame({**{k: v[i] for k, v in arrays.items()}, "task": task})
    ds.save_episode()
    ds.finalize()


def test_shard_equals_lerobots_own_writer_column_for_column(tmp_path):
    frames = random_frames(137)
    task = "carry the frame: walk 2 m forward"
    write_shard(tmp_path / "haul", repo_id="haul/ref", frames=frames, task=task)
    lerobot_shard(tmp_path / "lerobot", frames, task)
    a, b = tmp_path / "haul", tmp_path / "lerobot"
    files = sorted(p.relative_to(b) for p in b.rglob("*.parquet"))
    assert files == sorted(p.relative_to(a) for p in a.rglob("*.parquet"))
    assert len(files) == 3  # data, episodes, tasks
    for rel in files:
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        assert ta.schema == tb.schema, rel
        for name in tb.column_names:
            assert ta.column(name).equals(tb.column(name)), (rel, name)
    for rel in ("meta/info.json", "meta/stats.json"):
        assert json.loads((a / rel).read_text()) == json.loads((b / rel).read_text()), rel


def test_shard_loads_with_lerobot_and_holds_the_frames(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = random_frames(40, seed=3)
    write_shard(tmp_path / "s", repo_id="haul/s", frames=frames, task="carry")
    ds = LeRobotDataset("haul/s", root=tmp_path / "s")
    assert len(ds) == 40 and ds.meta.total_episodes == 1
    item = ds[7]
    np.testing.assert_array_equal(item["action"].numpy(),
                                  frames["action"][7].astype(np.float32))
    assert float(item["observation.task_phase"]) == float(frames["phase"][7, 0])
    assert item["task"] == "carry"
    assert float(item["timestamp"]) == pytest.approx(7 / FPS)
