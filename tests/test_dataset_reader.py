"""The one dataset reader (datagen.dataset.reader) on a generated dataset, against
lerobot's own LeRobotDataset."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from datagen.dataset.reader import DatasetError, EpisodeFacts, open_dataset

COMPARED = ("observation.state", "observation.root_pose", "observation.object_pose", "action",
            "observation.hand_state", "timestamp", "frame_index", "index")


def _copy(src: Path, tmp_path: Path, name: str = "ds") -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


@pytest.fixture
def offline(monkeypatch):
    """Any attempt to open a network connection fails the test."""
    def refuse(self, address):
        raise AssertionError(f"the dataset reader tried to connect to {address}")
    monkeypatch.setattr(socket.socket, "connect", refuse)


def test_frames_equal_what_lerobot_dataset_returns(short_dataset):
    from datagen.dataset.writer import quiet_lerobot

    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = open_dataset(short_dataset)
    ours = ds.episode_frames(1, list(COMPARED))
    theirs = LeRobotDataset("haul/test", root=short_dataset, episodes=[1], video_backend="pyav")
    n = ds.facts(1).length
    assert len(theirs) == n
    items = [theirs[k] for k in range(n)]
    for name in COMPARED:
        want = np.stack([np.asarray(it[name]) for it in items])
        got = ours[name]
        assert got.shape == want.reshape(got.shape).shape, name
        np.testing.assert_array_equal(got, want.reshape(got.shape), err_msg=name)
    assert ours["observation.state"].shape == (n, 29)
    assert ours["observation.hand_state"].shape == (n, 1)
    assert ours["index"].shape == (n,)


def test_episode_boundaries_and_facts(short_dataset):
    ds = open_dataset(short_dataset)
    info = json.loads((short_dataset / "meta" / "info.json").read_text())
    haul = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
            .read_text().splitlines()]
    assert ds.num_episodes == info["total_episodes"] == 2
    assert ds.num_frames == info["total_frames"]
    f0, f1 = ds.facts(0), ds.facts(1)
    assert isinstance(f0, EpisodeFacts)
    assert (f0.start, f0.stop, f1.start, f1.stop) == (0, f0.length, f0.length,
                                                     f0.length + f1.length)
    for f, doc in ((f0, haul[0]), (f1, haul[1])):
        assert f.length == doc["frames"] > 100
        assert f.haul["object"] == "scaffold_frame" and f.haul["nominal_mass"] == 3.0
        assert f.haul["seed"] == doc["seed"]
        assert f.tasks == (doc["task"],)
        assert f.data_file == short_dataset / ds.meta.get_data_file_path(f.index)
        assert f.data_file.is_file()
        fr = ds.episode_frames(f.index, ["episode_index", "frame_index", "index",
                                         "timestamp"])
        np.testing.assert_array_equal(fr["episode_index"], np.full(f.length, f.index))
        np.testing.assert_array_equal(fr["frame_index"], np.arange(f.length))
        np.testing.assert_array_equal(fr["index"], np.arange(f.start, f.stop))
        np.testing.assert_allclose(fr["timestamp"], np.arange(f.length) / 50.0, atol=1e-5)
    assert haul[0]["seed"] != haul[1]["seed"]
    # Every non-video feature by default.
    assert set(ds.episode_frames(0)) == set(ds.features)


def test_fps_and_features_come_from_lerobot_metadata(short_dataset, tmp_path):
    ds = open_dataset(short_dataset)
    assert ds.fps == 50.0 and isinstance(ds.fps, float)
    assert ds.features["observation.state"]["shape"] == [29]
    assert ds.features["observation.state"]["names"][3] == "left_knee_joint"
    assert ds.repo_id == "haul/short" and ds.video_keys == []
    fast = _copy(short_dataset, tmp_path)
    info = json.loads((fast / "meta" / "info.json").read_text())
    info["fps"] = 100
    (fast / "meta" / "info.json").write_text(json.dumps(info))
    assert open_dataset(fast).fps == 100.0


def test_a_local_dataset_never_touches_the_network(short_dataset, tmp_path, offline):
    assert open_dataset(short_dataset).num_episodes == 2
    # lerobot would fetch a missing metadata file from the Hub: the reader says it is missing.
    for rel in ("meta/tasks.parquet", "meta/episodes"):
        broken = _copy(short_dataset, tmp_path, rel.replace("/", "_"))
        p = broken / rel
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
        with pytest.raises(DatasetError, match=str(p.name)):
            open_dataset(broken)


def test_missing_info_json_is_a_clear_error(short_dataset, tmp_path):
    ds = _copy(short_dataset, tmp_path)
    (ds / "meta" / "info.json").unlink()
    with pytest.raises(DatasetError, match=r"not a LeRobot dataset: .*meta/info\.json is "
                                           r"missing"):
        open_dataset(ds)
    (ds / "meta" / "info.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"info\.json is not valid JSON"):
        open_dataset(ds)
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nope")


def test_truncated_parquet_is_a_clear_error(short_dataset, tmp_path):
    ds = _copy(short_dataset, tmp_path)
    f = sorted((ds / "data").rglob("*.parquet"))[0]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    opened = open_dataset(ds)  # the metadata is intact
    with pytest.raises(DatasetError, match=r"file-000\.parquet is not a readable parquet file "
                                           r"\(truncated or corrupt"):
        opened.episode_frames(0, ["observation.state"])
    ep = sorted((ds / "meta" / "episodes").rglob("*.parquet"))[0]
    ep.write_bytes(ep.read_bytes()[:100])
    with pytest.raises(DatasetError, match="cannot be read as LeRobot metadata"):
        open_dataset(ds)


def test_bad_episode_or_column_names_the_valid_choices(short_dataset):
    ds = open_dataset(short_dataset)
    with pytest.raises(DatasetError, match=r"episode 2 is out of range.*2 episodes \(0\.\.1\)"):
        ds.episode_frames(2)
    with pytest.raises(DatasetError, match=r"no feature 'observation\.nope'.*observation\.state"):
        ds.episode_frames(0, ["observation.nope"])
