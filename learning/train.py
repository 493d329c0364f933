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
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from learning.backends import check_device
from learning.carry_env import (
    LAST_ACTION_OBS,
    CarryEnv,
    CarryEnvConfig,
    CurriculumConfig,
    RewardConfig,
    env_config,
    may_train_on_several_objects,
    recorded_overrides,
    residual_scale,
)
from learning.errors import LearningError
from learning.motion import load_motions
from learning.ppo import (
    PPOConfig,
    latest_checkpoint,
    load_checkpoint,
    make_runner,
    read_checkpoint,
    reset_learning_rate,
    set_actor_trainable,
)
from learning.run_record import (
    RECORD_FILE,
    CurriculumState,
    RunRecord,
    references_fingerprint,
)
from learning.sim_backend import BackendError

log = logging.getLogger(__name__)
KINDS = ("residual", "scratch", "finetune")
#: A new run's env count and curriculum top (kg) unless asked for others.
NEW_RUN_ENVS = 32
NEW_RUN_MASS_TARGET = 5.0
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
    from datagen.dataset.reader import DatasetError, open_dataset

    try:
        docs = open_dataset(dataset, need_haul=True).haul_episodes
    except DatasetError as exc:
        raise TrainError(f"{dataset} is not a haul dataset: {exc}") from None
    idx = [d["episode_index"] for d in docs]
    if held_out == 0:
        return idx, []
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
    return read_checkpoint(tracker_checkpoint(onnx_path))["actor_state_dict"]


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


def init_from(runner, checkpoint: Path, cfg: CarryEnvConfig, kind: str) -> RunRecord:
    """Start a residual run at another run's checkpoint, its action scales
    carried over to ``cfg``'s; returns the parent's record."""
    if not Path(checkpoint).is_file():
        raise TrainError(f"--init-from {checkpoint}: no such checkpoint")
    try:
        parent = RunRecord.of_checkpoint(Path(checkpoint))
    except ValueError as exc:
        raise TrainError(f"--init-from: {exc}") from None
    if kind != "residual" or parent.kind != "residual":
        raise TrainError(f"--init-from continues a residual run with new action scales; got "
                         f"{kind} from a {parent.kind} run")
    if resolve_base(parent.env_config.get("base", "loco")) != resolve_base(cfg.base):
        raise TrainError(f"--init-from {checkpoint}: its base is {parent.env_config.get('base')},"
                         f" this run's is {cfg.base}")
    old = dataclasses.replace(cfg, **recorded_overrides(parent.env_config))
    ratio = torch.as_tensor(residual_scale(old) / residual_scale(cfg), dtype=torch.float32)
    state = read_checkpoint(checkpoint)
    for net, key, critic in ((runner.alg.actor, "actor_state_dict", False),
                             (runner.alg.critic, "critic_state_dict", True)):
        net.load_state_dict(rescaled_residual_state(state[key], ratio, critic=critic,
                                                    eps=net.obs_normalizer.eps))
    return parent


@dataclass(frozen=True)
class FixedSettings:
    """Settings fixed for a run's life (the policy's action means radians
    through them): None where not asked, so a new run takes the default and a
    resume the recorded value; a resume asked for another value is refused."""

    leg_scale: float | None = None
    waist_scale: float | None = None
    arm_scale: float | None = None
    path_boost: float | None = None  # the locomotion prior's path-correction bound (m/s)
    object_obs: bool | None = None  # the actor sees the object descriptor
    command_residual: bool | None = None  # the residual also corrects the velocity command

    def asked(self) -> dict[str, float]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclass(frozen=True)
class KeptSettings:
    """Settings a resume keeps unless asked for another (None: not asked; a
    new run then takes the default)."""

    mass_replay: float | None = None
    curriculum_failure: float | None = None
    episode_s: float | None = None  # training episode length (s)
    grip_penalty: float | None = None
    anchor_pos_weight: float | None = None
    max_path_error: float | None = None  # m; None also means no bound on a new run
    object_weights: tuple[tuple[str, float], ...] | None = None  # world shares by object
    arm_limit_cap: float | None = None  # training masses ≤ this share of the arm limit


