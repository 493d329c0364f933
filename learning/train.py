"""``haul train residual|scratch|finetune``: Stage-3 training on the carry env.

- residual: a = a_base + scale · a_res on the frozen base (the locomotion
  prior: pretrained locomotion policy + reference arm joints), last layer
  zeroed so training starts at the base;
- scratch: one policy with the residual's full observation, the action being
  the whole joint target (default + 0.25 · a), trained from nothing;
- finetune: the base itself, fine-tuned with its original observation (it
  cannot see the object). With a Stage-2 tracker as base this is the tracker's
  own network, observation and action, initialized from its checkpoint (the
  critic is new and sees the carry state). The locomotion prior is not one
  network haul trained, so with ``--base loco`` the baseline is a residual on
  the prior that sees only the base's observation (no object).

All three share rewards, env-step budget and curriculum. Runs are folders
under ``runs/`` holding rsl-rl checkpoints, TensorBoard logs and
``haul_run.json`` (config, dataset, curriculum schedule, env-steps).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from learning.carry_env import (
    LAST_ACTION_OBS,
    CarryEnv,
    CarryEnvConfig,
    CurriculumConfig,
    RewardConfig,
    env_config,
    recorded_overrides,
    residual_scale,
)
from learning.errors import LearningError
from learning.motion import load_motions
from learning.ppo import (
    PPOConfig,
    latest_checkpoint,
    make_runner,
    reset_learning_rate,
    run_record,
    save_run_meta,
    set_actor_trainable,
    update_with_threads,
)

log = logging.getLogger(__name__)
KINDS = ("residual", "scratch", "finetune")
# Fine-tuning a pretrained actor: PPO's first advantages come from a critic that
# knows nothing yet, and at the residual's learning rate the first update
# wrecked the tracker (measured: every episode lost the object within 1.3 s,
# against none before the update). So the critic trains alone first, then PPO
# runs at Stage 2's fine-tuning rate. The warm-up counts in the budget.
FINETUNE_CRITIC_WARMUP = 40
FINETUNE_LR = 1e-4


class TrainError(LearningError):
    """Training cannot start as asked."""


def dataset_build(dataset: Path):
    from objects import load_build

    objs = sorted((Path(dataset) / "meta" / "objects").glob("*"))
    if not objs:
        raise TrainError(f"{dataset} has no object builds in meta/objects; generate it with "
                         "haul generate")
    return load_build(objs[0])


def split_episodes(dataset: Path, *, held_out: int = 2) -> tuple[list[int], list[int]]:
    """Training and held-out episode indices (the last ``held_out`` episodes)."""
    from datagen.dataset.reader import DatasetError, read_jsonl

    try:
        docs = read_jsonl(Path(dataset) / "meta" / "haul_episodes.jsonl")
    except DatasetError as exc:
        raise TrainError(f"{dataset} is not a haul dataset: {exc}") from None
    idx = [d["episode_index"] for d in docs]
    if len(idx) <= held_out:
        raise TrainError(f"{dataset} has {len(idx)} episodes; need more than {held_out} so "
                         "some can be held out for evaluation")
    return idx[:-held_out], idx[-held_out:]


def split_motions(datasets: list[Path], *, held_out_side: bool, held_out: int = 2
                  ) -> tuple[list, list[int], dict[str, list[int]]]:
    """The training motions of each dataset, or with ``held_out_side`` its
    held-out ones; each motion's dataset index; and each dataset's held-out
    episodes, keyed by resolved path."""
    motions, source, split = [], [], {}
    for i, ds in enumerate(datasets):
        train_eps, held = split_episodes(ds, held_out=held_out)
        found = load_motions(ds, episodes=held if held_out_side else train_eps)
        motions += found
        source += [i] * len(found)
        split[str(Path(ds).resolve())] = held
    return motions, source, split


def resolve_base(base: str) -> str:
    """"loco", or the absolute path of a Stage-2 tracker ONNX (a run folder of
    ``haul train base`` names its policy.onnx), checked by loading it."""
    if base == "loco":
        return base
    from datagen.sim.tracking_policy import TrackingPolicy, TrackingPolicyError

    path = Path(base)
    if path.is_dir():
        path = path / "policy.onnx"
    try:
        TrackingPolicy(path)
    except TrackingPolicyError as exc:
        raise TrainError(f"--base {base}: {exc}; use loco (the locomotion prior) or a "
                         "tracker's policy.onnx from haul train base") from None
    return str(path.resolve())


def kind_config(kind: str, cfg: CarryEnvConfig) -> CarryEnvConfig:
    if kind not in KINDS:
        raise TrainError(f"unknown training kind {kind!r}; choose one of {', '.join(KINDS)}")
    if kind == "scratch":
        return dataclasses.replace(cfg, residual=False)
    if kind == "finetune":
        if cfg.base != "loco":
            return dataclasses.replace(cfg, residual=False, actor_obs="tracker")
        return dataclasses.replace(cfg, observe_object=False)
    return cfg


def tracker_checkpoint(onnx_path: str | Path) -> Path:
    """The rsl-rl checkpoint a tracker ONNX was exported from (its metadata
    names it; it lies beside the ONNX)."""
    from datagen.sim.tracking_policy import TrackingPolicy

    pol = TrackingPolicy(onnx_path)
    name = pol.meta.get("checkpoint")
    cp = Path(onnx_path).parent / name if name else None
    if cp is None or not cp.is_file():
        raise TrainError(f"fine-tuning needs the checkpoint {onnx_path} was exported from "
                         f"(metadata checkpoint={name!r}), beside it; export with haul train "
                         "base or learning.train_base.export_checkpoint")
    return cp


def tracker_actor_state(onnx_path: str | Path) -> dict:
    """The tracker's actor (weights, std, observation normalizer) from the
    checkpoint its ONNX was exported from."""
    return torch.load(tracker_checkpoint(onnx_path), weights_only=False)["actor_state_dict"]


def mlp_weight_keys(state: dict) -> list[str]:
    """An rsl-rl MLPModel state's linear-layer weight keys, input layer first."""
    return sorted((k for k in state if k.startswith("mlp.") and k.endswith(".weight")),
                  key=lambda k: int(k.split(".")[1]))


