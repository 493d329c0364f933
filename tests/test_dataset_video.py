"""Rendered camera streams: recipe table, offscreen rendering, LeRobot video features."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from datagen.dataset.reader import open_dataset
from datagen.dataset.validate import validate
from datagen.demos.recipe import RecipeError, VideoSpec, parse_recipe
from datagen.demos.render import (
    build_render_scene,
    decimate,
    render_episode,
    render_for_recipe,
    render_indices,
)

os.environ.setdefault("MUJOCO_GL", "egl")
N = 40  # frames per episode in the video dataset


def test_video_table_parses_and_validates(short_recipe_text):
    r = parse_recipe(short_recipe_text + "\n[video]\ncameras = ['head']\nwidth = 160\n"
                     "height = 120\nfps = 25\n", name="v")
    assert r.video == VideoSpec(cameras=("head",), width=160, height=120, fps=25.0)
    assert parse_recipe(short_recipe_text, name="v").video is None
    for bad, match in (("cameras = ['top']", "unknown camera 'top'.*follow, head"),
                       ("fps = 60", "video.fps"), ("width = 161", "even"),
                       ("zoom = 2", "unknown recipe key video.zoom")):
        with pytest.raises(RecipeError, match=match):
            parse_recipe(short_recipe_text + f"\n[video]\n{bad}\n", name="v")


def test_decimate_keeps_shape():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    v, f = decimate(m.vertices, m.faces, cell=0.02)
    assert 50 < len(f) < len(m.faces) / 10
    assert f.max() < len(v)
    r = np.linalg.norm(v, axis=1)
    assert r.max() <= 0.1 + 1e-9 and r.min() > 0.08


def test_held_frames():
    idx = render_indices(12, data_fps=50, video_fps=10)
    np.testing.assert_array_equal(idx, [0] * 5 + [5] * 5 + [10] * 2)
    np.testing.assert_array_equal(render_indices(4, data_fps=50, video_fps=50), range(4))


@pytest.fixture(scope="module")
def video_dataset(short_dataset, tmp_path_factory) -> Path:
    """Two short episodes of the fixture, re-rendered with both cameras, aggregated."""
    from datagen.dataset.writer import FEATURES, aggregate, swap_in, write_shard
    from objects.build import load_build

    ds = open_dataset(short_dataset)
    build = load_build(next((short_dataset / "meta" / "objects").iterdir()))
    spec = VideoSpec(width=96, height=64, fps=10.0)
    tmp = tmp_path_factory.mktemp("video")
    shards = []
    names = list(FEATURES)
    for i in range(2):
        a = ds.episode_frames(i, names + ["timestamp"])
        frames = {key: a[name][:N] for name, (key, _, _) in FEATURES.items()}
        frames["timestamp"] = a["timestamp"][:N]
        videos, extra, stats = render_for_recipe(spec, frames, build)
        assert stats["images_rendered"] == 2 * 8  # 40 frames at 10 of 50 fps, two cameras
        shard = tmp / f"ep_{i:06d}"
        write_shard(shard, repo_id="haul/video", frames=frames, task="carry", videos=videos,
                    extra_features=extra)
        shards.append(shard)
    out = tmp / "video_ds"
    swap_in(aggregate(shards, out, repo_id="haul/video"), out)
    return out


def test_video_dataset_loads_and_decodes(video_dataset):
    from datagen.dataset.writer import quiet_lerobot

    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("haul/video", root=video_dataset, video_backend="pyav")
    assert ds.num_episodes == 2 and ds.meta.video_keys == ["observation.images.follow",
                                                            "observation.images.head"]
    item = ds[N + 7]  # episode 1, frame 7
    img = item["observation.images.follow"]
    assert tuple(img.shape) == (3, 64, 96)
    assert float(img.std()) > 0.02  # a picture, not a blank frame
    # Held frames: frames 5..9 of an episode show the render at frame 5.
    a, b = ds[N + 5]["observation.images.head"], ds[N + 9]["observation.images.head"]
    assert float((a - b).abs().mean()) < 0.02
    # A clip of the stream, as a policy's loader asks for it.
    clips = LeRobotDataset("haul/video", root=video_dataset, video_backend="pyav",
                           delta_timestamps={"observation.images.head": [-0.1, 0.0]})
    clip = clips[N + 7]["observation.images.head"]
    assert tuple(clip.shape) == (2, 3, 64, 96)
    assert float((clip[1] - a).abs().mean()) < 0.02  # frame 7 holds the render at 5
    assert float((clip[0] - ds[N + 2]["observation.images.head"]).abs().mean()) < 0.02
    rep = validate(video_dataset)
    assert rep["ok"], rep


def test_validate_reports_deleted_video(video_dataset, tmp_path):
    ds = tmp_path / "v"
    shutil.copytree(video_dataset, ds)
    vid = sorted((ds / "videos" / "observation.images.head").rglob("*.mp4"))[0]
    vid.unlink()
    rep = validate(ds)
    assert not rep["ok"]
    checks = {c["name"]: c for c in rep["checks"]}
    assert checks["videos"]["status"] == "fail"
    f = checks["videos"]["failures"][0]
    assert f["file"] == str(vid.relative_to(ds)) and "missing" in f["message"]
    assert checks["files"]["status"] == "fail"


def test_render_scene_is_decimated_and_renders_every_frame(short_dataset):
    """The render scene keeps a tenth of the full meshes' faces at most (their
    speed is ``haul bench render``'s, not a test's) and still draws each
    frame: the robot in the follow camera's view is not the empty floor."""
    from objects.build import load_build

    ds = open_dataset(short_dataset)
    a = ds.episode_frames(0, ["observation.root_pose", "observation.state",
                              "observation.object_pose"])
    scene = build_render_scene(load_build(next((short_dataset / "meta" / "objects")
                                               .iterdir())))
    assert scene.faces_after < scene.faces_before / 10
    images, stats = render_episode(scene, root_pose=a["observation.root_pose"][:10],
                                   joint_pos=a["observation.state"][:10],
                                   object_pose=a["observation.object_pose"][:10],
                                   cameras=("follow",), width=64, height=64, fps=50)
    follow = np.asarray(images["follow"])
    assert follow.shape[0] == 10 and follow.shape[1:] == (64, 64, 3)
    assert stats["images_per_s"] > 0
    # The centre of a follow view is the robot, unlike its floor-only corners.
    centre = follow[:, 24:40, 24:40].astype(float)
    corner = follow[:, :8, :8].astype(float)
    assert np.abs(centre.mean(axis=(1, 2)) - corner.mean(axis=(1, 2))).max() > 5