@dataclass(frozen=True)
class TrainConfig:
    """One ``haul train residual|scratch|finetune`` call."""

    kind: str
    dataset: Path | tuple[Path, ...]  # one, or several (of one object or of several)
    out: Path
    iterations: int = 100
    # None: 32 envs and a 5-kg curriculum top for a new run, the recorded
    # ones on a resume.
    envs: int | None = None
    mass_target: float | None = None
    # "loco", a tracker's policy.onnx or its run folder; None: "loco" for a
    # new run, the recorded base on a resume.
    base: str | None = None
    resume: bool = False
    init_from: Path | None = None  # a residual checkpoint to start a new run at
    seed: int = 0
    threads: int = 2
    # "cpu": native MuJoCo on ``threads`` threads, PPO on the CPU; "cuda": MuJoCo
    # Warp worlds and PPO on the GPU. A resume may change it.
    device: str = "cpu"
    fixed: FixedSettings = field(default_factory=FixedSettings)
    kept: KeptSettings = field(default_factory=KeptSettings)
    only_object: str | None = None  # train on the datasets of this object only

    @property
    def datasets(self) -> list[Path]:
        d = self.dataset
        return [Path(x) for x in d] if isinstance(d, list | tuple) else [Path(d)]


@dataclass
class ObjectReferences:
    """One object's training references: its build, motions and where they came from."""

    name: str
    build: object
    motions: list
    datasets: list[Path]
    train_episodes: dict[str, list[int]]
    held_out: dict[str, list[int]]


def group_by_object(datasets: list[Path]) -> dict[str, tuple[object, list[Path]]]:
    """Each object's build and datasets, in the order the objects first appear; a
    dataset holding another build of an object already seen is refused (one object,
    one build)."""
    out: dict[str, tuple[object, list[Path]]] = {}
    for ds in datasets:
        build = dataset_build(ds)
        first, group = out.setdefault(build.name, (build, []))
        if Path(first.dir).name != Path(build.dir).name:
            raise TrainError(f"{ds} holds another build of {build.name} ({Path(build.dir).name})"
                             f" than {group[0]} ({Path(first.dir).name}); one object, one build")
        group.append(Path(ds))
    return out


def object_references(datasets: list[Path], *, only: str | None = None, held_out: int = 2
                      ) -> list[ObjectReferences]:
    """The training references grouped by object (in the datasets' order), or of
    object ``only``; each dataset's last ``held_out`` episodes are held out."""
    groups = group_by_object(datasets)
    if only is not None:
        if only not in groups:
            raise TrainError(f"--object {only}: no dataset holds it; the datasets hold "
                             f"{', '.join(sorted(groups))}")
        groups = {only: groups[only]}
    refs = []
    for name, (build, group) in groups.items():
        r = ObjectReferences(name, build, [], group, {}, {})
        for ds in group:
            train_eps, held = split_episodes(ds, held_out=held_out)
            r.motions += load_motions(ds, episodes=train_eps)
            key = str(ds.resolve())
            r.train_episodes[key], r.held_out[key] = train_eps, held
        refs.append(r)
    return refs


def previous_record(cfg: TrainConfig) -> RunRecord:
    """The record a run continues (an empty one for a new run), checked
    against what ``cfg`` asks of it."""
    out = Path(cfg.out)
    if out.exists() and not cfg.resume and any(out.iterdir()):
        raise TrainError(f"{out} already holds a run; pass --resume to continue it")
    if cfg.init_from is not None and cfg.resume:
        raise TrainError("--init-from starts a new run; --resume continues one: pick one")
    if not (cfg.resume and (out / RECORD_FILE).is_file()):
        return RunRecord(kind=cfg.kind)
    prev = RunRecord.load(out)
    if prev.kind != cfg.kind:
        raise TrainError(f"--resume: {out} holds a {prev.kind} run, not {cfg.kind}")
    return prev


def run_base(cfg: TrainConfig, prev: RunRecord) -> str:
    """The run's frozen base: asked, else recorded, else the locomotion prior;
    a resume cannot change it."""
    recorded = resolve_base(prev.env_config["base"]) if prev.env_config.get("base") else None
    base = resolve_base(cfg.base) if cfg.base else recorded or "loco"
    if recorded is not None and recorded != base:
        raise TrainError(f"--resume: {cfg.out} was trained on the base "
                         f"{prev.env_config['base']}, asked for {base}; a run's base cannot "
                         "change mid-run")
    return base


