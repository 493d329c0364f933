"""The ``haul`` command line.

This entry module is the one place allowed to reach ``learning`` and ``web``,
and only inside the subcommands that need them, so ``haul generate`` never pays
for importing a trainer or a web server.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import re
import sys
from pathlib import Path

from datagen.cli.output import CliError, emit_json, stage_errors
from datagen.machine import usable_cores

log = logging.getLogger("haul")



# -- rig ---------------------------------------------------------------------
def _cmd_rig_walk(args: argparse.Namespace) -> int:
    from datagen.demos.walk import bare_step_rate, simulate_walk
    from datagen.sim.policy_config import PolicyConfigError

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
        emit_json(doc)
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


def _add_rig(sub):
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
    return rsub


def _add_objects(sub) -> None:
    from datagen.cli.objects import register

    register(sub)


def _run_generate(recipe, *, out, episodes, workers, ray, seed, resume, json_out,
                  policy=None):
    from datagen.demos.generate import GenerateError, generate
    from datagen.demos.recipe import RECIPES_DIR

    out_dir = Path(out) if out else RECIPES_DIR / recipe.name
    if workers is None and not ray:
        workers = usable_cores()
    # With --json, stdout holds the one JSON document: whatever a library
    # prints there meanwhile (Ray's driver prints its cluster's worker-death
    # notices to stdout) goes to stderr.
    quiet = contextlib.redirect_stdout(sys.stderr) if json_out else contextlib.nullcontext()
    try:
        with quiet:
            summary = generate(recipe, out=out_dir, episodes=episodes, workers=workers,
                               ray_address=ray, seed=seed, resume=resume,
                               progress=not json_out, policy=policy)
    except GenerateError as exc:
        raise CliError(str(exc)) from exc
    return summary


def _cmd_generate(args: argparse.Namespace) -> int:
    from datagen.demos.recipe import RecipeError, load_recipe

    try:
        recipe = load_recipe(args.recipe)
    except RecipeError as exc:
        raise CliError(str(exc)) from exc
    policy = None
    if args.policy:
        # The one place generate reaches learning: heavy-payload demonstrations.
        from learning.heavy_demos import HeavyRunner, load_carrying_policy

        policy = load_carrying_policy(args.policy)
        HeavyRunner.check_recipe(recipe)
    summary = _run_generate(recipe, out=args.out, episodes=args.episodes, workers=args.workers,
                            ray=args.ray, seed=args.seed, resume=args.resume,
                            json_out=args.json, policy=policy)
    if args.json:
        emit_json(summary.to_dict())
    else:
        print(summary.text())
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """The default recipe, small: build the object, generate, check it loads."""
    import shutil
    import time

    from datagen.demos.generate import work_dir
    from datagen.demos.recipe import load_recipe

    t0 = time.perf_counter()
    recipe = load_recipe(None)
    recipe = dataclasses.replace(
        recipe, name=f"{recipe.name}_demo",
        path=dataclasses.replace(recipe.path, random=dataclasses.replace(
            recipe.path.random, duration=(12.0, 18.0))),
    )
    out = Path(args.out) if args.out else Path("datasets") / recipe.name
    if out.exists() and not (out.is_dir() and (out / "meta" / "haul.json").is_file()):
        # The demo starts over, but only ever over a dataset haul wrote.
        raise CliError(f"{out} exists and is not a haul dataset; haul demo starts over only "
                       "on its own dataset, so choose another --out")
    for p in (out, work_dir(out.resolve())):
        if p.exists():
            shutil.rmtree(p)
    summary = _run_generate(recipe, out=out, episodes=args.episodes, workers=args.workers,
                            ray=None, seed=None, resume=False, json_out=False)
    from datagen.dataset.writer import quiet_lerobot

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
    g.add_argument("--workers", type=int,
                   help="worker processes, or with --ray attempts in flight (default: every "
                   f"core this process may use, {usable_cores()} here; with --ray every CPU "
                   "of the cluster)")
    g.add_argument("--ray", metavar="ADDRESS", help="run episodes as tasks on a Ray cluster")
    g.add_argument("--seed", type=int, help="override the recipe's seed")
    g.add_argument("--resume", action="store_true", help="continue a killed or shorter run")
    g.add_argument("--policy", metavar="CHECKPOINT",
                   help="heavy-payload demonstrations: this carrying policy (a Stage-3 "
                   "model_<N>.pt) carries the object at its sampled mass along each "
                   "Stage-1 reference, and the simulated trajectory is recorded")
    g.add_argument("--json", action="store_true", help="print the summary as JSON")
    g.set_defaults(func=_cmd_generate)
    d = sub.add_parser("demo", help="the default recipe end to end, small (about a minute)")
    d.add_argument("--episodes", type=int, default=2)
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--out")
    d.set_defaults(func=_cmd_demo)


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
    from datagen.cli.dataset import register as _reg

    _reg(sub)
    from datagen.cli.view import register as _reg_view

    _reg_view(sub)
    rig_sub = _add_rig(sub)
    from datagen.cli.learn import register as _reg_learn

    _reg_learn(sub, rig_sub)
    from datagen.cli.carry import register as _reg_carry

    _reg_carry(sub)
    return parser


# Options whose values are numbers that may start with a minus sign: argparse takes
# "-2.5,1" for an option, so ``--to -2.5,1`` would fail where ``--to 2.5,1`` works.
SIGNED_VALUE_OPTIONS = ("--to",)
_SIGNED = re.compile(r"^-\.?\d")


def attach_signed_values(argv: list[str]) -> list[str]:
    """``argv`` with each ``--to -X,Y`` written ``--to=-X,Y``, which argparse reads
    as the option's value."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in SIGNED_VALUE_OPTIONS and i + 1 < len(argv) and _SIGNED.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run one ``haul`` command and return its exit code.

    A bad input of any stage (its error base, or an ``OSError``) prints one
    line on stderr and exits 2. Anything else is a bug in haul: one line
    ``haul: internal error: ...`` and exit 1, or with ``-v`` the traceback."""
    from datagen.demos.gl import choose_gl

    # Before anything imports mujoco (building the parser does): haul renders
    # offscreen only, and mujoco reads MUJOCO_GL once.
    choose_gl()
    # Before anything imports torch: its OpenMP threads otherwise spin at every
    # barrier, and on a machine shared with other work (the simulation threads,
    # another run) a two-thread PPO update then took 40-135 s instead of about
    # 2 s. A value the user set is kept.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = build_parser()
    args = parser.parse_args(attach_signed_values(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except stage_errors() as exc:
        sys.stderr.write(f"haul: {exc}\n")
        return 2
    except BrokenPipeError:
        # The reader went away (``| head``): what it read was whole; Python
        # would report the pipe again when it flushes stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        where = exc.filename or "the file system"
        sys.stderr.write(f"haul: {exc.strerror or exc} ({where})\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("haul: interrupted\n")
        return 130
    except Exception as exc:
        if args.verbose:
            raise
        first = (str(exc).splitlines() or [""])[0][:300]
        sys.stderr.write(f"haul: internal error: {type(exc).__name__}: {first} "
                         "(run with -v for the traceback)\n")
        return 1
