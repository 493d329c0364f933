"""``haul train base``: the Stage-2 motion tracker (BeyondMimic MDP, rsl-rl PPO).

A run folder holds rsl-rl checkpoints (``model_K.pt``), TensorBoard logs,
``haul_run.json`` (config, dataset, env-steps, wall time, learning curve),
``rsl_rl.log`` (rsl-rl's own per-iteration report) and ``policy.onnx``, the
exported tracker that ``haul rig track`` replays.

Warm start (``--warm-start K``, on by default): K iterations of DAgger from
the locomotion prior (``learning.loco_prior``) before PPO. The student is the
PPO actor itself, fed the tracker's own observation; the teacher is the
pretrained locomotion policy driven along the reference with the reference's
arm targets, put into the reference's gait phase at every reset. On a 2-core
CPU a tracker from scratch takes hours to stop falling (DESIGN.md); cloned
walking gives PPO a policy that already stays up, and the BeyondMimic reward
then refines the tracking. ``--warm-start 0`` is BeyondMimic from scratch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch

from datagen.sim.locomotion import RobotState
from datagen.sim.tracking_policy import policy_metadata
from learning.backends import check_device
from learning.errors import LearningError
from learning.loco_prior import LOOKAHEAD, LocoPrior
from learning.motion import Motion
from learning.ppo import (
    PPOConfig,
    latest_checkpoint,
    load_checkpoint,
    make_runner,
    reset_learning_rate,
    set_actor_trainable,
)
from learning.replay import learning_curves
from learning.run_record import RECORD_FILE, RunRecord
from learning.sim_backend import BackendError
from learning.track_env import TrackEnv, TrackEnvConfig, track_config

log = logging.getLogger(__name__)


class TrainBaseError(LearningError):
    """Base training cannot start as asked."""


def base_ppo_config(*, seed: int = 0, warm: bool = True) -> PPOConfig:
    """mjlab's G1 tracking PPO (512-256-128 ELU, lr 1e-3, entropy 0.005, 24
    steps/env). A warm-started actor starts at std 0.1 instead of 1.0: one unit
    of action is up to 0.55 rad on the hips, and at std 0.3 the exploration
    noise alone halved the cloned policy's episodes (measured)."""
    return PPOConfig(num_steps_per_env=24, learning_rate=1e-4 if warm else 1e-3,
                     entropy_coef=0.005,
                     init_std=0.1 if warm else 1.0, hidden_dims=(512, 256, 128),
                     save_interval=25, seed=seed)


@dataclasses.dataclass
class WarmStartStats:
    iterations: int = 0
    env_steps: int = 0
    loss: float = float("nan")
    episode_length_s: float = float("nan")


class Teacher:
    """The locomotion prior as a teacher in tracker action units."""

    def __init__(self, env: TrackEnv) -> None:
        self.env = env
        self.prior = LocoPrior(env.num_envs)
        self.tracks = [self.prior.phase_track(m.arrays["policy_command"]) for m in env.motions]
        blind = [m.episode_index for m in env.motions
                 if not np.any(m.arrays["policy_command"])
                 and np.ptp(m.arrays["root_pose"][:, :2], axis=0).max() > 0.5]
        if blind:
            # Imported motions carry no locomotion commands: the teacher cannot be
            # put into their gait phase and will try to walk from a standstill.
            log.warning("warm start: episodes %s move but record no policy commands "
                        "(imported?); the teacher's gait phase cannot follow them, so "
                        "prefer --warm-start 0 for such datasets", blind)
        self.reset(np.arange(env.num_envs))

    def reset(self, ids: np.ndarray) -> None:
        env = self.env
        if len(ids) == 0:
            return
        self.prior.reset_along(ids, self.tracks, [m.arrays["action"] for m in env.motions],
                               env.motion_idx[ids], env.t0[ids].astype(int),
                               env.ref(ids)["root_pose"])

    def action(self) -> np.ndarray:
        env = self.env
        st, ref = env.state, env.ref_now
        rs = RobotState(st["joint_pos"], st["joint_vel"], st["root_pose"][:, 3:7],
                        st["root_ang_vel_b"], st["root_lin_vel"])
        targets = self.prior.targets(rs, st["root_pose"][:, :3], ref, env.ref(offset=LOOKAHEAD))
        return (targets - env.targets_for(np.zeros(29))) / env.scale


