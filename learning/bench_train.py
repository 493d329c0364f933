"""``haul bench train``: training throughput against bare physics, in one run.

- bare: ``mj_step`` alone on copies of the env's own N worlds, taken at the
  start of each chunk, on the same number of threads (each thread steps its
  own worlds), counted as env-steps (4 physics steps each), in chunks
  interleaved with the loop's own (so a passing load weighs on both sides of
  each ratio, and bare physics steps the states the env steps: a robot left
  to fall and lie still costs less per step the longer it lies);
- rollout: the environment's step (physics + observations + rewards +
  terminations + resets) driven by the policy's inference, as rsl-rl collects;
- training: whole PPO iterations (rollout + update), as ``haul train base`` runs;
- the same three for Stage 3 (``bench_carry``: the residual carrying env on the
  locomotion prior, as ``haul train residual`` runs it).

``backend`` picks the simulation (``learning.backends``): with "cuda" the envs
step MuJoCo Warp worlds, PPO runs on the GPU and "bare" is Warp's own batched
step of the same worlds (no observations, rewards or policy), so the ratios
still say what the training loop costs on top of its physics; "warp-cpu" runs
the same code on Warp's CPU device (slow: a check that it runs, not a speed).

Ratios are the figures to compare across machines; absolute rates are noisy.
"""

from __future__ import annotations

import contextlib
import copy
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mujoco
import numpy as np
import torch

from datagen.sim.rig import DECIMATION
from learning.backends import check_device
from learning.sim_backend import BACKENDS, BackendError, NativeBackend