def finetune_ppo(ppo: PPOConfig, actor_state: dict) -> PPOConfig:
    """The residual's PPO settings with the tracker's own network shape and std."""
    dims = tuple(int(actor_state[k].shape[0]) for k in mlp_weight_keys(actor_state)[:-1])
    std = float(actor_state["distribution.std_param"].mean())
    return dataclasses.replace(ppo, hidden_dims=dims, init_std=std)


def load_tracker_actor(runner, actor_state: dict) -> None:
    """Start the fine-tuned actor at the tracker."""
    runner.alg.actor.load_state_dict(actor_state)


def rescaled_residual_state(state: dict, ratio: torch.Tensor, *, eps: float,
                            critic: bool = False) -> dict:
    """A residual's actor (or critic) state for a new per-joint action scale:
    ``ratio`` = old scale / new scale per joint. The actor's mean and std and
    both networks' view of the last action are rescaled, so the policy acts
    the same in radians as it did before. ``eps``: the observation
    normalizer's, added to its std (rsl-rl), made up for in the first layer."""
    out = {k: v.clone() for k, v in state.items()}
    layers = mlp_weight_keys(out)
    std = out["obs_normalizer._std"][0, LAST_ACTION_OBS].clone()
    out[layers[0]][:, LAST_ACTION_OBS] *= (std * ratio + eps) / (ratio * (std + eps))
    for key in ("obs_normalizer._mean", "obs_normalizer._std"):
        out[key][..., LAST_ACTION_OBS] *= ratio
    out["obs_normalizer._var"][..., LAST_ACTION_OBS] *= ratio ** 2
    if not critic:
        out[layers[-1]] *= ratio[:, None]
        out[layers[-1].replace("weight", "bias")] *= ratio
        out["distribution.std_param"] *= ratio
    return out


def init_from(runner, checkpoint: Path, cfg: CarryEnvConfig, kind: str) -> dict:
    """Start a residual run at another run's checkpoint, its action scales
    carried over to ``cfg``'s; returns the parent's record."""
    if not Path(checkpoint).is_file():
        raise TrainError(f"--init-from {checkpoint}: no such checkpoint")
    try:
        parent = run_record(Path(checkpoint))
    except ValueError as exc:
        raise TrainError(f"--init-from: {exc}") from None
    if kind != "residual" or parent.get("kind") != "residual":
        raise TrainError(f"--init-from continues a residual run with new action scales; got "
                         f"{kind} from a {parent.get('kind')} run")
    if resolve_base(parent["env_config"].get("base", "loco")) != resolve_base(cfg.base):
        raise TrainError(f"--init-from {checkpoint}: its base is {parent['env_config'].get('base')},"
                         f" this run's is {cfg.base}")
    old = dataclasses.replace(cfg, **recorded_overrides(parent["env_config"]))
    ratio = torch.as_tensor(residual_scale(old) / residual_scale(cfg), dtype=torch.float32)
    state = torch.load(checkpoint, weights_only=False)
    for net, key, critic in ((runner.alg.actor, "actor_state_dict", False),
                             (runner.alg.critic, "critic_state_dict", True)):
        net.load_state_dict(rescaled_residual_state(state[key], ratio, critic=critic,
                                                    eps=net.obs_normalizer.eps))
    return parent


