"""LeRobot's own training entry point (``lerobot-train``) on a local haul dataset, offline."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

LOSS = re.compile(r"step:(\d+) .*? loss:([0-9.eE+-]+|nan|inf)")


def _lerobot_train(dataset: Path, out: Path, *args: str, steps: int) -> list[float]:
    """Run ``lerobot-train`` from the folder with the Hub unreachable by
    configuration; the logged loss of every step."""
    exe = Path(sys.executable).with_name("lerobot-train")
    env = os.environ | {"HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(out.parent / "home"),
                        "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    cmd = [str(exe), "--dataset.repo_id=haul/short", f"--dataset.root={dataset}",
           "--policy.device=cpu", "--policy.push_to_hub=false", f"--steps={steps}",
           "--batch_size=4", "--num_workers=0", "--log_freq=1", f"--save_freq={steps}",
           f"--output_dir={out}", "--wandb.enable=false", "--seed=0", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    losses = {int(s): float(v) for s, v in LOSS.findall(log)}
    assert sorted(losses) == list(range(1, steps + 1)), log[-3000:]
    return [losses[k] for k in sorted(losses)]


def test_lerobot_train_act_on_a_haul_dataset_and_the_policy_acts(short_dataset, tmp_path):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.modeling_act import ACTPolicy

    out = tmp_path / "act"
    losses = _lerobot_train(
        short_dataset, out, "--policy.type=act", "--policy.chunk_size=10",
        "--policy.n_action_steps=10", "--policy.dim_model=64", "--policy.dim_feedforward=128",
        "--policy.n_heads=2", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
        "--policy.optimizer_lr=1e-3", steps=10)
    assert all(math.isfinite(v) for v in losses)
    # Ten steps at a high learning rate already bring the loss down (68 → 8.5
    # measured on two default-recipe episodes).
    assert sum(losses[-3:]) < 0.5 * sum(losses[:3]), losses
    model = out / "checkpoints" / f"{10:06d}" / "pretrained_model"
    policy = ACTPolicy.from_pretrained(model)
    # ACT reads the robot's own state and the object's (environment_state).
    assert set(policy.config.input_features) >= {"observation.state",
                                                 "observation.environment_state"}
    assert policy.config.env_state_feature.shape == (14,)
    frame = LeRobotDataset("haul/short", root=short_dataset)[0]
    batch = {k: v[None] for k, v in frame.items() if isinstance(v, torch.Tensor)}
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model))
    with torch.no_grad():
        action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, 29) and torch.isfinite(action).all()


@pytest.mark.slow
def test_lerobot_train_diffusion_on_a_haul_dataset(short_dataset, tmp_path):
    losses = _lerobot_train(
        short_dataset, tmp_path / "diffusion", "--policy.type=diffusion",
        "--policy.down_dims=[32,64]", "--policy.horizon=16", "--policy.n_action_steps=8",
        steps=3)
    assert all(math.isfinite(v) for v in losses)
