"""``haul bench datagen``: Stage-1 throughput as ratios against bare physics, one run.

Every figure is measured in the same process and moment as its baseline, so
the ratios survive a noisy machine even when the absolute rates do not.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import mujoco

BENCH_RECIPE = """
episodes = 2
seed = 3
[object]
kind = "scaffold_frame"
[carry]
hands = [0.40, 0.0, 0.92]
height_range = [0.0, 0.0]
forward_range = [0.0, 0.0]
[task]
mode = "start-grasped"
settle = 0.5
end_stand = 0.5
[path]
mode = "segments"
segments = [{type = "walk", distance = 3.0, speed = 0.4}, {type = "turn", angle_deg = 60},
            {type = "walk", distance = 2.0, speed = 0.4}]
[randomize]
speed_scale = [1.0, 1.0]
"""


def bench_datagen(*, workers: int = 2, episodes: int = 6, profile: bool = False) -> dict:
    from datagen.dataset.writer import write_shard
    from datagen.demos.episode import EpisodeRunner, plan_episode
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe
    from datagen.sim.scene import build_scene
    from objects import build_object

    recipe = parse_recipe(BENCH_RECIPE, name="bench")
    runner = EpisodeRunner(recipe)
    ep, build = plan_episode(recipe, 0, lambda p: build_object("scaffold_frame", params=p))
    runner.run(ep, build)  # warm-up: imports, caches
    # Bare physics of the same scene (robot, object, welds), standing.
    scene = build_scene(build, config=runner.rig_config, object_pos=(0.4, 0, 0.9),
                        object_quat=(1, 0, 0, 0))
    d = mujoco.MjData(scene.rig.model)
    scene.rig.reset(d)
    n = 4000
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(scene.rig.model, d)
    bare = n / (time.perf_counter() - t0)
    res = runner.run(ep, build)
    loop = res.physics_steps / res.wall_s
    breakdown = None
    if profile:
        from datagen.demos.profile import profile_call

        breakdown = profile_call(lambda: runner.run(ep, build))
    frames = len(res.frames["timestamp"])
    with tempfile.TemporaryDirectory() as tmp:
        # The first shard pays lerobot's import; time the second.
        write_shard(Path(tmp) / "s0", repo_id="haul/bench", frames=res.frames, task=ep.task)
        t0 = time.perf_counter()
        write_shard(Path(tmp) / "s", repo_id="haul/bench", frames=res.frames, task=ep.task)
        write_s = time.perf_counter() - t0
        recipe = dataclasses.replace(recipe, episodes=episodes)
        walls = {}
        for w in (1, workers):
            t0 = time.perf_counter()
            generate(recipe, out=Path(tmp) / f"w{w}", workers=w, progress=False)
            walls[w] = time.perf_counter() - t0
    doc = {
        "bare_mj_step_per_s": bare,
        "loop_physics_steps_per_s": loop,
        "loop_cost_vs_bare": bare / loop,
        "frames_per_s_one_core": frames / res.wall_s,
        "real_time_factor_one_worker": res.sim_s / res.wall_s,
        "writer_frames_per_s": frames / write_s,
        "episode_frames": frames,
        f"generate_wall_s_{1}_worker": walls[1],
        f"generate_wall_s_{workers}_workers": walls[workers],
        f"speedup_{workers}_workers": walls[1] / walls[workers],
        "generate_episodes": episodes,
        "note": "generate walls include each run's worker start-up (imports, ~10 s a "
                "process) and the final aggregation",
    }
    if breakdown is not None:
        doc["profile_episode_shares"] = breakdown
    return doc
