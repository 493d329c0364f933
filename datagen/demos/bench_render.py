"""``haul bench render``: what the camera streams cost against generating the episode.

One bench episode is generated and written (the same work ``haul generate`` does
for it), then its recorded states are rendered by each camera alone, and the
episode is written again with both streams encoded. From those, measured in one
process and moment, the share of generation time the cameras take at each
candidate video fps: rendering scales with the fps, encoding does not (LeRobot
encodes one image per data frame, holding images between renders).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

#: Video rates tried, highest first; the data rate (50) divided by whole numbers,
#: so held images line up with data frames.
FPS_CHOICES = (50.0, 25.0, 10.0, 5.0, 2.0)
#: The most of generation time the camera streams may take.
RENDER_SHARE_BOUND = 0.25


def bench_render(*, width: int = 224, height: int = 224, sample: int = 150) -> dict:
    """Images/s per camera on one core, the encode cost, and the share of generation time
    the default cameras take at each fps in ``FPS_CHOICES``."""
    from datagen.dataset.writer import write_shard
    from datagen.demos.bench import BENCH_RECIPE
    from datagen.demos.episode import EpisodeRunner, plan_episode
    from datagen.demos.recipe import VIDEO_CAMERAS, parse_recipe
    from datagen.demos.render import (
        Renderer,
        build_render_scene,
        render_episode,
        video_features,
        video_key,
    )
    from objects import build_object

    recipe = parse_recipe(BENCH_RECIPE, name="bench")
    runner = EpisodeRunner(recipe)
    ep, build = plan_episode(recipe, 0, lambda p: build_object("scaffold_frame", params=p))
    runner.run(ep, build)  # warm-up: imports, caches
    res = runner.run(ep, build)
    frames = res.frames
    n = len(frames["timestamp"])
    root, joints = np.asarray(frames["root_pose"]), np.asarray(frames["joint_pos"])
    obj = np.asarray(frames["object_pose"])
    scene = build_render_scene(build)
    # Each camera alone, on states spread over the episode.
    pick = np.linspace(0, n - 1, min(sample, n)).astype(int)
    per_camera = {}
    with Renderer(scene, width=width, height=height) as r:
        r.set_state(root[0], joints[0], obj[0])
        for cam in VIDEO_CAMERAS:
            r.render(cam)  # the first image pays the context's set-up
            t0 = time.perf_counter()
            for k in pick:
                r.set_state(root[k], joints[k], obj[k])
                r.render(cam)
            per_camera[cam] = len(pick) / (time.perf_counter() - t0)
    images, _ = render_episode(scene, root_pose=root, joint_pos=joints, object_pose=obj,
                               cameras=VIDEO_CAMERAS, width=width, height=height, fps=10.0)
    videos = {video_key(c): v for c, v in images.items()}
    extra = video_features(VIDEO_CAMERAS, width=width, height=height)
    with tempfile.TemporaryDirectory() as tmp:
        write_shard(Path(tmp) / "s0", repo_id="haul/bench", frames=frames, task=ep.task)
        t0 = time.perf_counter()
        write_shard(Path(tmp) / "s1", repo_id="haul/bench", frames=frames, task=ep.task)
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_shard(Path(tmp) / "s2", repo_id="haul/bench", frames=frames, task=ep.task,
                    videos=videos, extra_features=extra)
        encode_s = time.perf_counter() - t0 - write_s
    generation_s = res.wall_s + write_s
    per_image_s = sum(1.0 / per_camera[c] for c in VIDEO_CAMERAS)  # one image of each
    shares = {}
    for fps in FPS_CHOICES:
        cost = res.sim_s * min(fps, 50.0) * per_image_s + max(encode_s, 0.0)
        shares[f"{fps:g}"] = cost / (generation_s + cost)
    ok = [fps for fps in FPS_CHOICES if shares[f"{fps:g}"] <= RENDER_SHARE_BOUND]
    return {
        "width": width,
        "height": height,
        "cameras": list(VIDEO_CAMERAS),
        "images_per_s_one_core": per_camera,
        "episode_sim_s": res.sim_s,
        "episode_frames": n,
        "generation_wall_s": generation_s,
        "encode_wall_s": encode_s,
        "render_share_by_fps": shares,
        "share_bound": RENDER_SHARE_BOUND,
        "highest_fps_within_bound": ok[0] if ok else None,
        "note": "share = (render at that fps + encode) / (episode + write + render + encode), "
                "one core; encoding writes one image per data frame at any fps",
    }
