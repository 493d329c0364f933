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


#: Rounds of (bare physics, one episode loop) behind ``loop_cost_vs_bare``.
LOOP_ROUNDS = 5


def _bare_rate(model: mujoco.MjModel, qpos, ctrl, steps: int) -> float:
    """mj_step calls per second of ``model`` from ``qpos`` held at ``ctrl``, in this
    process."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    d.ctrl[:] = ctrl
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    return steps / (time.perf_counter() - t0)


def parallel_ceiling(model: mujoco.MjModel, qpos, ctrl, *, workers: int, one: float,
                     steps: int = 4000) -> float:
    """What ``workers`` processes stepping bare physics at once deliver against
    ``one``, the rate of one alone (``_bare_rate``): the most ``haul generate`` can
    gain from as many workers here. Under ``workers`` when cores share a physical
    core or its memory bandwidth."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        pool.starmap(_bare_rate, [(model, qpos, ctrl, 200)] * workers)  # imports, warm-up
        rates = pool.starmap(_bare_rate, [(model, qpos, ctrl, steps)] * workers)
    return sum(rates) / one


def bench_datagen(*, workers: int = 2, episodes: int = 4, profile: bool = False) -> dict:
    """Stage-1 figures: one bench episode's loop against bare physics (and
    against its own physics steps), the writer, and ``haul generate`` of
    ``episodes`` default-recipe episodes on one worker and on ``workers``."""
    from datagen.dataset.writer import write_shard
    from datagen.demos.episode import EpisodeRunner, plan_episode
    from datagen.demos.generate import generate
    from datagen.demos.recipe import load_recipe, parse_recipe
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
    # Rounds of bare physics, each followed by the episode loop: a machine
    # whose speed comes and goes (this one's bare rate has ranged over 1.5x
    # from one half-second to the next) weighs on both sides of each round's
    # ratio alike, and the median round is the figure.
    rounds = []
    for _ in range(LOOP_ROUNDS):
        bare_r = _bare_rate(scene.rig.model, d.qpos, d.ctrl, 4000)
        res = runner.run(ep, build)
        rounds.append((bare_r, res.physics_steps / res.wall_s, res))
    rounds.sort(key=lambda r: r[0] / r[1])
    bare, loop, res = rounds[LOOP_ROUNDS // 2]
    costs = [b / lp for b, lp, _ in rounds]
    ceiling = parallel_ceiling(scene.rig.model, d.qpos.copy(), d.ctrl.copy(), workers=workers,
                               one=bare)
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
        # Episodes of the default recipe's length (60-90 s paths).
        default = dataclasses.replace(load_recipe(None), episodes=episodes, seed=11)
        runs = {w: generate(default, out=Path(tmp) / f"w{w}", workers=w, progress=False)
                for w in (1, workers)}
    steady = {w: s.wall_s - (s.startup_s or 0.0) for w, s in runs.items()}
    cpu = {w: [e["cpu_s"] for e in s.episodes] for w, s in runs.items()}
    doc = {
        "bare_mj_step_per_s": bare,
        "loop_physics_steps_per_s": loop,
        "loop_cost_vs_bare": bare / loop,
        "loop_cost_vs_bare_rounds": costs,
        "episode_physics_steps_per_s": res.physics_steps / res.physics_wall_s,
        "loop_cost_vs_own_physics": res.wall_s / res.physics_wall_s,
        "frames_per_s_one_core": frames / res.wall_s,
        "real_time_factor_one_worker": res.sim_s / res.wall_s,
        "writer_frames_per_s": frames / write_s,
        "episode_frames": frames,
        "generate_episodes": episodes,
        "generate_sim_s": runs[1].sim_s,
        "generate_wall_s_1_worker": runs[1].wall_s,
        f"generate_wall_s_{workers}_workers": runs[workers].wall_s,
        "startup_s_1_worker": runs[1].startup_s,
        f"startup_s_{workers}_workers": runs[workers].startup_s,
        f"speedup_{workers}_workers": steady[1] / steady[workers],
        f"bare_physics_speedup_{workers}_processes": ceiling,
        f"speedup_{workers}_workers_with_startup": runs[1].wall_s / runs[workers].wall_s,
        # Equal CPU seconds an episode on 1 and N workers: no parallel overhead in
        # the code; a core share per worker under 1 is what the machine gave.
        "cpu_s_per_episode_1_worker": sum(cpu[1]) / len(cpu[1]),
        f"cpu_s_per_episode_{workers}_workers": sum(cpu[workers]) / len(cpu[workers]),
        "core_share_per_worker_1_worker": sum(cpu[1]) / steady[1],
        f"core_share_per_worker_{workers}_workers": sum(cpu[workers])
        / (steady[workers] * workers),
        "generate_real_time_factor_1_worker": runs[1].sim_s / runs[1].wall_s,
        f"generate_real_time_factor_{workers}_workers": runs[workers].sim_s
        / runs[workers].wall_s,
        "note": "bare: mj_step of the bench scene standing; own physics: the loop's own "
                "mj_step calls (walking, welded); loop_cost_vs_bare is the median of "
                f"{LOOP_ROUNDS} rounds of bare physics then the loop (every round's in "
                "loop_cost_vs_bare_rounds). generate: default-recipe episodes; "
                "speedup excludes each run's start-up (until its first worker began its "
                "first attempt: process start, imports, runner, object build), reported "
                "as startup_s; walls include checkpoints, not the final aggregation. "
                "bare_physics_speedup: bare physics in that many processes at once "
                "against one, the machine's own ceiling for the workers' speedup",
    }
    if breakdown is not None:
        doc["profile_episode_shares"] = breakdown
    return doc
