"""The ``haul`` command line.

This entry module is the one place allowed to reach ``learning`` and ``web``,
and only inside the subcommands that need them, so ``haul generate`` never pays
for importing a trainer or a web server.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("haul")

_PENDING = {
    "dataset": "issue 5 (dataset tools)",
    "view": "issue 6 (viewer)",
    "train": "issue 7 (the Stage-2 base tracker)",
    "bench": "issue 7 (the training benchmark)",
}


class CliError(Exception):
    """A bad command-line input; printed as one sentence, exit code 2."""


def _emit_json(doc: object) -> None:
    from datagen.dataset_io import json_default

    sys.stdout.write(json.dumps(doc, indent=2, default=json_default) + "\n")


def _pending(args: argparse.Namespace) -> int:
    sys.stderr.write(
        f"haul {args.command}: not implemented yet; it arrives with {_PENDING[args.command]}.\n"
    )
    return 2


# -- rig ---------------------------------------------------------------------
def _cmd_rig_walk(args: argparse.Namespace) -> int:
    from datagen.policy_config import PolicyConfigError
    from datagen.walk import bare_step_rate, simulate_walk

    try:
        result = simulate_walk(
            (args.vx, args.vy, args.yaw_rate),
            seconds=args.seconds,
            arms=args.arms,
            policy=args.policy,
            closed_loop=not args.open_loop,
        )
    except PolicyConfigError as exc:
        raise CliError(str(exc)) from exc
    doc = result.to_dict()
    bare = bare_step_rate()
    physics_steps = result.seconds / 0.005
    doc["bare_mj_step_per_s"] = bare
    doc["loop_physics_steps_per_s"] = physics_steps / result.wall_s if result.wall_s else None
    doc["loop_cost_vs_bare"] = (bare / doc["loop_physics_steps_per_s"]
                                if doc["loop_physics_steps_per_s"] else None)
    if args.json:
        _emit_json(doc)
    else:
        print(
            f"walked {result.distance:.2f} m in {result.seconds:.1f} s "
            f"(mean {result.mean_speed:.2f} m/s on a {args.vx:.2f} m/s command), "
            f"heading drift {result.heading_drift:.3f} rad, "
            f"min pelvis height {result.min_pelvis_height:.3f} m, "
            f"{'FELL' if result.fell else 'no fall'}; "
            f"{result.real_time_factor:.1f}x real time "
            f"(loop cost {doc['loop_cost_vs_bare']:.2f}x bare mj_step at {bare:.0f} steps/s)"
        )
    return 1 if result.fell else 0


def _add_rig(sub) -> None:
    rig = sub.add_parser("rig", help="the G1 rig on its own (walk under the locomotion policy)")
    rsub = rig.add_subparsers(dest="rig_command", required=True)
    walk = rsub.add_parser("walk", help="walk on a velocity command and report how it went")
    walk.add_argument("--vx", type=float, default=0.5, help="forward speed command (m/s)")
    walk.add_argument("--vy", type=float, default=0.0, help="lateral speed command (m/s)")
    walk.add_argument("--yaw-rate", type=float, default=0.0, help="yaw rate command (rad/s)")
    walk.add_argument("--seconds", type=float, default=20.0)
    walk.add_argument("--arms", choices=("default", "carry"), default="default",
                      help="carry: hold a fixed forward carrying pose, arms masked from the policy")
    walk.add_argument("--policy", default="ppo",
                      help="ppo, fastsac, or a path to an .onnx or policy .toml")
    walk.add_argument("--open-loop", action="store_true",
                      help="send the command to the policy as is (no speed/heading feedback)")
    walk.add_argument("--json", action="store_true")
    walk.set_defaults(func=_cmd_rig_walk)


def _add_objects(sub) -> None:
    from objects.cli import register

    register(sub)


def _run_generate(recipe, *, out, episodes, workers, ray, seed, resume, json_out):
    from datagen.generate import GenerateError, generate
    from datagen.recipe import RECIPES_DIR

    out_dir = Path(out) if out else RECIPES_DIR / recipe.name
    try:
        summary = generate(recipe, out=out_dir, episodes=episodes, workers=workers,
                           ray_address=ray, seed=seed, resume=resume, progress=not json_out)
    except GenerateError as exc:
        raise CliError(str(exc)) from exc
    return summary


def _cmd_generate(args: argparse.Namespace) -> int:
    from datagen.recipe import RecipeError, load_recipe

    try:
        recipe = load_recipe(args.recipe)
    except RecipeError as exc:
        raise CliError(str(exc)) from exc
    summary = _run_generate(recipe, out=args.out, episodes=args.episodes, workers=args.workers,
                            ray=args.ray, seed=args.seed, resume=args.resume,
                            json_out=args.json)
    if args.json:
        _emit_json(summary.to_dict())
    else:
        print(summary.text())
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """The default recipe, small: build the object, generate, check it loads."""
    import dataclasses
    import shutil
    import time

    from datagen.generate import work_dir
    from datagen.recipe import load_recipe

    t0 = time.perf_counter()
    recipe = load_recipe(None)
    recipe = dataclasses.replace(
        recipe, name=f"{recipe.name}_demo",
        path=dataclasses.replace(recipe.path, random=dataclasses.replace(
            recipe.path.random, duration=(12.0, 18.0))),
    )
    out = Path(args.out) if args.out else Path("datasets") / recipe.name
    for p in (out, work_dir(out.resolve())):
        if p.exists():
            shutil.rmtree(p)
    summary = _run_generate(recipe, out=out, episodes=args.episodes, workers=args.workers,
                            ray=None, seed=None, resume=False, json_out=False)
    from datagen.lerobot_writer import quiet_lerobot

    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"haul/{recipe.name}", root=out)
    print(summary.text())
    print(f"  loaded with LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames, "
          f"{len(ds.features)} features; demo took {time.perf_counter() - t0:.0f} s")
    return 0


def _add_generate(sub) -> None:
    g = sub.add_parser("generate", help="generate Stage-1 demonstrations from a recipe")
    g.add_argument("recipe", nargs="?", help="recipe TOML (default datasets/scaffold_frame_carry"
                   ".toml)")
    g.add_argument("--episodes", type=int, help="accepted episodes wanted (recipe's by default)")
    g.add_argument("--out", help="dataset folder (default datasets/<recipe name>)")
    g.add_argument("--workers", type=int, default=1, help="local worker processes")
    g.add_argument("--ray", metavar="ADDRESS", help="run episodes as tasks on a Ray cluster")
    g.add_argument("--seed", type=int, help="override the recipe's seed")
    g.add_argument("--resume", action="store_true", help="continue a killed or shorter run")
    g.add_argument("--json", action="store_true", help="print the summary as JSON")
    g.set_defaults(func=_cmd_generate)
    d = sub.add_parser("demo", help="the default recipe end to end, small (about a minute)")
    d.add_argument("--episodes", type=int, default=2)
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--out")
    d.set_defaults(func=_cmd_demo)


def _add_pending(sub) -> None:
    t = sub.add_parser("train", help="train base|residual|scratch|finetune policies")
    t.add_argument("kind", choices=("base", "residual", "scratch", "finetune"))
    t.add_argument("--dataset", required=True, help="haul dataset of reference motions")
    t.add_argument("--base", default="loco", help="frozen base: loco (the locomotion prior)")
    t.add_argument("--mass-target", type=float, default=5.0, help="curriculum's final mass (kg)")
    t.add_argument("--envs", type=int, default=32)
    t.add_argument("--iterations", type=int, default=100)
    t.add_argument("--out", help="run folder (default runs/<kind>)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("eval", help="evaluate a checkpoint at several masses")
    e.add_argument("checkpoint", help="a model_*.pt of a haul run, or 'base' for the base alone")
    e.add_argument("--dataset", required=True)
    e.add_argument("--masses", default="1,3,5",
                   help="comma list, or a range lo:hi:step for the breaking mass")
    e.add_argument("--episodes", type=int, default=4, help="trials per mass")
    e.add_argument("--seconds", type=float, default=120.0, help="longest trial")
    e.add_argument("--out", help="folder for results.json, table.md and figure.png")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_cmd_eval)
    b = sub.add_parser("bench", help="measure datagen or training throughput")
    b.add_argument("what", choices=("datagen", "train"))
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench)


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "train":
        return _pending(args)
    from datagen.bench import bench_datagen

    doc = bench_datagen(workers=args.workers)
    if args.json:
        _emit_json(doc)
    else:
        for k, v in doc.items():
            print(f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: {v}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    if args.kind == "base":
        return _pending(args)
    if args.device != "cpu":
        raise CliError("Stage-3 training runs on the CPU backend only for now; use --device cpu")
    from learning.train import TrainError, train

    out = Path(args.out) if args.out else Path("runs") / args.kind
    try:
        meta = train(args.kind, dataset=Path(args.dataset), out=out,
                     iterations=args.iterations, envs=args.envs,
                     mass_target=args.mass_target, base=args.base, resume=args.resume,
                     seed=args.seed)
    except TrainError as exc:
        raise CliError(str(exc)) from exc
    print(f"haul train {args.kind}: {meta['iterations']} iterations, {meta['env_steps']} "
          f"env-steps, {meta['wall_s']:.0f} s; curriculum at {meta['curriculum_range']} kg; "
          f"run in {out}")
    return 0


def _parse_masses(text: str) -> list[float]:
    try:
        if ":" in text:
            lo, hi, step = (float(x) for x in text.split(":"))
            import numpy as np

            return [round(float(m), 3) for m in np.arange(lo, hi + step / 2, step)]
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise CliError(f"--masses {text!r} must be a comma list (1,3,5) or lo:hi:step") from exc


def _cmd_eval(args: argparse.Namespace) -> int:
    from learning.evaluate import as_json, evaluate, figure, strip, table
    from learning.train import TrainError

    masses = _parse_masses(args.masses)
    cp = None if args.checkpoint == "base" else Path(args.checkpoint)
    if cp is not None and not cp.is_file():
        raise CliError(f"checkpoint {cp} does not exist")
    try:
        res = evaluate(cp, dataset=Path(args.dataset), masses=masses, episodes=args.episodes,
                       max_s=args.seconds)
    except TrainError as exc:
        raise CliError(str(exc)) from exc
    out = Path(args.out) if args.out else (cp.parent / "eval" if cp else Path("runs/base_eval"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(as_json(res))
    (out / "table.md").write_text(table([res]) + "\n")
    figure([res], out / "figure.png")
    if args.json:
        _emit_json(strip(res))
    else:
        print(table([res]))
        print(f"results in {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="haul",
        description="Synthetic Unitree G1 loco-manipulation demonstrations of carrying "
        "construction objects, as LeRobot datasets, with the policies that carry them.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_objects(sub)
    _add_generate(sub)
    from datagen.dataset_cli import register as _reg

    _reg(sub)
    _add_pending(sub)
    from web.cli import register as _reg_view

    _reg_view(sub)
    _add_rig(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except CliError as exc:
        sys.stderr.write(f"haul: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("haul: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
