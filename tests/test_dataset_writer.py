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


def test_environment_state_is_the_object_in_the_heading_frame():
    from scipy.spatial.transform import Rotation

    from datagen.dataset.writer import ENVIRONMENT_STATE, environment_state

    yaw = np.radians([90.0, -30.0])
    tilt = Rotation.from_euler("xyz", np.c_[[0.05, -0.04], [0.1, 0.02], yaw])
    root_q = tilt.as_quat(scalar_first=True)
    root = np.c_[[[1.0, 2.0, 0.75], [0.0, 0.0, 0.74]], root_q]
    heading = Rotation.from_euler("z", yaw[:, None])
    ahead = heading.apply([[0.4, 0.1, 0.0], [0.4, -0.1, 0.0]])  # 0.4 m ahead, 0.1 m aside
    obj_rot = heading * Rotation.from_euler("x", [[0.2], [-0.2]])
    obj = np.c_[root[:, :2] + ahead[:, :2], [0.92, 0.9], obj_rot.as_quat(scalar_first=True)]
    vel = np.c_[heading.apply([[0.3, 0, 0]] * 2), heading.apply([[0, 0, 0.5]] * 2)]
    es = environment_state({"root_pose": root, "object_pose": obj, "object_vel": vel,
                            "hands_closed": np.array([1.0, 0.0])})
    assert es.shape == (2, len(ENVIRONMENT_STATE))
    np.testing.assert_allclose(es[:, :3], [[0.4, 0.1, 0.92], [0.4, -0.1, 0.9]], atol=1e-12)
    want_q = Rotation.from_euler("x", [[0.2], [-0.2]]).as_quat(scalar_first=True)
    np.testing.assert_allclose(es[:, 3:7], want_q * np.sign(want_q[:, :1]), atol=1e-12)
    np.testing.assert_allclose(es[:, 7:10], [[0.3, 0, 0]] * 2, atol=1e-12)
    np.testing.assert_allclose(es[:, 10:13], [[0, 0, 0.5]] * 2, atol=1e-12)
    np.testing.assert_array_equal(es[:, 13], [1.0, 0.0])
