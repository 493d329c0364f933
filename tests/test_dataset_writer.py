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


def lerobot_shard(root, frames, task: str, *, videos: dict | None = None,
                  extra: dict | None = None) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from datagen.dataset.video import ENCODER_THREADS
    from datagen.dataset.writer import video_encoder

    ds = LeRobotDataset.create(repo_id="haul/ref", fps=FPS, features=features() | (extra or {}),
                               root=root, robot_type=ROBOT_TYPE, use_videos=bool(videos),
                               rgb_encoder=video_encoder(), encoder_threads=ENCODER_THREADS)
    arrays = frame_arrays(frames)
    for i in range(len(frames["timestamp"])):
        images = {k: v[i] for k, v in (videos or {}).items()}
        ds.add_frame({**{k: v[i] for k, v in arrays.items()}, **images, "task": task})
    ds.save_episode()
    ds.finalize()


def assert_same_dataset(a, b, *, tables: int) -> None:
    """Every table column for column, ``info.json`` and ``stats.json`` equal."""
    files = sorted(p.relative_to(b) for p in b.rglob("*.parquet"))
    assert files == sorted(p.relative_to(a) for p in a.rglob("*.parquet"))
    assert len(files) == tables
    for rel in files:
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        assert ta.schema == tb.schema, rel
        for name in tb.column_names:
            assert ta.column(name).equals(tb.column(name)), (rel, name)
    for rel in ("meta/info.json", "meta/stats.json"):
        assert json.loads((a / rel).read_text()) == json.loads((b / rel).read_text()), rel


def test_shard_equals_lerobots_own_writer_column_for_column(tmp_path):
    frames = random_frames(137)
    task = "carry the frame: walk 2 m forward"
    write_shard(tmp_path / "haul", repo_id="haul/ref", frames=frames, task=task)
    lerobot_shard(tmp_path / "lerobot", frames, task)
    assert_same_dataset(tmp_path / "haul", tmp_path / "lerobot", tables=3)  # data, episodes, tasks


def moving_images(n: int, shift: int) -> np.ndarray:
    """(n, 32, 48, 3) uint8 gradients that move a frame, on a blue that
    steps by 40 a frame: each frame is told apart from its neighbours after
    lossy coding."""
    yy, xx = np.mgrid[0:32, 0:48]
    return np.stack([np.stack([(xx * 5 + i * shift) % 256, (yy * 7 + 2 * i) % 256,
                               np.full_like(xx, 20 + (40 * i + 20 * shift) % 200)], axis=-1)
                     for i in range(n)]).astype(np.uint8)


def test_video_shard_equals_lerobots_writer_and_decodes_with_delta_timestamps(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from datagen.demos.render import video_features, video_key

    n = 30
    frames = random_frames(n, seed=5)
    held = np.repeat(np.arange(0, n, 3), 3)  # follow: renders held for three frames
    videos = {video_key("follow"): moving_images(n, 3)[held], video_key("head"): moving_images(n, 6)}
    extra = video_features(["follow", "head"], width=48, height=32)
    write_shard(tmp_path / "haul", repo_id="haul/ref", frames=frames, task="carry",
                videos=videos, extra_features=extra)
    lerobot_shard(tmp_path / "lerobot", frames, "carry", videos=videos, extra=extra)
    a, b = tmp_path / "haul", tmp_path / "lerobot"
    assert_same_dataset(a, b, tables=3)
    info = json.loads((a / "meta" / "info.json").read_text())
    assert info["features"][video_key("head")]["info"]["video.codec"] == "h264"
    rel = f"videos/{video_key('head')}/chunk-000/file-000.mp4"
    assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    # The held stream is encoded with a keyframe per render instead of lerobot's
    # fixed GOP of 2 (datagen.dataset.video.encode_video), so its bytes differ.
    import av

    with av.open(str(a / f"videos/{video_key('follow')}/chunk-000/file-000.mp4")) as f:
        keys = [i for i, fr in enumerate(f.decode(video=0)) if fr.key_frame]
    assert keys == list(range(0, n, 3))

    ds = LeRobotDataset("haul/ref", root=a, video_backend="pyav",
                        delta_timestamps={video_key("head"): [-0.04, -0.02, 0.0]})
    item = ds[10]
    clip = item[video_key("head")]
    assert tuple(clip.shape) == (3, 3, 32, 48)  # three frames, channels first
    got = (clip.numpy().transpose(0, 2, 3, 1) * 255.0)
    want = videos[video_key("head")][[8, 9, 10]].astype(float)
    err = np.abs(got - want).mean(axis=(1, 2, 3))
    wrong = np.abs(got - videos[video_key("head")][[9, 10, 11]]).mean(axis=(1, 2, 3))
    assert (err < 10.0).all() and (err < wrong / 2).all(), (err, wrong)
    follow = item[video_key("follow")].numpy().transpose(1, 2, 0) * 255.0
    assert np.abs(follow - moving_images(n, 3)[9]).mean() < 10.0  # frame 10 holds frame 9


def test_shard_refuses_videos_its_features_do_not_name(tmp_path):
    from datagen.demos.render import video_features, video_key

    frames = random_frames(4)
    extra = video_features(["follow", "head"], width=48, height=32)
    with pytest.raises(ValueError, match="pass one image stream per video feature"):
        write_shard(tmp_path / "s", repo_id="haul/s", frames=frames, task="carry",
                    videos={video_key("head"): moving_images(4, 3)}, extra_features=extra)
    assert not (tmp_path / "s").exists() and not (tmp_path / "s.tmp").exists()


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


def test_arrow_table_is_the_table_datasets_builds():
    """The frame table built from numpy columns is ``datasets``' own, schema and
    metadata included, for the plain and the heavy-demo features; a column of
    another kind hands the build back to ``datasets``."""
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    import datasets
    from datagen.dataset.writer import arrow_table

    rng = np.random.default_rng(0)
    for heavy in (False, True):
        hf = get_hf_features_from_features(
            {k: v for k, v in features(heavy=heavy).items() if v["dtype"] != "video"})
        columns = {k: (rng.normal(size=(50, f.length)) if hasattr(f, "length")
                       else np.arange(50).astype(f.dtype)) for k, f in hf.items()}
        ours = arrow_table(columns, hf)
        theirs = datasets.Dataset.from_dict(columns, features=hf,
                                            split="train").with_format("arrow")[:]
        assert ours.schema.equals(theirs.schema, check_metadata=True)
        assert ours.equals(theirs)
    text = datasets.Features({"note": datasets.Value("string")})
    assert arrow_table({"note": np.array(["a", "b"])}, text) is None
