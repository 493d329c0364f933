"""PPO through rsl-rl: the runner configuration, checkpoints and resume."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import pickle
import sys
import types
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from learning.errors import LearningError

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


@functools.cache
def mjlab_rl_config() -> types.ModuleType:
    """mjlab's rsl-rl configuration dataclasses (``mjlab/rl/config.py``).

    The module is plain dataclasses, but importing it through its package
    imports all of mjlab and MuJoCo Warp (≈ 13 s here), so it is loaded from its
    file on its own."""
    if "mjlab.rl.config" in sys.modules:
        return sys.modules["mjlab.rl.config"]
    spec = importlib.util.find_spec("mjlab")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("mjlab is not installed; haul's rsl-rl config needs it")
    path = Path(next(iter(spec.submodule_search_locations))) / "rl" / "config.py"
    name = "haul_mjlab_rl_config"
    mspec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(mspec)
    sys.modules[name] = module
    mspec.loader.exec_module(module)
    return module


def runner_config(cfg: PPOConfig):
    """haul's PPO recipe as mjlab's ``RslRlOnPolicyRunnerCfg``."""
    rl = mjlab_rl_config()
    model = {"hidden_dims": tuple(cfg.hidden_dims), "activation": "elu",
             "obs_normalization": True}
    return rl.RslRlOnPolicyRunnerCfg(
        seed=cfg.seed,
        num_steps_per_env=cfg.num_steps_per_env,
        save_interval=cfg.save_interval,
        obs_groups={"actor": ("actor",), "critic": ("critic",)},
        logger="tensorboard",
        actor=rl.RslRlModelCfg(**model, distribution_cfg={
            "class_name": "GaussianDistribution", "init_std": cfg.init_std,
            "std_type": "scalar"}),
        critic=rl.RslRlModelCfg(**model),
        algorithm=rl.RslRlPpoAlgorithmCfg(
            class_name="learning.runner:HaulPPO",
            num_learning_epochs=cfg.num_learning_epochs,
            num_mini_batches=cfg.num_mini_batches,
            learning_rate=cfg.learning_rate,
            schedule="adaptive",
            gamma=cfg.gamma,
            lam=cfg.lam,
            entropy_coef=cfg.entropy_coef,
            desired_kl=cfg.desired_kl,
            max_grad_norm=1.0,
            value_loss_coef=1.0,
            use_clipped_value_loss=True,
            clip_param=cfg.clip_param,
        ),
    )


# The keys of mjlab's runner config that rsl-rl's OnPolicyRunner reads; the
# rest (experiment and run names, resume, wandb, action clipping) are read by
# mjlab's own train and play scripts.
RSL_RL_RUNNER_KEYS = ("seed", "num_steps_per_env", "save_interval", "obs_groups", "logger",
                      "actor", "critic", "algorithm")


def runner_cfg(cfg: PPOConfig) -> dict:
    """The ``train_cfg`` dict rsl-rl's runner takes, from :func:`runner_config`."""
    full = _lists(dataclasses.asdict(runner_config(cfg)))
    out = {k: full[k] for k in RSL_RL_RUNNER_KEYS}
    out["multi_gpu"] = None
    for key in ("actor", "critic"):
        # rsl-rl's MLPModel takes no CNN or RNN options, and no distribution
        # for a deterministic output (as mjlab's runner strips them).
        m = out[key]
        for opt in ("cnn_cfg", "distribution_cfg"):
            if m[opt] is None:
                del m[opt]
        if m["rnn_type"] is None:
            for opt in ("rnn_type", "rnn_hidden_dim", "rnn_num_layers"):
                del m[opt]
    return out


def _lists(x):
    """Tuples as lists, in nested dicts, as rsl-rl's configs are written."""
    if isinstance(x, dict):
        return {k: _lists(v) for k, v in x.items()}
    if isinstance(x, tuple | list):
        return [_lists(v) for v in x]
    return x


def make_runner(env, cfg: PPOConfig, log_dir: Path, *, zero_last_layer: bool,
                device: str = "cpu"):
    """A :class:`learning.runner.HaulRunner` on ``env`` with haul's config."""
    from learning.runner import HaulRunner

    runner = HaulRunner(env, runner_cfg(cfg), log_dir=str(log_dir), device=device)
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




def latest_checkpoint(run_dir: Path) -> Path | None:
    cps = sorted(run_dir.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    return cps[-1] if cps else None


class CheckpointError(LearningError):
    """A checkpoint file that cannot be read as one."""


#: What torch raises on a file that is not a checkpoint it wrote (truncated,
#: another format, text).
_UNREADABLE = (RuntimeError, ValueError, EOFError, OSError, pickle.UnpicklingError,
               zipfile.BadZipFile)


def _unreadable(path: Path, exc: BaseException) -> CheckpointError:
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return CheckpointError(f"checkpoint {path} is not a readable PyTorch checkpoint "
                           f"(truncated, or not one: {first})")


def read_checkpoint(path: Path) -> dict:
    """``torch.load`` of a checkpoint, a clear error for a file that is not one."""
    try:
        doc = torch.load(path, weights_only=False, map_location="cpu")
    except _UNREADABLE as exc:
        raise _unreadable(Path(path), exc) from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(doc).__name__}, not a "
                              "training checkpoint's dictionary")
    return doc


def load_checkpoint(runner, path: Path) -> None:
    """``runner.load(path)``, a clear error for a file that is not a checkpoint
    of this runner's networks."""
    try:
        runner.load(str(path))
    except KeyError as exc:
        raise CheckpointError(f"checkpoint {path} does not hold this run's networks "
                              f"(no {exc} in it)") from None
    except _UNREADABLE as exc:
        raise _unreadable(Path(path), exc) from None