def carry_config(cfg: TrainConfig, prev: RunRecord, base: str) -> CarryEnvConfig:
    """The env configuration of a new or resumed run: kept settings as asked
    or recorded, the recorded action scales and limits unchanged."""
    recorded = recorded_overrides(prev.env_config)
    asked = cfg.fixed.asked()
    changed = {k: (recorded[k], v) for k, v in asked.items() if k in recorded and recorded[k] != v}
    if changed:
        raise TrainError(f"--resume: {cfg.out} was trained with {changed} (recorded, asked); "
                         "a run's action scales and its base's path_boost cannot change "
                         "mid-run")
    k, defaults = cfg.kept, CurriculumConfig()
    bound = (k.max_path_error if k.max_path_error is not None
             else prev.setting(None, "max_path_error"))
    try:
        return kind_config(cfg.kind, env_config(
            num_envs=int(prev.kept(None, "num_envs", cfg.envs, NEW_RUN_ENVS)), seed=cfg.seed, base=base, threads=cfg.threads,
            backend=cfg.device,
            episode_s=prev.kept(None, "episode_s", k.episode_s, CarryEnvConfig.episode_s),
            curriculum={
                "target_mass": prev.kept("curriculum", "target_mass", cfg.mass_target,
                                         NEW_RUN_MASS_TARGET),
                "replay": prev.kept("curriculum", "replay", k.mass_replay, defaults.replay),
                "max_failure": prev.kept("curriculum", "max_failure", k.curriculum_failure,
                                         defaults.max_failure)},
            reward={"grip_load": prev.kept("reward", "grip_load", k.grip_penalty,
                                           RewardConfig.grip_load),
                    "anchor_pos_weight": prev.kept("reward", "anchor_pos_weight",
                                                   k.anchor_pos_weight,
                                                   RewardConfig.anchor_pos_weight)},
            max_path_error=bound,
            object_weights=(k.object_weights if k.object_weights is not None else
                            tuple((str(n), float(w)) for n, w in
                                  prev.setting(None, "object_weights") or ())),
            arm_limit_cap=(k.arm_limit_cap if k.arm_limit_cap is not None
                           else prev.setting(None, "arm_limit_cap")),
            **{**asked, **recorded}))
    except ValueError as exc:
        raise TrainError(str(exc)) from None


@dataclass
class StartPoint:
    """Where a run's iterations, env-steps and wall time start counting."""

    iterations: int = 0
    env_steps: int | None = None
    wall_s: float = 0.0
    changes: list[dict] = field(default_factory=list)


def start_point(runner, env: CarryEnv, cfg: TrainConfig, env_cfg: CarryEnvConfig,
                prev: RunRecord) -> StartPoint:
    """Load what the run continues (its own latest checkpoint, or another
    run's with --init-from) and the counts it continues from."""
    start = StartPoint(changes=list(prev.schedule_changes) + prev.resume_changes(env_cfg))
    if cfg.init_from is not None:
        parent = init_from(runner, Path(cfg.init_from), env_cfg, cfg.kind)
        # The parent's iterations count in this run's budget and numbering.
        env.curriculum.restore(parent.to_dict())
        change = parent.started_from_change(
            cfg.init_from, env_cfg, recorded_overrides(dataclasses.asdict(env_cfg)),
            recorded_overrides(parent.env_config))
        return StartPoint(iterations=parent.iterations, env_steps=parent.env_steps or None,
                      wall_s=parent.wall_s, changes=list(parent.schedule_changes) + [change])
    if cfg.resume:
        cp = latest_checkpoint(Path(cfg.out))
        if cp is None:
            raise TrainError(f"--resume: {cfg.out} has no model_*.pt checkpoint")
        load_checkpoint(runner, cp)
        if prev.env_config or prev.iterations:
            # Episode counts in the schedule continue across resumes.
            env.curriculum.restore(prev.to_dict())
            start.iterations, start.env_steps = prev.iterations, prev.env_steps or None
            start.wall_s = prev.wall_s
    return start