def warm_start(env: TrackEnv, actor: torch.nn.Module, iterations: int, *, steps: int = 24,
               lr: float = 5e-4, epochs: int = 4, buffer_iterations: int = 20,
               teacher_share: float = 0.6, seed: int = 0, progress=None) -> WarmStartStats:
    """DAgger: roll out a β-mixture of teacher and student (β falls from 1 to 0
    over the first ``teacher_share`` of the iterations), label every visited
    state with the teacher, and regress the actor's mean onto the labels of the
    last ``buffer_iterations`` iterations (the aggregated data set; the
    actor's observation normalizer is updated as it goes)."""
    rng = np.random.default_rng(seed)
    teacher = Teacher(env)
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    stats = WarmStartStats()
    n = env.num_envs
    buf_x: list[torch.Tensor] = []
    buf_y: list[torch.Tensor] = []
    for it in range(iterations):
        beta = max(0.0, 1.0 - it / max(1.0, iterations * teacher_share))
        obs_buf, lab_buf = [], []
        for _ in range(steps):
            obs = env.get_observations()
            label = teacher.action()
            with torch.no_grad():
                student = actor(obs).numpy().astype(np.float64)
            use_teacher = rng.random(n) < beta
            act = np.where(use_teacher[:, None], label, student)
            obs_buf.append(obs["actor"].clone())
            lab_buf.append(torch.as_tensor(label, dtype=torch.float32))
            _, _, done, _ = env.step(torch.as_tensor(act))
            teacher.reset(np.nonzero(done.numpy())[0])
        new_x = torch.cat(obs_buf)
        actor.update_normalization({"actor": new_x})
        buf_x = (buf_x + [new_x])[-buffer_iterations:]
        buf_y = (buf_y + [torch.cat(lab_buf)])[-buffer_iterations:]
        X, Y = torch.cat(buf_x), torch.cat(buf_y)
        losses = []
        batch = max(1, len(new_x) // 2)
        for _ in range(epochs):
            for chunk in torch.randperm(len(X))[: len(new_x) * 2].split(batch):
                loss = torch.mean(torch.square(actor({"actor": X[chunk]}) - Y[chunk]))
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
        stats.iterations += 1
        stats.env_steps += steps * n
        stats.loss = float(np.mean(losses[-4:]))
        recent = env.recent_episodes(200)
        stats.episode_length_s = (float(np.mean([x["length_s"] for x in recent]))
                                  if recent else float("nan"))
        if progress is not None:
            progress(f"warm-start {it + 1}/{iterations}  β {beta:.2f}  loss {stats.loss:.4f}  "
                     f"episode {stats.episode_length_s:.2f} s")
    return stats


def export_onnx(runner, path: Path, *, kp: np.ndarray, kd: np.ndarray, extra: dict) -> Path:
    """The actor (with its observation normalizer) as ONNX, haul metadata attached."""
    import onnx

    path = Path(path)
    # torch's ONNX exporter logs every optimization pass at INFO.
    for name in ("onnx_ir", "onnxscript", "torch.onnx"):
        logging.getLogger(name).setLevel(logging.WARNING)
    with contextlib.redirect_stdout(None):
        runner.export_policy_to_onnx(str(path.parent), filename=path.name)
    model = onnx.load(str(path))
    # The exporter traces batch 1; make the batch dimension symbolic and drop the
    # traced intermediate shapes, so one session runs any number of envs.
    for vi in list(model.graph.input) + list(model.graph.output):
        dim = vi.type.tensor_type.shape.dim[0]
        dim.ClearField("dim_value")
        dim.dim_param = "batch"
    del model.graph.value_info[:]
    del model.metadata_props[:]
    for k, v in policy_metadata(kp=kp, kd=kd, extra=extra).items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    tmp = path.with_suffix(".onnx.tmp")
    onnx.save(model, str(tmp))  # weights inline: one self-contained file
    tmp.replace(path)
    path.with_name(path.name + ".data").unlink(missing_ok=True)
    return path


def load_reference_motions(datasets: list[Path], *, held_out: int = 2
                           ) -> tuple[list[Motion], dict[str, list[int]]]:
    """Training motions from each dataset (all but its last ``held_out`` episodes)."""
    from learning.train import TrainError, split_motions

    try:
        motions, _, split = split_motions(datasets, held_out_side=False, held_out=held_out)
    except TrainError as exc:
        raise TrainBaseError(str(exc)) from None
    return motions, split


def train_base(*, datasets: list[Path], out: Path, iterations: int, envs: int = 64,
               device: str = "cpu", threads: int = 2, resume: bool = False, seed: int = 0,
               warm_start_iterations: int = 100, critic_warmup: int = 50, env_cfg: TrackEnvConfig | None = None,
               ppo: PPOConfig | None = None, progress=print) -> RunRecord:
    try:
        check_device(device)
    except BackendError as exc:
        raise TrainBaseError(str(exc)) from None
    out = Path(out)
    if out.exists() and not resume and any(out.iterdir()):
        raise TrainBaseError(f"{out} already holds a run; pass --resume to continue it")
    if resume and latest_checkpoint(out) is None:
        raise TrainBaseError(f"--resume: {out} has no model_*.pt checkpoint")
    out.mkdir(parents=True, exist_ok=True)
    if device == "cpu":
        # Measured (haul bench train): with torch's default pool the 64×163 MLP
        # forward took ~2 ms a call against the simulation threads; one thread
        # avoids the contention.
        torch.set_num_threads(1)
    motions, held = load_reference_motions([Path(d) for d in datasets])
    cfg = env_cfg or track_config(num_envs=envs, seed=seed, threads=threads,
                                  backend="cpu" if device == "cpu" else "cuda")
    env = TrackEnv(motions, cfg, device="cpu")
    prev = (RunRecord.load(out) if resume and (out / RECORD_FILE).is_file()
            else RunRecord(kind="base"))
    # A resumed run keeps the schedule it started with.
    warm = bool(prev.extra.get("warm_start")) if resume else warm_start_iterations > 0
    if ppo is None and prev.ppo:
        ppo = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in prev.ppo.items()})
    ppo = ppo or base_ppo_config(seed=seed, warm=warm)
    rsl_log = (out / "rsl_rl.log").open("a")
    with contextlib.redirect_stdout(rsl_log):
        runner = make_runner(env, ppo, out, zero_last_layer=False, device=device)
    start_it = prev.iterations
    curve = list(prev.extra.get("curve", []))
    wall0 = prev.wall_s
    ws = dict(prev.extra.get("warm_start", {}))
    t0 = time.perf_counter()
    if resume:
        with contextlib.redirect_stdout(rsl_log):
            load_checkpoint(runner, latest_checkpoint(out))
    elif warm:
        st = warm_start(env, runner.alg.actor, warm_start_iterations, seed=seed,
                        progress=progress)
        ws = dataclasses.asdict(st) | {"wall_s": time.perf_counter() - t0}
        # Checkpoint the cloned policy: a run killed during PPO resumes after it.
        runner.save(str(out / "model_0.pt"))
        RunRecord(kind="base", env_steps=ws["env_steps"], wall_s=ws["wall_s"],
                  ppo=dataclasses.asdict(ppo), extra={"warm_start": ws}).save(out)
    kp, kd = env.rig.kp, env.rig.kd
    chunk = max(1, ppo.save_interval)
    done = 0
    # With a cloned actor, PPO's first advantages come from an untrained critic
    # and push the actor in random directions (measured: episodes fell from 5.9 s
    # to 0.7 s within 25 iterations). The first ``critic_warmup`` iterations
    # train the critic alone.
    warmup_end = critic_warmup if warm else 0
    record = prev
    while True:
        it_now = start_it + done
        n = min(chunk, iterations - done)
        if it_now < warmup_end:
            n = min(n, warmup_end - it_now)
        if n > 0:
            frozen = it_now < warmup_end
            set_actor_trainable(runner, not frozen)
            t_chunk = time.perf_counter()
            with contextlib.redirect_stdout(rsl_log):
                runner.learn(n)
            done += n
            rate = n * ppo.num_steps_per_env * envs / (time.perf_counter() - t_chunk)
            runner.save(str(out / f"model_{start_it + done}.pt"))
            if frozen:
                # KL is zero while the actor is frozen, so the adaptive schedule
                # has been raising the learning rate every update (to 1e-2 in
                # 20 iterations, which then blew the actor up): start PPO proper
                # from the configured rate.
                reset_learning_rate(runner, ppo.learning_rate)
                progress(f"critic warm-up to iteration {start_it + done} (actor frozen)")
        else:
            rate = float("nan")
        lg = runner.logger
        rew = float(np.mean(lg.rewbuffer)) if len(lg.rewbuffer) else float("nan")
        ep_len = float(np.mean(lg.lenbuffer)) * 0.02 if len(lg.lenbuffer) else float("nan")
        recent = env.recent_episodes(200)
        fall = float(np.mean([x["fell"] for x in recent])) if recent else float("nan")
        it_total = start_it + done
        env_steps = int(ws.get("env_steps", 0)) + it_total * ppo.num_steps_per_env * envs
        if n > 0:
            curve.append({"iteration": it_total, "env_steps": env_steps, "reward": rew,
                          "episode_length_s": ep_len, "fall_rate": fall,
                          "wall_s": time.perf_counter() - t0 + wall0})
        record = RunRecord(
            kind="base", held_out_episodes=held, iterations=it_total, env_steps=env_steps,
            wall_s=time.perf_counter() - t0 + wall0, env_config=dataclasses.asdict(cfg),
            ppo=dataclasses.asdict(ppo),
            # Hand edits of the PPO settings between resumes, with their reasons.
            schedule_changes=prev.schedule_changes,
            extra={"datasets": [str(Path(d).resolve()) for d in datasets],
                   "ppo_env_steps": it_total * ppo.num_steps_per_env * envs,
                   "device": device, "backend": cfg.backend, "num_envs": envs,
                   "warm_start": ws, "curve": curve})
        record.save(out)
        learning_curves(record.to_dict(), out / "curves.png")
        export_onnx(runner, out / "policy.onnx", kp=kp, kd=kd,
                    extra={"iterations": it_total, "env_steps": env_steps})
        if n > 0:
            progress(f"iteration {it_total}  reward {rew:.2f}  episode {ep_len:.2f} s  "
                     f"falls {fall:.0%}  {rate:.0f} env-steps/s")
        if done >= iterations:
            break
    env.close()
    rsl_log.close()
    return record


def export_checkpoint(checkpoint: Path, onnx_path: Path) -> Path:
    """Export any ``model_K.pt`` of a base run as a tracker ONNX (the run keeps
    only its latest as ``policy.onnx``)."""
    from learning.motion import standing_motion

    checkpoint = Path(checkpoint)
    ppo = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                       for k, v in RunRecord.load(checkpoint.parent).ppo.items()})
    env = TrackEnv([standing_motion()], track_config(num_envs=1, threads=1), evaluate=True)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(None):
        runner = make_runner(env, ppo, Path(tmp), zero_last_layer=False)
        load_checkpoint(runner, checkpoint)
    it = int(checkpoint.stem.split("_")[1])
    export_onnx(runner, Path(onnx_path), kp=env.rig.kp, kd=env.rig.kd,
                extra={"iterations": it, "checkpoint": checkpoint.name})
    env.close()
    return Path(onnx_path)
