"""``haul bench train``: training throughput against bare physics, in one run.

- bare: ``mj_step`` alone on N worlds of the tracking scene, on the same
  number of threads (each thread steps its own worlds), counted as env-steps
  (4 physics steps each);
- rollout: the environment's step (physics + observations + rewards +
  terminations + resets) driven by the policy's inference, as rsl-rl collects;
- training: whole PPO iterations (rollout + update), as ``haul train base`` runs;
- the same three for Stage 3 (``bench_carry``: the residual carrying env on the
  locomotion prior, as ``haul train residual`` runs it).

Ratios are the figures to compare across machines; absolute rates are noisy.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mujoco
import numpy as np
import torch

from datagen.sim.rig import DECIMATION, RigBuilder


def bare_env_steps_per_s(model: mujoco.MjModel, num_envs: int, threads: int, *,
                         seconds: float = 3.0) -> float:
    rig_like = [mujoco.MjData(model) for _ in range(num_envs)]
    for d in rig_like:
        mujoco.mj_resetData(model, d)
        d.qpos[2] = 0.76
        mujoco.mj_forward(model, d)
    chunks = np.array_split(np.arange(num_envs), threads)

    def run(ids) -> None:
        for e in ids:
            for _ in range(DECIMATION):
                mujoco.mj_step(model, rig_like[e])

    steps = 0
    with ThreadPoolExecutor(threads) as pool:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            list(pool.map(run, chunks))
            steps += num_envs
        dt = time.perf_counter() - t0
    return steps / dt


def rollout_and_train_rates(env, runner, *, envs: int, seconds: float,
                            iterations: int) -> tuple[float, float]:
    """Env-steps/s of the policy's rollouts (``seconds`` of them) and of whole PPO
    iterations (``iterations`` of them) on ``env``."""
    policy = runner.alg.get_policy()
    obs = env.get_observations()
    n = 0
    t0 = time.perf_counter()
    with torch.inference_mode():
        while time.perf_counter() - t0 < seconds:
            obs, _, _, _ = env.step(policy(obs))
            n += envs
    rollout = n / (time.perf_counter() - t0)
    # rsl-rl's learn() opens a TensorBoard writer and snapshots git state on
    # every call; one warm-up call keeps that out of the timed iterations.
    runner.learn(1)
    t0 = time.perf_counter()
    runner.learn(iterations)
    steps = iterations * runner.cfg["num_steps_per_env"] * envs
    train = steps / (time.perf_counter() - t0)
    return rollout, train


def close_log(runner) -> None:
    """Close the runner's TensorBoard writer: it flushes from its own thread, and
    the caller removes the log folder under it."""
    writer = getattr(getattr(runner, "logger", None), "writer", None)
    if writer is not None and hasattr(writer, "close"):
        writer.close()


def bench_train(*, dataset: Path | None = None, envs: int = 64, threads: int = 2,
                iterations: int = 8, seconds: float = 3.0) -> dict:
    from learning.motion import load_motions, standing_motion
    from learning.ppo import make_runner, update_with_threads
    from learning.track_env import TrackEnv, track_config, tracker_rig_config
    from learning.train_base import base_ppo_config

    torch_threads = torch.get_num_threads()
    # As in haul train base: torch's own thread pool fights the simulation threads.
    torch.set_num_threads(1)
    motions = load_motions(dataset) if dataset else [standing_motion()]
    env = TrackEnv(motions, track_config(num_envs=envs, threads=threads))
    model = RigBuilder(tracker_rig_config()).compile().model
    bare = bare_env_steps_per_s(model, envs, threads, seconds=seconds)
    ppo = base_ppo_config(warm=False)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(None):
        runner = make_runner(env, ppo, Path(tmp), zero_last_layer=False)
        update_with_threads(runner, threads)
        rollout, train = rollout_and_train_rates(env, runner, envs=envs, seconds=seconds,
                                                 iterations=iterations)
        close_log(runner)
    env.close()
    torch.set_num_threads(torch_threads)
    return {
        "envs": envs, "threads": threads, "backend": "cpu",
        "bare_mj_step_env_steps_per_s": bare,
        "rollout_env_steps_per_s": rollout, "train_env_steps_per_s": train,
        "rollout_vs_bare": rollout / bare, "train_vs_bare": train / bare,
        "track_train_vs_bare": train / bare,
        "target_train_vs_bare": 0.5,
    }


def bench_carry(*, dataset: Path | None = None, envs: int = 32, threads: int = 2,
                iterations: int = 4, seconds: float = 3.0, profile: bool = False) -> dict:
    """Stage 3 (the residual carrying env on the locomotion prior) against bare
    ``mj_step`` on the carry scene: rollout and whole PPO iterations, as
    ``haul train residual`` runs them. Without ``dataset`` a short two-episode
    reference set is generated first (not timed). With ``profile``, ``iterations``
    more iterations are timed part by part (``learning.carry_profile``) and
    their shares reported as ``carry_profile_shares``."""
    from learning.carry_env import CarryEnv, env_config
    from learning.carry_profile import profile_iterations
    from learning.motion import load_motions
    from learning.ppo import PPOConfig, make_runner, update_with_threads
    from learning.train import dataset_build

    torch_threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        if dataset is None:
            from datagen.demos.bench import BENCH_RECIPE
            from datagen.demos.generate import generate
            from datagen.demos.recipe import parse_recipe

            dataset = Path(tmp) / "refs"
            generate(parse_recipe(BENCH_RECIPE, name="bench_carry"), out=dataset, workers=1,
                     progress=False)
        motions = load_motions(dataset)
        env = CarryEnv(motions, dataset_build(dataset), env_config(num_envs=envs,
                                                                  threads=threads))
        bare = bare_env_steps_per_s(env.scene.rig.model, envs, threads, seconds=seconds)
        torch.set_num_threads(1)
        ppo = PPOConfig()
        with contextlib.redirect_stdout(None):
            runner = make_runner(env, ppo, Path(tmp) / "run", zero_last_layer=True)
            update_with_threads(runner, threads)
            rollout, train = rollout_and_train_rates(env, runner, envs=envs, seconds=seconds,
                                                     iterations=iterations)
            shares = profile_iterations(env, runner, iterations) if profile else None
            close_log(runner)
        env.close()
    torch.set_num_threads(torch_threads)
    doc = {"carry_envs": envs, "carry_bare_mj_step_env_steps_per_s": bare,
           "carry_rollout_env_steps_per_s": rollout, "carry_train_env_steps_per_s": train,
           "carry_rollout_vs_bare": rollout / bare, "carry_train_vs_bare": train / bare}
    if shares is not None:
        doc["carry_profile_shares"] = shares
    return doc