def train(kind: str, *, dataset: Path, out: Path, iterations: int, envs: int = 32,
          mass_target: float = 5.0, mass_replay: float | None = None, base: str | None = None,
          resume: bool = False, scales: dict[str, float] | None = None,
          start_from: Path | None = None, curriculum_failure: float | None = None,
          episode_s: float | None = None, grip_penalty: float | None = None,
          anchor_pos: float | None = None, max_path_error: float | None = None,
          seed: int = 0, ppo: PPOConfig | None = None,
          threads: int = 2) -> dict:
    """``base``: "loco" or a tracker's ONNX; None is "loco" for a new run and
    the recorded base for a resumed one."""
    dataset = Path(dataset)
    out = Path(out)
    if out.exists() and not resume and any(out.iterdir()):
        raise TrainError(f"{out} already holds a run; pass --resume to continue it")
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held = split_episodes(dataset)
    motions = load_motions(dataset, episodes=train_eps)
    build = dataset_build(dataset)
    meta_path = out / "haul_run.json"
    prev = json.loads(meta_path.read_text()) if resume and meta_path.is_file() else {}
    if start_from is not None and resume:
        raise TrainError("--init-from starts a new run; --resume continues one: pick one")
    prev_cfg = prev.get("env_config", {})
    if prev and prev.get("kind") != kind:
        raise TrainError(f"--resume: {out} holds a {prev.get('kind')} run, not {kind}")
    recorded_base = resolve_base(prev_cfg["base"]) if prev_cfg.get("base") else None
    base = resolve_base(base) if base else recorded_base or "loco"
    if recorded_base is not None and recorded_base != base:
        raise TrainError(f"--resume: {out} was trained on the base {prev_cfg['base']}, asked "
                         f"for {base}; a run's base cannot change mid-run")
    prev_cur = prev_cfg.get("curriculum", {})

    def kept(asked_value, recorded_value, default):
        """A resume keeps the run's setting unless asked for another."""
        if asked_value is not None:
            return float(asked_value)
        return float(recorded_value if recorded_value is not None else default)

    defaults = CurriculumConfig()
    replay = kept(mass_replay, prev_cur.get("replay"), defaults.replay)
    max_failure = kept(curriculum_failure, prev_cur.get("max_failure"), defaults.max_failure)
    episode_s = kept(episode_s, prev_cfg.get("episode_s"), CarryEnvConfig.episode_s)
    prev_grip = prev_cfg.get("reward", {}).get("grip_load")
    grip = kept(grip_penalty, prev_grip, RewardConfig.grip_load)
    anchor_w = kept(anchor_pos, prev_cfg.get("reward", {}).get("anchor_pos_weight"),
                    RewardConfig.anchor_pos_weight)
    # None (no bound) unless asked; a resume keeps the run's own.
    path_bound = max_path_error if max_path_error is not None else prev_cfg.get("max_path_error")
    # A resumed policy keeps the action scales and limits it was trained with.
    recorded = recorded_overrides(prev_cfg)
    # Settings asked for that a run records (action scales, path_boost).
    asked = {k: v for k, v in (scales or {}).items() if v is not None}
    changed = {k: (recorded[k], v) for k, v in asked.items() if k in recorded and recorded[k] != v}
    if changed:
        raise TrainError(f"--resume: {out} was trained with {changed} (recorded, asked); "
                         "a run's action scales and its base's path_boost cannot change "
                         "mid-run")
    try:
        cfg = kind_config(kind, env_config(
            num_envs=envs, seed=seed, base=base, threads=threads, episode_s=episode_s,
            curriculum={"target_mass": mass_target, "replay": replay,
                        "max_failure": max_failure},
            reward={"grip_load": grip, "anchor_pos_weight": anchor_w},
            max_path_error=path_bound,
            **{**asked, **recorded}))
    except ValueError as exc:
        raise TrainError(str(exc)) from None
    env = CarryEnv(motions, build, cfg)
    ppo = ppo or PPOConfig(seed=seed)
    tuned = cfg.actor_obs == "tracker"
    warmup = FINETUNE_CRITIC_WARMUP if tuned else 0
    if tuned:
        tracker_state = tracker_actor_state(base)
        ppo = dataclasses.replace(finetune_ppo(ppo, tracker_state), learning_rate=FINETUNE_LR)
    # Simulation threads own the cores during rollouts; torch gets them for the update.
    torch.set_num_threads(1)
    runner = make_runner(env, ppo, out, zero_last_layer=(kind != "scratch" and not tuned))
    update_with_threads(runner, threads)
    if tuned and not resume:
        load_tracker_actor(runner, tracker_state)
    start_it = 0
    changes = list(prev.get("schedule_changes", []))
    resumed_at = int(prev.get("iterations", 0))
    prev_ep = prev_cfg.get("episode_s")
    if prev_ep is not None and prev_ep != cfg.episode_s:
        changes.append({"iteration": resumed_at,
                        "change": f"resumed with training episodes of {cfg.episode_s} s "
                                  f"(were {prev_ep} s)"})
    if prev_cfg and prev_cfg.get("max_path_error") != cfg.max_path_error:
        changes.append({"iteration": resumed_at,
                        "change": f"resumed with max_path_error {prev_cfg.get('max_path_error')} "
                                  f"-> {cfg.max_path_error} m"})
    # Records from before a setting existed ran with the value given here.
    for section, key, absent in (("reward", "grip_load", 0.0),
                                 ("reward", "anchor_pos_weight", 0.0),
                                 ("curriculum", "max_failure", None),
                                 ("curriculum", "replay", None)):
        was = prev_cfg.get(section, {}).get(key, absent)
        now = getattr(getattr(cfg, section), key)
        if prev_cfg.get(section) and was != now:
            changes.append({"iteration": resumed_at,
                            "change": f"resumed with {section} {key} {was} -> {now}"})
    if start_from is not None:
        parent = init_from(runner, Path(start_from), cfg, kind)
        # The parent's iterations count in this run's budget and numbering.
        start_it = int(parent["iterations"])
        env.curriculum.restore(parent)
        changes = list(parent.get("schedule_changes", [])) + [{
            "iteration": start_it,
            "change": f"started from {start_from} (its {start_it} iterations counted here) with "
                      f"residual scales {recorded_overrides(parent['env_config'])} -> "
                      f"{recorded_overrides(dataclasses.asdict(cfg))}, curriculum "
                      f"max_failure {parent['env_config']['curriculum']['max_failure']} -> "
                      f"{cfg.curriculum.max_failure}, replay "
                      f"{parent['env_config']['curriculum'].get('replay')} -> "
                      f"{cfg.curriculum.replay}, reward grip_load "
                      f"{parent['env_config'].get('reward', {}).get('grip_load', 0.0)} -> "
                      f"{cfg.reward.grip_load}, reward anchor_pos_weight "
                      f"{parent['env_config'].get('reward', {}).get('anchor_pos_weight', 0.0)}"
                      f" -> {cfg.reward.anchor_pos_weight}, max_path_error "
                      f"{parent['env_config'].get('max_path_error')} -> {cfg.max_path_error}"}]
        prev = {"wall_s": parent.get("wall_s", 0.0), "env_steps": parent.get("env_steps")}
    if resume:
        cp = latest_checkpoint(out)
        if cp is None:
            raise TrainError(f"--resume: {out} has no model_*.pt checkpoint")
        runner.load(str(cp))
        if prev:
            # Episode counts in the schedule continue across resumes.
            env.curriculum.restore(prev)
            start_it = int(prev.get("iterations", 0))
    t0 = time.perf_counter()
    prev_wall = float(prev.get("wall_s", 0.0))
    # Env-steps already spent, at whatever env count they were spent with.
    prev_steps = int(prev.get("env_steps") or start_it * ppo.num_steps_per_env * envs)
    chunk = max(1, ppo.save_interval)
    done = 0
    while done < iterations:
        it_now = start_it + done
        n = min(chunk, iterations - done)
        frozen = it_now < warmup
        if frozen:
            n = min(n, warmup - it_now)
        set_actor_trainable(runner, not frozen)
        runner.learn(n)
        done += n
        if frozen and start_it + done >= warmup:
            reset_learning_rate(runner, ppo.learning_rate)
        meta = {
            "kind": kind, "base": base, "dataset": str(dataset.resolve()),
            "train_episodes": train_eps, "held_out_episodes": held,
            "iterations": start_it + done,
            "env_steps": prev_steps + done * ppo.num_steps_per_env * envs,
            "wall_s": time.perf_counter() - t0 + prev_wall,
            "curriculum_lo": env.curriculum.lo,
            "curriculum_episodes": env.curriculum.episodes,
            "curriculum_range": env.curriculum.range,
            "curriculum_schedule": env.curriculum.schedule,
            "env_config": dataclasses.asdict(cfg), "ppo": dataclasses.asdict(ppo),
            "critic_warmup_iterations": warmup,
            "schedule_changes": changes,
            "object_build": str(build.dir),
        }
        # Each checkpoint carries the record as of itself: the folder's
        # haul_run.json moves on with the run.
        runner.save(str(out / f"model_{start_it + done}.pt"),
                    infos={"haul_run": json.loads(json.dumps(meta, default=str))})
        save_run_meta(out, meta)
        log.info("%s: %d/%d iterations, mass range %s", kind, done, iterations,
                 env.curriculum.range)
    env.close()
    return meta
