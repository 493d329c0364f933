"""PPO through rsl-rl: the runner configuration, checkpoints and resume."""

from __future__ import annotations

import copy
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PPOConfig:
    num_steps_per_env: int = 48
    learning_rate: float = 5e-4
    desired_kl: float = 0.01
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.003
    clip_param: float = 0.2
    init_std: float = 0.3
    hidden_dims: tuple[int, ...] = (256, 128)
    save_interval: int = 10
    seed: int = 0


def runner_cfg(cfg: PPOConfig) -> dict:
    model = {"class_name": "MLPModel", "hidden_dims": list(cfg.hidden_dims),
             "activation": "elu", "obs_normalization": True}
    actor = dict(model, distribution_cfg={"class_name": "GaussianDistribution",
                                          "init_std": cfg.init_std, "std_type": "scalar"})
    return {
        "seed": cfg.seed,
        "num_steps_per_env": cfg.num_steps_per_env,
        "save_interval": cfg.save_interval,
        "obs_groups": {"actor": ["actor"], "critic": ["critic"]},
        "logger": "tensorboard",
        "multi_gpu": None,
        "actor": actor,
        "critic": copy.deepcopy(model),
        "algorithm": {
            "class_name": "PPO", "num_learning_epochs": cfg.num_learning_epochs,
            "num_mini_batches": cfg.num_mini_batches, "learning_rate": cfg.learning_rate,
            "schedule": "adaptive", "gamma": cfg.gamma, "lam": cfg.lam,
            "entropy_coef": cfg.entropy_coef, "desired_kl": cfg.desired_kl,
            "max_grad_norm": 1.0, "value_loss_coef": 1.0, "use_clipped_value_loss": True,
            "clip_param": cfg.clip_param,
        },
    }


def make_runner(env, cfg: PPOConfig, log_dir: Path, *, zero_last_layer: bool,
                device: str = "cpu"):
    from rsl_rl.runners import OnPolicyRunner

    runner = OnPolicyRunner(env, runner_cfg(cfg), log_dir=str(log_dir), device=device)
    if zero_last_layer:
        zero_actor_output(runner)
    return runner


def actor_module(runner) -> torch.nn.Module:
    return runner.alg.actor


def zero_actor_output(runner) -> None:
    """Zero the actor's last linear layer so a residual starts exactly at its base."""
    last = [m for m in actor_module(runner).modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()


def set_actor_trainable(runner, trainable: bool) -> None:
    """Freeze or free the actor (critic warm-up in front of a pretrained actor)."""
    for p in actor_module(runner).parameters():
        p.requires_grad_(trainable)


def reset_learning_rate(runner, lr: float) -> None:
    """Restart the adaptive schedule at ``lr``: with a frozen actor the KL is zero
    and the schedule has raised the rate every update."""
    runner.alg.learning_rate = lr
    for g in runner.alg.optimizer.param_groups:
        g["lr"] = lr


def learn(runner, iterations: int) -> None:
    """``runner.learn`` without rsl-rl's own checkpoint saves: haul saves
    model_<iterations>.pt itself. rsl-rl numbers its files by its own counter,
    which lags haul's after a resume or ``--init-from``, so its saves landed on
    the names of earlier haul checkpoints and overwrote them with later weights
    (until session 5, when only new names were cleaned up)."""
    runner.save = lambda *args, **kwargs: None
    try:
        runner.learn(iterations)
    finally:
        del runner.save  # the class's own save again


def save_run_meta(run_dir: Path, meta: dict) -> None:
    (run_dir / "haul_run.json").write_text(json.dumps(meta, indent=2, default=str))


def run_record(checkpoint: Path) -> dict:
    """The haul_run.json record as of ``checkpoint``: the copy saved inside it
    (runs since session 5), else the run folder's, which is the latest."""
    checkpoint = Path(checkpoint)
    infos = torch.load(checkpoint, weights_only=False, map_location="cpu").get("infos") or {}
    if "haul_run" in infos:
        return infos["haul_run"]
    path = checkpoint.parent / "haul_run.json"
    if not path.is_file():
        raise ValueError(f"{checkpoint} holds no run record and {path} does not exist")
    return json.loads(path.read_text())


def latest_checkpoint(run_dir: Path) -> Path | None:
    cps = sorted(run_dir.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    return cps[-1] if cps else None


def update_with_threads(runner, threads: int) -> None:
    """Run PPO's update on ``threads`` torch threads and the rollout on one.

    During the rollout the simulation threads own the cores and a torch pool
    only contends with them; during the update the simulation is idle and the
    backward passes of two 512-256-128 MLPs are the whole cost (measured on 2
    cores: 0.30 s an iteration on two threads, 0.54 s on one)."""
    import functools

    update = runner.alg.update

    @functools.wraps(update)
    def threaded_update(*args, **kwargs):
        torch.set_num_threads(threads)
        try:
            return update(*args, **kwargs)
        finally:
            torch.set_num_threads(1)

    runner.alg.update = threaded_update
