"""``haul bench render``: what the camera streams cost against generating the episode.

One bench episode is generated and written (the same work ``haul generate`` does
for it), its recorded states are rendered by each camera alone, and the episode
is written again with both streams held at each candidate video fps. From those,
measured in one process and moment, the share of generation time the cameras
take at each fps: rendering scales with the fps, and so does encoding, which
codes each render and writes a held frame as a ready-made skip picture; the
image stats cost the same at any fps.

Costs are CPU seconds of this process (all its threads): on a shared machine a
process waits for a core for as long again as it computes, and the wall clock
would charge that wait to whichever step it fell in. Wall seconds are reported
beside them.
"""

from __future__ import annotations

import gc
import tempfile
import time
from pathlib import Path

import numpy as np

#: Video rates tried, highest first; the data rate (50) divided by whole numbers,
#: so held images line up with data frames.
FPS_CHOICES = (50.0, 25.0, 10.0, 5.0, 2.0, 1.0)
#: The most of generation time the camera streams may take.
RENDER_SHARE_BOUND = 0.25


def _cpu(fn) -> tuple[float, float]:
    """(CPU s, wall s) of ``fn()``."""
    # A full collection owed to earlier garbage walks every object of torch,
    # lerobot and datasets (≈ 0.2 CPU-s): collected here, it is not charged to
    # whichever step it would fall in.
    gc.collect()
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - w0


def bench_render(*, width: int = 224, height: int = 224, sample: int = 150) -> dict:
    """Images per CPU-second per camera, the encode cost, and the share of
    generation time the default cameras take at each fps in ``FPS_CHOICES``."""
    from datagen.dataset.video import HeldImages
    from datagen.dataset.writer import write_shard
    from datagen.demos.bench import BENCH_RECIPE
    from datagen.demos.episode import EpisodeRunner, plan_episode
    from datagen.demos.recipe import VIDEO_CAMERAS, parse_recipe
    from datagen.demos.render import (
        Renderer,
        build_render_scene,
        render_held,
        render_indices,
        video_features,
        video_key,
    )
    from objects import build_object

    recipe = parse_recipe(BENCH_RECIPE, name="bench")
    runner = EpisodeRunner(recipe)
    ep, build = plan_episode(recipe, 0, lambda p: build_object("scaffold_frame", params=p))
    runner.run(ep, build)  # warm-up: imports, caches
    out = {}
    sim_cpu, sim_wall = _cpu(lambda: out.setdefault("res", runner.run(ep, build)))
    res = out["res"]
    frames = res.frames
    n = len(frames["timestamp"])
    root, joints = np.asarray(frames["root_pose"]), np.asarray(frames["joint_pos"])
    obj = np.asarray(frames["object_pose"])
    scene = build_render_scene(build)
    # Each camera alone, on states spread over the episode.
    pick = np.linspace(0, n - 1, min(sample, n)).astype(int)
    per_camera, per_camera_wall = {}, {}
    with Renderer(scene, width=width, height=height) as r:
        r.set_state(root[0], joints[0], obj[0])
        for cam in VIDEO_CAMERAS:
            r.render(cam)  # the first image pays the context's set-up

            def run(cam=cam):
                for k in pick:
                    r.set_state(root[k], joints[k], obj[k])
                    r.render(cam)

            cpu, wall = _cpu(run)
            per_camera[cam], per_camera_wall[cam] = len(pick) / cpu, len(pick) / wall
    every, _ = render_held(scene, root_pose=root, joint_pos=joints, object_pose=obj,
                           cameras=VIDEO_CAMERAS, width=width, height=height, fps=50.0)
    extra = video_features(VIDEO_CAMERAS, width=width, height=height)
    per_pair_s = sum(1.0 / per_camera[c] for c in VIDEO_CAMERAS)  # one image of each
    with tempfile.TemporaryDirectory() as tmp:
        def write(name: str, videos: dict | None = None) -> tuple[float, float]:
            return _cpu(lambda: write_shard(Path(tmp) / name, repo_id="haul/bench",
                                            frames=frames, task=ep.task, videos=videos,
                                            extra_features=extra if videos else None))

        write("warm")  # the first shard pays lerobot's import
        write_cpu, write_wall = write("plain")
        generation_cpu = sim_cpu + write_cpu
        table = {}
        for fps in FPS_CHOICES:
            # The streams as render_for_recipe hands them to the writer.
            rendered, index = np.unique(render_indices(n, data_fps=50.0, video_fps=fps),
                                        return_inverse=True)
            held = {video_key(c): HeldImages(every[c].renders[rendered], index)
                    for c in VIDEO_CAMERAS}
            cpu, _ = write(f"v{fps:g}", held)
            render_cpu = len(rendered) * per_pair_s
            encode_cpu = max(cpu - write_cpu, 0.0)
            cost = render_cpu + encode_cpu
            table[f"{fps:g}"] = {"render_cpu_s": render_cpu, "encode_cpu_s": encode_cpu,
                                 "share": cost / (generation_cpu + cost)}
    shares = {k: v["share"] for k, v in table.items()}
    ok = [fps for fps in FPS_CHOICES if shares[f"{fps:g}"] <= RENDER_SHARE_BOUND]
    return {
        "width": width,
        "height": height,
        "cameras": list(VIDEO_CAMERAS),
        "images_per_s_one_core": per_camera,
        "images_per_s_wall": per_camera_wall,
        "episode_sim_s": res.sim_s,
        "episode_frames": n,
        "generation_cpu_s": generation_cpu,
        "generation_wall_s": sim_wall + write_wall,
        "by_fps": table,
        "render_share_by_fps": shares,
        "share_bound": RENDER_SHARE_BOUND,
        "highest_fps_within_bound": ok[0] if ok else None,
        "note": "share = (render at that fps + encode) / (episode + write + render + encode), "
                "CPU seconds of one process; encoding codes each render and writes each held "
                "frame as a skip picture",
    }