@pytest.mark.slow
def test_generate_hook_writes_videos(short_recipe_text, tmp_path):
    """run_attempt renders the recorded episode when the recipe has a [video] table."""
    from datagen.demos.generate import run_attempt

    text = short_recipe_text + "\n[video]\ncameras = ['follow', 'head']\nwidth = 64\n" \
        "height = 64\nfps = 5\n"
    info = run_attempt(text, "vid", 0, str(tmp_path))
    assert info["accepted"], info["reasons"]
    shard = tmp_path / "ep_000000"
    rep = validate(shard)
    assert rep["ok"], rep
    ds = open_dataset(shard)
    assert ds.video_keys == ["observation.images.follow", "observation.images.head"]
    assert info["render"]["images_rendered"] == 2 * int(np.ceil(info["frames"] / 10))


def test_offscreen_gl_is_chosen_after_mujoco_was_imported():
    """A process that imported mujoco with MUJOCO_GL unset still renders offscreen."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = ("import os, mujoco\nfrom datagen.demos.gl import check_gl\ncheck_gl()\n"
            "print(os.environ['MUJOCO_GL'])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120, cwd=Path(__file__).resolve().parent.parent)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() in ("egl", "osmesa")


def _smooth_renders(n: int, size: int = 32) -> np.ndarray:
    """(n, size, size, 3) uint8: smooth gradients, one blue level each."""
    ramp = np.linspace(0, 1, size)
    return np.stack([np.stack(np.broadcast_arrays(
        40 + 150 * ramp[:, None], 40 + 150 * ramp[None, :], np.full((size, size), 40.0 * r + 30)),
        axis=-1) for r in range(n)]).astype(np.uint8)


def _decode(path: Path) -> tuple[np.ndarray, list[int], list[float]]:
    """(images, keyframe indices, frame times in s) of a video file."""
    import av

    with av.open(str(path)) as f:
        frames = list(f.decode(video=0))
    return (np.stack([fr.to_ndarray(format="rgb24") for fr in frames]),
            [i for i, fr in enumerate(frames) if fr.key_frame], [float(fr.time) for fr in frames])


def test_held_renders_get_a_keyframe_each_and_decode_back(tmp_path):
    from datagen.dataset.video import encode_video, longest_hold
    from datagen.dataset.writer import video_encoder

    renders = _smooth_renders(4)
    images = np.repeat(renders, 5, axis=0)  # a 10-fps render held over 50-fps frames
    assert longest_hold(images) == 5 and longest_hold(renders) == 1
    path = tmp_path / "held.mp4"
    encode_video(images, path, fps=50, encoder=video_encoder())
    decoded, keys, times = _decode(path)
    assert len(decoded) == len(images) and keys == [0, 5, 10, 15]
    np.testing.assert_allclose(times, np.arange(len(images)) / 50)
    decoded = decoded.astype(int)
    # The held frames decode as exactly their own render's keyframe, not a neighbour.
    for r in range(4):
        block = decoded[5 * r:5 * r + 5]
        assert (block == block[0]).all()
        err = [np.abs(block[0] - x.astype(int)).mean() for x in renders]
        assert err[r] < 4.0 and int(np.argmin(err)) == r


@pytest.mark.parametrize("extra", [{}, {"x264-params": "keyint=3"}],
                         ids=["ultrafast", "frame-num-wraps"])
def test_skipped_held_frames_decode_as_their_render(tmp_path, extra):
    """Skip pictures after x264's renders decode as exact copies, also where a
    hold outlasts frame_num's range (16 with a short keyframe interval)."""
    from lerobot.configs.video import RGBEncoderConfig

    from datagen.dataset.h264 import parse_parameter_sets
    from datagen.dataset.video import HeldImages, encode_video

    enc = RGBEncoderConfig(vcodec="h264", g=2, crf=23, preset="ultrafast", extra_options=extra)
    held = HeldImages(_smooth_renders(3, 48), np.repeat([0, 1, 2], [40, 3, 1]))
    path = tmp_path / "held.mp4"
    encode_video(held, path, fps=50, encoder=enc)
    decoded, keys, times = _decode(path)
    assert len(decoded) == 44 and keys == [0, 40, 43]
    np.testing.assert_allclose(times, np.arange(44) / 50)
    fresh = np.flatnonzero(held.fresh)
    assert (decoded == decoded[fresh[np.searchsorted(fresh, np.arange(44), "right") - 1]]).all()
    assert np.abs(decoded[fresh].astype(int) - held.renders).mean() < 4.0
    import av

    with av.open(str(path)) as f:
        params = parse_parameter_sets(f.streams.video[0].codec_context.extradata)
    assert params.macroblocks == 9 and 2**params.log2_max_frame_num < 40