class BareWorlds:
    """Bare physics of ``num_envs`` worlds of ``model`` on ``backend``, stepped in
    timed chunks (each env-step DECIMATION physics steps), so the
    bench can interleave them with the training loop's own chunks: a machine's
    load then weighs on both sides of a ratio alike."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, threads: int, backend: str, *,
                 like: object | None = None) -> None:
        """``like``: a native backend (or a list of them, one per object of a
        multi-object env) whose worlds each chunk starts from (copies of their
        current states, each with its own scene's model), so bare physics runs
        the very workload the env does (walking, welded, in contact) rather than
        a robot that has come to rest, whose steps cost less the longer the
        bench runs."""
        self.num_envs = num_envs
        likes = like if isinstance(like, list) else [like]
        self._like = likes if all(isinstance(b, NativeBackend) for b in likes) else None
        self.steps = 0
        self.wall_s = 0.0
        self._warp = backend != "cpu"
        if self._warp:
            from learning.warp_backend import WarpBackend

            self._sim = WarpBackend(model, num_envs, bodies=np.array([1]),
                                    contact_bodies=np.zeros(0, int),
                                    device="cuda" if backend == "cuda" else "cpu")
            qpos = np.repeat(model.qpos0[None], num_envs, axis=0)
            qpos[:, 2] = 0.76
            self._sim.reset(np.arange(num_envs), qpos, np.zeros((num_envs, model.nv)),
                            np.zeros((num_envs, model.nu)))
            self._ctrl = np.zeros((num_envs, model.nu))
            self._sim.step(self._ctrl, DECIMATION)  # captures the step's graph: not timed
            self._sync()
            return
        # With ``like``, each chunk copies its worlds (``run``); without, a standing start.
        self._datas = [] if self._like is not None else [mujoco.MjData(model)
                                                           for _ in range(num_envs)]
        self._models = [model] * len(self._datas)
        for d in self._datas:
            mujoco.mj_resetData(model, d)
            d.qpos[2] = 0.76
            mujoco.mj_forward(model, d)
        self._chunks = np.array_split(np.arange(num_envs), threads)
        self._pool = ThreadPoolExecutor(threads)

    def _sync(self) -> None:
        import warp as wp

        wp.synchronize()

    def _step_cpu(self, ids: np.ndarray) -> None:
        for e in ids:
            m, d = self._models[e], self._datas[e]
            for _ in range(DECIMATION):
                mujoco.mj_step(m, d)

    def run(self, seconds: float) -> float:
        """Step all worlds for about ``seconds``; returns the wall time spent."""
        if self._like is not None:
            self._models = [b.scenes[k] for b in self._like for k in b.world_scene]
            self._datas = [copy.copy(d) for b in self._like for d in b.datas]
        steps = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            if self._warp:
                self._sim.step(self._ctrl, DECIMATION)
            else:
                list(self._pool.map(self._step_cpu, self._chunks))
            steps += self.num_envs
        if self._warp:
            self._sync()
        dt = time.perf_counter() - t0
        self.steps += steps
        self.wall_s += dt
        return dt

    @property
    def rate(self) -> float:
        """Env-steps/s over all chunks run so far."""
        return self.steps / self.wall_s

    def close(self) -> None:
        if self._warp:
            self._sim.close()
        else:
            self._pool.shutdown()


def torch_device(backend: str) -> str:
    """Where PPO runs next to ``backend`` (checked: "cuda" needs a GPU here)."""
    if backend not in BACKENDS:
        raise BackendError(f"unknown simulation backend {backend!r}; choose one of "
                           f"{', '.join(BACKENDS)}")
    return check_device("cuda" if backend == "cuda" else "cpu")


def interleaved_rates(bare: BareWorlds, env, runner, *, envs: int, seconds: float,
                      iterations: int, rounds: int = 3) -> tuple[float, float, float]:
    """Env-steps/s of bare physics, of the policy's rollouts (``seconds`` of them)
    and of whole PPO iterations (``iterations`` of them) on ``env``.

    Bare chunks run between the rollout's ``rounds`` chunks and after every
    iteration's update, each about as long as its neighbour, and every rate
    is taken over all its chunks: a load that comes and goes during the bench
    slows each side alike."""
    policy = runner.alg.get_policy()
    obs = env.get_observations()
    chunk = seconds / rounds
    n, roll_s = 0, 0.0
    with torch.inference_mode():
        for _ in range(rounds):
            bare.run(chunk)
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < chunk:
                obs, _, _, _ = env.step(policy(obs))
                n += envs
            roll_s += time.perf_counter() - t0
    # rsl-rl's learn() opens a TensorBoard writer and snapshots git state on
    # every call; one warm-up call keeps that out of the timed iterations.
    runner.learn(1)
    update = runner.alg.update
    last = [time.perf_counter()]
    spent = [0.0]

    def update_then_bare(*args, **kwargs):
        out = update(*args, **kwargs)
        now = time.perf_counter()
        bare.run(now - last[0])
        # The whole bare chunk, its copies of the worlds included, is the
        # bench's own time, not the iteration's.
        last[0] = time.perf_counter()
        spent[0] += last[0] - now
        return out

    runner.alg.update = update_then_bare
    try:
        t0 = last[0] = time.perf_counter()
        runner.learn(iterations)
        train_s = time.perf_counter() - t0 - spent[0]
    finally:
        runner.alg.update = update
    steps = iterations * runner.cfg["num_steps_per_env"] * envs
    return bare.rate, n / roll_s, steps / train_s


def close_log(runner) -> None:
    """Close the runner's TensorBoard writer: it flushes from its own thread, and
    the caller removes the log folder under it."""
    writer = getattr(getattr(runner, "logger", None), "writer", None)
    if writer is not None and hasattr(writer, "close"):
        writer.close()


def bench_train(*, dataset: Path | None = None, envs: int = 64, threads: int = 2,
                iterations: int = 8, seconds: float = 3.0, backend: str = "cpu") -> dict:
    from learning.motion import load_motions, standing_motion
    from learning.ppo import make_runner
    from learning.track_env import TrackEnv, track_config
    from learning.train_base import base_ppo_config

    device = torch_device(backend)
    torch_threads = torch.get_num_threads()
    # As in haul train base: torch's own thread pool fights the simulation threads.
    torch.set_num_threads(1)
    motions = load_motions(dataset) if dataset else [standing_motion()]
    env = TrackEnv(motions, track_config(num_envs=envs, threads=threads, backend=backend))
    bare_worlds = BareWorlds(env.rig.model, envs, threads, backend, like=env.sim)
    ppo = base_ppo_config(warm=False)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(None):
        runner = make_runner(env, ppo, Path(tmp), zero_last_layer=False, device=device)
        bare, rollout, train = interleaved_rates(bare_worlds, env, runner, envs=envs,
                                                 seconds=seconds, iterations=iterations)
        close_log(runner)
    bare_worlds.close()
    env.close()
    torch.set_num_threads(torch_threads)
    return {
        "envs": envs, "threads": threads, "backend": backend,
        "bare_mj_step_env_steps_per_s": bare,
        "rollout_env_steps_per_s": rollout, "train_env_steps_per_s": train,
        "rollout_vs_bare": rollout / bare, "train_vs_bare": train / bare,
        "track_train_vs_bare": train / bare,
        "target_train_vs_bare": 0.5,
    }


def bench_carry(*, dataset: Path | list[Path] | None = None, envs: int = 32, threads: int = 2,
                iterations: int = 4, seconds: float = 3.0, backend: str = "cpu",
                profile: bool = False) -> dict:
    """Stage 3 (the residual carrying env on the locomotion prior) against bare
    physics of the carry scene on ``backend``: rollout and whole PPO
    iterations, as ``haul train residual`` runs them. Without ``dataset`` a
    short two-episode reference set is generated first (not timed). Datasets of
    several objects bench the object-conditioned env over all of them (one
    scene per object, as the catalog's training runs). With ``profile``,
    ``iterations`` more iterations are timed part by part
    (``learning.carry_profile``) and their shares reported as
    ``carry_profile_shares``."""
    from learning.carry_env import CarryEnv, env_config
    from learning.carry_profile import profile_iterations
    from learning.multi_carry import MultiCarryEnv, objects_env
    from learning.ppo import PPOConfig, make_runner
    from learning.train import object_references

    device = torch_device(backend)
    torch_threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        if dataset is None:
            from datagen.demos.bench import BENCH_RECIPE
            from datagen.demos.generate import generate
            from datagen.demos.recipe import parse_recipe

            dataset = Path(tmp) / "refs"
            generate(parse_recipe(BENCH_RECIPE, name="bench_carry"), out=dataset, workers=1,
                     progress=False)
        datasets = list(dataset) if isinstance(dataset, list | tuple) else [dataset]
        # Every episode a reference (none held out): the bench trains on nothing.
        refs = object_references(datasets, held_out=0)
        cfg = env_config(num_envs=envs, threads=threads, backend=backend,
                         object_obs=len(refs) > 1)
        if len(refs) > 1:
            env = objects_env([(r.name, r.motions, r.build) for r in refs], cfg)
            subs = env.envs if isinstance(env, MultiCarryEnv) else [env]
            scene_model, like = subs[0].scene.rig.model, [e.sim for e in subs]
        else:
            env = CarryEnv(refs[0].motions, refs[0].build, cfg)
            scene_model, like = env.scene.rig.model, env.sim
        bare_worlds = BareWorlds(scene_model, envs, threads, backend, like=like)
        torch.set_num_threads(1)
        ppo = PPOConfig()
        with contextlib.redirect_stdout(None):
            runner = make_runner(env, ppo, Path(tmp) / "run", zero_last_layer=True,
                                 device=device)
            bare, rollout, train = interleaved_rates(bare_worlds, env, runner, envs=envs,
                                                     seconds=seconds, iterations=iterations)
            shares = profile_iterations(env, runner, iterations) if profile else None
            close_log(runner)
        bare_worlds.close()
        env.close()
    torch.set_num_threads(torch_threads)
    doc = {"carry_envs": envs, "carry_backend": backend, "carry_objects": [r.name for r in refs],
           "carry_bare_mj_step_env_steps_per_s": bare,
           "carry_rollout_env_steps_per_s": rollout, "carry_train_env_steps_per_s": train,
           "carry_rollout_vs_bare": rollout / bare, "carry_train_vs_bare": train / bare}
    if shares is not None:
        doc["carry_profile_shares"] = shares
    return doc
