"""rsl-rl's on-policy runner and PPO, with haul owning two things they do by default.

Imported only where a runner is made: rsl-rl takes seconds to import.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner


class HaulPPO(PPO):
    """rsl-rl's PPO, its update on ``update_threads`` torch threads when set.

    During the rollout the simulation threads own the cores and a torch pool
    only contends with them; during the update the simulation is idle and the
    backward passes are the whole cost (measured on 2 cores: 0.30 s an
    iteration on two threads, 0.54 s on one). After the update torch goes back
    to one thread for the next rollout."""

    update_threads: int | None = None

    def update(self) -> dict:
        if self.update_threads is None:
            return super().update()
        torch.set_num_threads(self.update_threads)
        try:
            return super().update()
        finally:
            torch.set_num_threads(1)


class HaulRunner(OnPolicyRunner):
    """rsl-rl's runner without its own checkpoint saves inside :meth:`learn`.

    haul saves ``model_<iteration>.pt`` itself, numbered by its own iteration
    count. rsl-rl numbers its files by its own counter, which lags haul's after
    a resume or ``--init-from``, so its saves would land on the names of
    earlier haul checkpoints and overwrite them with later weights. A
    :meth:`save` called from outside :meth:`learn` saves as usual."""

    _learning = False

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        self._learning = True
        try:
            super().learn(num_learning_iterations, init_at_random_ep_len)
        finally:
            self._learning = False

    def save(self, path: str, infos: dict | None = None) -> None:
        if self._learning:
            return
        super().save(path, infos)
