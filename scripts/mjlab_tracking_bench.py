"""Env-steps/s of mjlab's own G1 motion-tracking task, for comparison with haul's.

Builds ``Mjlab-Tracking-Flat-Unitree-G1`` (mjlab's registry) on a motion file
(``haul dataset export DIR --format mjlab-npz`` writes one), steps it with zero
actions and prints one JSON document: envs, device, steps, env-steps/s.

    uv run python scripts/mjlab_tracking_bench.py MOTION.npz --envs 4096 --device cuda:0
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("motion", help="an mjlab motion .npz")
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--steps", type=int, default=200, help="timed env steps")
    ap.add_argument("--warmup", type=int, default=20, help="untimed env steps first")
    args = ap.parse_args()

    import mjlab.tasks  # noqa: F401  (registers the tasks)
    import torch
    from mjlab.envs import ManagerBasedRlEnv
    from mjlab.tasks.registry import load_env_cfg

    cfg = load_env_cfg("Mjlab-Tracking-Flat-Unitree-G1")
    cfg.commands["motion"].motion_file = args.motion
    cfg.scene.num_envs = args.envs
    env = ManagerBasedRlEnv(cfg=cfg, device=args.device)
    env.reset()
    act = torch.zeros(env.num_envs, env.action_manager.total_action_dim, device=env.device)
    for _ in range(args.warmup):
        env.step(act)
    if "cuda" in args.device:
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        env.step(act)
    if "cuda" in args.device:
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    print(json.dumps({"task": "Mjlab-Tracking-Flat-Unitree-G1", "envs": env.num_envs,
                      "device": args.device, "steps": args.steps, "wall_s": wall,
                      "env_steps_per_s": args.steps * env.num_envs / wall}))
    env.close()


if __name__ == "__main__":
    main()
