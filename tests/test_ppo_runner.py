"""haul's rsl-rl runner: its config from mjlab's classes, its saves and threads."""

from __future__ import annotations

import inspect
import pprint
from unittest import mock

import torch

from datagen.machine import usable_cores
from learning.ppo import PPOConfig, runner_cfg


def hand_written_cfg(cfg: PPOConfig) -> dict:
    """The runner config as haul wrote it by hand before mjlab's classes built it."""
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
        "critic": dict(model),
        "algorithm": {
            "class_name": "PPO", "num_learning_epochs": cfg.num_learning_epochs,
            "num_mini_batches": cfg.num_mini_batches, "learning_rate": cfg.learning_rate,
            "schedule": "adaptive", "gamma": cfg.gamma, "lam": cfg.lam,
            "entropy_coef": cfg.entropy_coef, "desired_kl": cfg.desired_kl,
            "max_grad_norm": 1.0, "value_loss_coef": 1.0, "use_clipped_value_loss": True,
            "clip_param": cfg.clip_param,
        },
    }


# PPO options mjlab's algorithm config states explicitly that the hand-written
# dict left at rsl-rl's defaults.
EXPLICIT_DEFAULTS = {"normalize_advantage_per_mini_batch": False, "optimizer": "adam",
                     "share_cnn_encoders": False}


def test_runner_cfg_from_mjlab_classes_keeps_every_value():
    from rsl_rl.algorithms import PPO

    for cfg in (PPOConfig(), PPOConfig(num_steps_per_env=24, learning_rate=1e-3,
                                       desired_kl=0.02, num_learning_epochs=3,
                                       num_mini_batches=2, gamma=0.98, lam=0.9,
                                       entropy_coef=0.01, clip_param=0.3, init_std=0.5,
                                       hidden_dims=(512, 256, 128), save_interval=50,
                                       seed=7)):
        new, old = runner_cfg(cfg), hand_written_cfg(cfg)
        print("mjlab-built:", pprint.pformat(new), "hand-written:", pprint.pformat(old),
              sep="\n")
        assert new["algorithm"].pop("class_name") == "learning.runner:HaulPPO"
        old["algorithm"].pop("class_name")
        for k, v in EXPLICIT_DEFAULTS.items():
            assert new["algorithm"].pop(k) == v
        assert new == old
    defaults = inspect.signature(PPO.__init__).parameters
    assert defaults["normalize_advantage_per_mini_batch"].default is False
    assert defaults["optimizer"].default == "adam"


def test_update_threads_widen_at_large_minibatches():
    from learning.runner import WIDE_UPDATE_SAMPLES, update_threads

    assert update_threads(384, cores=2) == 1  # the default env counts' minibatches
    assert update_threads(WIDE_UPDATE_SAMPLES - 1, cores=16) == 1
    assert update_threads(WIDE_UPDATE_SAMPLES, cores=2) == 2
    assert update_threads(1536, cores=16) == 16
    assert update_threads(1536, cores=0) == 1


def test_runner_leaves_checkpoints_to_haul_and_picks_its_update_threads(short_dataset,
                                                                       tmp_path, monkeypatch):
    from rsl_rl.algorithms import PPO

    from learning.motion import load_motions
    from learning.ppo import make_runner
    from learning.runner import HaulPPO
    from learning.track_env import TrackEnv, track_config

    env = TrackEnv(load_motions(short_dataset, episodes=[0]), track_config(num_envs=2,
                                                                           threads=1))
    cfg = PPOConfig(num_steps_per_env=4, num_mini_batches=1, save_interval=1,
                    hidden_dims=(16,))
    log_dir = tmp_path / "run"
    runner = make_runner(env, cfg, log_dir, zero_last_layer=False)
    assert isinstance(runner.alg, HaulPPO)
    seen = []
    update = PPO.update

    def spy(self):
        seen.append(torch.get_num_threads())
        return update(self)

    torch.set_num_threads(2)
    try:
        from learning import runner as runner_module

        with mock.patch.object(PPO, "update", spy):
            runner.learn(2)
            # Each update ran on one thread and gave the caller its thread count back.
            assert seen == [1, 1]
            assert torch.get_num_threads() == 2
            # A minibatch past the threshold (8 samples here) takes every core.
            assert runner.alg.minibatch_samples() == 8
            monkeypatch.setattr(runner_module, "WIDE_UPDATE_SAMPLES", 8)
            runner.learn(1)
        assert seen[2:] == [usable_cores()]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
        env.close()
    # rsl-rl saves every save_interval and at the end of learn(); haul's runner does not.
    assert not list(log_dir.glob("model_*.pt"))
    runner.save(str(log_dir / "model_2.pt"))
    assert (log_dir / "model_2.pt").is_file()
    assert torch.load(log_dir / "model_2.pt", weights_only=False)["iter"] == 1
