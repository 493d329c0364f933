"""rsl-rl's on-policy runner and PPO, with haul owning two things they do by default.

Imported only where a runner is made: rsl-rl takes seconds to import.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner


class HaulPPO(PPO):
    """rsl-rl's PPO, its update on one torch thread.

    haul runs torch's OpenMP threads passive (``OMP_WAIT_POLICY``, set by the
    CLI: spinning threads fight the simulation threads and other runs), and
    passive threads wake at every one of the update's small kernels. Measured
    on 2 cores, updates alternating between one and two threads in one run:
    the carrying policy's (256-128) 0.20 s on one thread against 0.29 s on two
    with the machine idle, 0.22 s against 0.24 s beside another training run;
    the tracker's (512-256-128) 0.40 s against 0.45-0.53 s."""

    def update(self) -> dict:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return super().update()
        finally:
            torch.set_num_threads(threads)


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
