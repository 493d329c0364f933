"""One rsl-rl VecEnv over several objects.

On the cpu backend a single ``CarryEnv`` holds every object's worlds
(``objects_env``). On MuJoCo Warp, whose worlds share one model, ``MultiCarryEnv``
puts a ``CarryEnv`` per object side by side: each object's worlds run in their own
env (their own scene: the object's hulls, grasp welds and references), and it
stacks their observations, rewards and dones in a fixed order, so one
object-conditioned policy trains on all of them at once. The mass curriculum is
shared: it raises every object's range together, judged on the episodes of all
of them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict

from learning.carry_env import (
    DECIMATION,
    GRIP_CHECK_SUBSTEPS,
    CarryEnv,
    CarryEnvConfig,
    MassCurriculum,
    object_weights,
    require_object_obs,
    split_envs,
)
from learning.sim_backend import step_together


def objects_env(objects: list[tuple[str, list, object]], cfg: CarryEnvConfig, *,
                device: str = "cpu") -> CarryEnv | MultiCarryEnv:
    """The env over several objects' worlds: on the cpu backend one ``CarryEnv``
    whose worlds simulate each object's scene (its state, observation, reward
    and base batched over all worlds); on MuJoCo Warp, whose worlds share one
    model, a ``MultiCarryEnv`` of one env per object."""
    if cfg.backend == "cpu":
        return CarryEnv(None, None, cfg, device=device, objects=objects)
    return MultiCarryEnv(objects, cfg, device=device)


class MultiCarryEnv:
    """``CarryEnv``s of different objects behind one VecEnv interface."""

    def __init__(self, objects: list[tuple[str, list, object]], cfg: CarryEnvConfig, *,
                 device: str = "cpu") -> None:
        """``objects``: (name, motions, build) per object; ``cfg.num_envs`` worlds are
        shared among them."""
        require_object_obs(cfg)
        counts = split_envs(cfg.num_envs, len(objects),
                            object_weights(cfg, [name for name, _, _ in objects]))
        self.cfg = cfg
        self.names = [name for name, _, _ in objects]
        self.curriculum = MassCurriculum(cfg.curriculum)
        self.envs: list[CarryEnv] = []
        for i, ((_, motions, build), n) in enumerate(zip(objects, counts, strict=True)):
            sub_cfg = dataclasses.replace(cfg, num_envs=n, seed=cfg.seed + 1000 * i,
                                          object_weights=())
            sub = CarryEnv(motions, build, sub_cfg, device=device)
            sub.curriculum = self.curriculum
            self.envs.append(sub)
        self.bounds = np.cumsum([0, *counts])
        first = self.envs[0]
        self.device = first.device
        self.num_envs = int(self.bounds[-1])
        self.num_actions = first.num_actions
        self.max_episode_length = first.max_episode_length
        self.obs = self._stack([e.get_observations() for e in self.envs])

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.cat([e.episode_length_buf for e in self.envs])

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        for e, lo, hi in zip(self.envs, self.bounds[:-1], self.bounds[1:], strict=True):
            e.episode_length_buf = value[lo:hi].clone()

    @property
    def ended_episodes(self) -> list[dict]:
        return [ep | {"object": name} for name, e in zip(self.names, self.envs, strict=True)
                for ep in e.ended_episodes]

    def object_of_world(self) -> list[str]:
        """Each world's object name, in the stacked order."""
        return [name for name, lo, hi in zip(self.names, self.bounds[:-1], self.bounds[1:],
                                             strict=True) for _ in range(hi - lo)]

    @staticmethod
    def _stack(obs: list[TensorDict]) -> TensorDict:
        return TensorDict({k: torch.cat([o[k] for o in obs]) for k in obs[0].keys()},
                          batch_size=[sum(o.batch_size[0] for o in obs)])

    def get_observations(self) -> TensorDict:
        return self.obs

    def step(self, actions: torch.Tensor):
        begun = [e.begin_step(actions[lo:hi]) for e, lo, hi
                 in zip(self.envs, self.bounds[:-1], self.bounds[1:], strict=True)]
        self._physics()
        outs = [e.end_step(a, prev) for e, (a, prev) in zip(self.envs, begun, strict=True)]
        self.obs = self._stack([o[0] for o in outs])
        reward = torch.cat([o[1] for o in outs])
        done = torch.cat([o[2] for o in outs])
        time_outs = torch.cat([o[3]["time_outs"] for o in outs])
        # Each figure averaged over the objects that report it (the rates appear once
        # an object has ended an episode), and each object's failure rate on its own.
        seen: dict[str, list[float]] = {}
        log: dict[str, float] = {}
        for name, o in zip(self.names, outs, strict=True):
            for k, v in o[3]["log"].items():
                seen.setdefault(k, []).append(v)
                if k == "/carry/failure_rate":
                    log[f"/carry/failure_rate/{name}"] = v
        log.update({k: float(np.mean(v)) for k, v in seen.items()})
        return self.obs, reward, done, {"time_outs": time_outs, "log": log}

    def _physics(self) -> None:
        """Every object's control step of physics: on the native backend all
        worlds in one pass of one thread pool (a few worlds of each of seven
        scenes made seven hand-offs, each waiting on its slowest world)."""
        ctrls = [e.world_checked_physics(e.applied_targets) for e in self.envs]
        if any(c is None for c in ctrls):
            for e in self.envs:
                e.physics(e.applied_targets)
            return
        step_together([e.sim for e in self.envs], ctrls, DECIMATION,
                      checks=[e._check_world for e in self.envs], every=GRIP_CHECK_SUBSTEPS)

    def close(self) -> None:
        for e in self.envs:
            e.close()