def train(cfg: TrainConfig, *, ppo: PPOConfig | None = None) -> RunRecord:
    """Train (or continue) one Stage-3 run; returns its final record."""
    try:
        check_device(cfg.device)
    except BackendError as exc:
        raise TrainError(str(exc)) from None
    out = Path(cfg.out)
    prev = previous_record(cfg)
    refs = object_references(cfg.datasets, only=cfg.only_object)
    base = run_base(cfg, prev)
    env_cfg = carry_config(cfg, prev, base)
    if len(refs) > 1 and not may_train_on_several_objects(env_cfg):
        raise TrainError(f"the datasets hold {len(refs)} objects ({', '.join(r.name for r in refs)})"
                         ": one policy over several objects needs --object-obs, or pick one "
                         "with --object (only the blind baseline, haul train finetune, may "
                         "train on several without it)")
    out.mkdir(parents=True, exist_ok=True)
    if len(refs) > 1:
        from learning.multi_carry import objects_env

        env = objects_env([(r.name, r.motions, r.build) for r in refs], env_cfg)
    else:
        env = CarryEnv(refs[0].motions, refs[0].build, env_cfg)
    one = len(cfg.datasets) == 1
    first = refs[0]
    key = str(first.datasets[0].resolve())
    train_eps = first.train_episodes[key] if one else {
        k: v for r in refs for k, v in r.train_episodes.items()}
    held = first.held_out[key] if one else {k: v for r in refs for k, v in r.held_out.items()}
    ppo = ppo or PPOConfig(seed=cfg.seed)
    tuned = env_cfg.actor_obs == "tracker"
    warmup = FINETUNE_CRITIC_WARMUP if tuned else 0
    if tuned:
        tracker_state = tracker_actor_state(base)
        ppo = dataclasses.replace(finetune_ppo(ppo, tracker_state), learning_rate=FINETUNE_LR)
    cpu = cfg.device == "cpu"
    if cpu:
        # The simulation threads own the cores during rollouts; torch runs on one
        # thread there (HaulPPO picks the update's threads itself).
        torch.set_num_threads(1)
    runner = make_runner(env, ppo, out, zero_last_layer=(cfg.kind != "scratch" and not tuned),
                         device=cfg.device)
    if tuned and not cfg.resume:
        load_tracker_actor(runner, tracker_state)
    start = start_point(runner, env, cfg, env_cfg, prev)
    steps_per_it = ppo.num_steps_per_env * env_cfg.num_envs
    # Env-steps already spent, at whatever env count they were spent with.
    prev_steps = int(start.env_steps or start.iterations * steps_per_it)
    record = RunRecord(kind=cfg.kind, base=base, dataset=str(first.datasets[0].resolve()),
                       train_episodes=train_eps, held_out_episodes=held,
                       object_build=str(first.build.dir), env_config=dataclasses.asdict(env_cfg),
                       ppo=dataclasses.asdict(ppo), critic_warmup_iterations=warmup,
                       schedule_changes=start.changes)
    if len(refs) > 1 or len(cfg.datasets) > 1:
        record.extra["objects"] = [
            {"name": r.name, "object_build": str(r.build.dir),
             "datasets": [str(d.resolve()) for d in r.datasets], "motions": len(r.motions)}
            for r in refs]
    record.extra["references"] = {str(d.resolve()): references_fingerprint(d)
                                  for r in refs for d in r.datasets}
    if cfg.resume:
        record.schedule_changes += prev.reference_changes(record.extra["references"])
    t0 = time.perf_counter()
    done = 0
    while done < cfg.iterations:
        it_now = start.iterations + done
        n = min(max(1, ppo.save_interval), cfg.iterations - done)
        frozen = it_now < warmup
        if frozen:
            n = min(n, warmup - it_now)
        set_actor_trainable(runner, not frozen)
        runner.learn(n)
        done += n
        if frozen and start.iterations + done >= warmup:
            reset_learning_rate(runner, ppo.learning_rate)
        record.iterations = start.iterations + done
        record.env_steps = prev_steps + done * steps_per_it
        record.wall_s = time.perf_counter() - t0 + start.wall_s
        c = env.curriculum
        record.curriculum = CurriculumState(lo=c.lo, episodes=c.episodes, range=c.range,
                                            schedule=list(c.schedule))
        # Each checkpoint carries the record as of itself: the folder's
        # haul_run.json moves on with the run.
        runner.save(str(out / f"model_{record.iterations}.pt"),
                    infos={"haul_run": record.to_dict()})
        record.save(out)
        log.info("%s: %d/%d iterations, mass range %s", cfg.kind, done, cfg.iterations,
                 c.range)
    env.close()
    return record
