"""Where Stage-3 training time goes: wall-clock parts of whole PPO iterations.

``instrument`` wraps the methods of one carrying env (or each env of a
``MultiCarryEnv``) and of its runner's PPO that do one job each, on those
instances only, with a timer that charges every part its own time (a part
called inside another is taken out of the outer one). The simulation threads
run inside ``physics``; what is not in any part is the runner's own
bookkeeping (``other``). Shares are of the timed iterations' wall time.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

#: Part name → (owner, method) wrapped on an env: "sim" is its backend,
#: "prior" its locomotion prior, "loco" the prior's ONNX policy. On the native
#: backend the grip checks run on the simulation threads between physics steps,
#: so their time is in ``physics``; the separate part is other backends' checks.
ENV_PARTS: tuple[tuple[str, str, str], ...] = (
    ("physics", "sim", "step"),
    ("grip checks (weld wrenches)", "env", "_check_grip"),
    ("locomotion-prior inference (onnxruntime)", "loco", "infer"),
    ("locomotion-prior command and observation", "prior", "targets"),
    ("state gather and reference frames", "env", "_observe_state"),
    ("observation terms", "env", "_observe"),
    ("reward and termination terms", "env", "_score"),
    ("resets", "env", "_reset"),
    ("env step bookkeeping", "env", "step"),
)
#: The same for the runner's PPO (``runner.alg``).
RUNNER_PARTS: tuple[tuple[str, str], ...] = (
    ("residual policy inference", "act"),
    ("rollout storage", "process_env_step"),
    ("returns", "compute_returns"),
    ("PPO update", "update"),
)


class PartTimer:
    """Exclusive wall time per named part, parts nested through a stack."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list[float]] = []  # [start, time of finished children]

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        frame = [time.perf_counter(), 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            spent = time.perf_counter() - frame[0]
            self.seconds[name] = self.seconds.get(name, 0.0) + spent - frame[1]
            if self._stack:
                self._stack[-1][1] += spent

    def wrap(self, obj: object, method: str, name: str) -> None:
        """Time ``obj.method`` as part ``name`` (on this instance only)."""
        fn: Callable = getattr(obj, method)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            with self.part(name):
                return fn(*args, **kwargs)

        setattr(obj, method, timed)

    def shares(self, total_s: float) -> dict[str, float]:
        """Each part's share of ``total_s``, largest first, the untimed rest as
        ``other``, and ``total_s`` itself."""
        out = {k: v / total_s for k, v in sorted(self.seconds.items(), key=lambda kv: -kv[1])}
        out["other"] = max(0.0, 1.0 - sum(out.values()))
        out["total_s"] = total_s
        return out


def instrument(env, runner) -> PartTimer:
    """A timer over the parts of ``env`` (a ``CarryEnv`` or ``MultiCarryEnv``) and
    ``runner`` (rsl-rl's, on that env)."""
    timer = PartTimer()
    subs = getattr(env, "envs", None)
    if subs is not None:
        timer.wrap(env, "step", "stacking the objects' envs")
        # All objects' worlds step in one pass there, not in each backend's step.
        timer.wrap(env, "_physics", "physics")
    for sub in subs or [env]:
        owners = {"env": sub, "sim": sub.sim, "prior": sub.prior, "loco": sub.prior.loco}
        for name, owner, method in ENV_PARTS:
            timer.wrap(owners[owner], method, name)
    for name, method in RUNNER_PARTS:
        timer.wrap(runner.alg, method, name)
    return timer


def profile_iterations(env, runner, iterations: int) -> dict[str, float]:
    """Run ``iterations`` PPO iterations with ``instrument``'s timer and return
    each part's share of their wall time (``PartTimer.shares``)."""
    timer = instrument(env, runner)
    t0 = time.perf_counter()
    runner.learn(iterations)
    return timer.shares(time.perf_counter() - t0)