@pytest.mark.parametrize("preset, extra, why", [
    ("ultrafast", {"x264-params": "cabac=1"}, "CABAC"),
    ("medium", {}, "picture order count type 0"),  # B-frames
])
def test_held_frames_of_an_encoder_without_skips_are_encoded(tmp_path, preset, extra, why):
    """A CABAC stream or one with B-frames (x264's default preset) cannot take
    these skip pictures: its held frames go through the encoder, and decode
    just the same."""
    from lerobot.configs.video import RGBEncoderConfig

    from datagen.dataset.h264 import Unsupported
    from datagen.dataset.video import HeldImages, _encode_skipping, encode_video

    enc = RGBEncoderConfig(vcodec="h264", g=2, crf=23, preset=preset, extra_options=extra)
    held = HeldImages(_smooth_renders(2), np.repeat([0, 1], 6))
    options = enc.get_codec_options(1, as_strings=True)
    with pytest.raises(Unsupported, match=why):
        _encode_skipping(held, tmp_path / "a.mp4", fps=50, encoder=enc, options=options)
    encode_video(held, tmp_path / "b.mp4", fps=50, encoder=enc)
    decoded, keys, _ = _decode(tmp_path / "b.mp4")
    assert len(decoded) == 12 and keys == [0, 6]
    assert np.abs(decoded[7:].astype(int) - decoded[6]).mean() < 1.0


def test_held_images_stand_for_the_full_stream():
    from datagen.dataset.video import HeldImages

    renders = _smooth_renders(3, 8)
    images = renders[[0, 0, 1, 1, 1, 2]]
    held = HeldImages.of(images)
    assert len(held) == 6 and held.shape == images.shape and len(held.renders) == 3
    np.testing.assert_array_equal(held.fresh, [1, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(held.frames(), images)
    assert held.longest_hold() == 3 and HeldImages.of(held) is held
    with pytest.raises(ValueError, match="outside the 3 renders"):
        HeldImages(renders, np.array([0, 3]))
    with pytest.raises(ValueError, match="uint8"):
        HeldImages.of(images.astype(float))


def test_counted_image_stats_match_lerobots(tmp_path):
    """Stats of 224-px renders, counted by value, against lerobot's histograms of
    the same sampled pixels."""
    from lerobot.datasets.compute_stats import get_feature_stats, sample_indices

    from datagen.dataset.video import HeldImages, image_stats

    rng = np.random.default_rng(3)
    renders = rng.integers(0, 256, size=(6, 224, 224, 3), dtype=np.uint8)
    renders[..., 2] //= 3  # channels of their own ranges
    held = HeldImages(renders, np.repeat(np.arange(6), [1, 50, 20, 30, 5, 94]))
    got = image_stats(held)
    picked = renders[held.index[sample_indices(len(held))]][:, ::4, ::4].transpose(0, 3, 1, 2)
    want = get_feature_stats(picked, axis=(0, 2, 3), keepdims=True)
    assert got.keys() == want.keys()
    np.testing.assert_array_equal(got["count"], want["count"])
    for k in ("min", "max"):
        np.testing.assert_allclose(got[k], np.squeeze(want[k], 0) / 255.0, rtol=1e-6, err_msg=k)
    # lerobot sums in float32 (off by ~1e-4 here); the counts are exact.
    exact = picked.transpose(1, 0, 2, 3).reshape(3, -1).astype(np.float64) / 255.0
    np.testing.assert_allclose(got["mean"].ravel(), exact.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(got["std"].ravel(), exact.std(axis=1), rtol=1e-9)
    np.testing.assert_allclose(got["mean"], np.squeeze(want["mean"], 0) / 255.0, atol=1e-3)
    for k in (k for k in want if k.startswith("q")):
        np.testing.assert_allclose(got[k], np.squeeze(want[k], 0) / 255.0, atol=1.01 / 255,
                                   err_msg=k)
        assert got[k].shape == (3, 1, 1)
