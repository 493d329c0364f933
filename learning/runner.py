"""rsl-rl's on-policy runner and PPO, with haul owning two things they do by default.

Imported only where a runner is made: rsl-rl takes seconds to import.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner

from datagen.machine import usable_cores

#: Minibatch size (samples) from which the update runs on every core. Measured
#: on 2 cores, the carrying policy's update (256-128, 5 epochs x 4 minibatches)
#: on one thread against two: 0.24 s against 0.27 s at 384 samples a minibatch
#: (32 envs x 48 steps), 0.27 against 0.24 at 504 (42 envs), 0.34 against 0.27
#: at 768 and 0.68 against 0.50 at 1,536. The crossover lies between 384 and 504.
WIDE_UPDATE_SAMPLES = 448


def update_threads(minibatch: int, *, cores: int) -> int:
    """Torch threads for a PPO update of ``minibatch`` samples a minibatch: one
    for small minibatches, whose kernels are too short to pay for waking a
    second thread, every core from ``WIDE_UPDATE_SAMPLES`` up."""
    return max(1, cores) if minibatch >= WIDE_UPDATE_SAMPLES else 1


class HaulPPO(PPO):
    """rsl-rl's PPO, its update on as many torch threads as pay (``update_threads``).

    haul runs torch's OpenMP threads passive (``OMP_WAIT_POLICY``, set by the
    CLI: spinning threads fight the simulation threads and other runs), and
    passive threads wake at every one of the update's kernels. At the default
    env counts' minibatches (384 samples) one thread is faster: the carrying
    policy's update 0.20 s on one thread against 0.29 s on two with the
    machine idle, 0.22 s against 0.24 s beside another training run; the
    tracker's (512-256-128) 0.40 s against 0.45-0.53 s. The simulation threads
    sleep during the update, so a large minibatch takes every core."""

    def minibatch_samples(self) -> int:
        st = self.storage
        return st.num_envs * st.num_transitions_per_env // self.num_mini_batches

    def update(self) -> dict:
        threads = torch.get_num_threads()
        torch.set_num_threads(update_threads(self.minibatch_samples(), cores=usable_cores()))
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
