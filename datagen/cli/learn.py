"""``haul train``, ``haul eval``, ``haul bench`` and ``haul rig track``.

Registered by the entry module; ``learning`` is imported only inside the
commands, so building the parser stays cheap.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from datagen.cli.output import CliError, emit_json

TRAIN_KINDS = ("base", "residual", "scratch", "finetune")


def register(sub, rig_sub) -> None:
    t = sub.add_parser("train", help="train base|residual|scratch|finetune policies")
    t.add_argument("kind", choices=TRAIN_KINDS)
    t.add_argument("--dataset", required=True, action="append",
                   help="haul dataset of reference motions (may be repeated: several "
                   "objects train one object-conditioned policy, with --object-obs)")
    t.add_argument("--object-obs", action="store_true", default=None,
                   help="residual/scratch: the actor sees the object descriptor (extents, "
                   "nominal mass, CoM and inertia about the grasp midpoint, hand "
                   "separation); true mass, friction and CoM shift go to the critic only")
    t.add_argument("--command-residual", action="store_true", default=None,
                   help="residual on the locomotion prior: also correct its velocity "
                   "command (three more actions)")
    t.add_argument("--object", dest="only_object", metavar="KIND",
                   help="train on the datasets of this object only")
    t.add_argument("--base",
                   help="frozen base: loco (the locomotion prior, the default) or a Stage-2 "
                   "tracker (policy.onnx or its run folder); a resumed run keeps its own")
    t.add_argument("--mass-target", type=float,
                   help="curriculum's final mass (kg; default 5; a resumed run keeps its own)")
    t.add_argument("--mass-replay", type=float,
                   help="share of episodes drawing any mass up to the curriculum's top "
                   "(default 0.25; a resumed run keeps its own)")
    for part, default in (("leg", 0.05), ("waist", 0.25), ("arm", 0.3)):
        t.add_argument(f"--{part}-scale", type=float,
                       help=f"residual: rad of joint target per unit action on the {part} "
                       f"joints (default {default}; a resumed run keeps its own)")
    t.add_argument("--curriculum-failure", type=float,
                   help="raise the mass when fewer than this share of recent episodes "
                   "failed (default 0.2; a resumed run keeps its own)")
    t.add_argument("--episode-s", type=float,
                   help="residual/scratch/finetune: training episode length in seconds "
                   "(default 10; evaluation always runs whole references)")
    t.add_argument("--grip-penalty", type=float, metavar="W",
                   help="residual/scratch/finetune: reward weight on each hand's grip load "
                   "above half its strength (default 0; a resumed run keeps its own)")
    t.add_argument("--anchor-pos-weight", type=float, metavar="W",
                   help="residual/scratch/finetune: reward weight on the torso's distance "
                   "from the reference's (exp(-e²/0.5²)); default 0; a resumed run keeps "
                   "its own")
    t.add_argument("--max-path-error", type=float, metavar="M",
                   help="residual/scratch/finetune: end a training episode (a failure) when "
                   "the torso is farther than this from the reference's (default: no bound; "
                   "evaluation never applies it; a resumed run keeps its own)")
    t.add_argument("--object-weight", action="append", metavar="NAME=W",
                   help="residual/scratch/finetune, several objects: share the worlds in "
                   "proportion to these weights (repeat it; objects not named weigh 1; a "
                   "resumed run keeps its own)")
    t.add_argument("--arm-limit-cap", type=float, metavar="SHARE",
                   help="residual/scratch/finetune: train each object at most at this share "
                   "of its static arm limit (haul eval's 'beyond the arms' mass; default: no "
                   "cap; a resumed run keeps its own)")
    t.add_argument("--path-boost", type=float, metavar="M_S",
                   help="locomotion prior: largest correction of its velocity command "
                   "toward the reference path (default 0.3 m/s, Stage 1's; a run keeps "
                   "its own)")
    t.add_argument("--init-from", metavar="CHECKPOINT",
                   help="residual: start a new run at another residual run's model_*.pt "
                   "(its iterations count in this run's budget), e.g. with new scales")
    t.add_argument("--envs", type=int,
                   help="parallel envs (base 64, others 32; a resumed run keeps its own)")
    t.add_argument("--iterations", type=int, default=100)
    t.add_argument("--warm-start", type=int, default=150,
                   help="base only: DAgger iterations from the locomotion prior before PPO "
                   "(0: BeyondMimic from scratch)")
    t.add_argument("--threads", type=int, default=2, help="CPU simulation threads")
    t.add_argument("--out", help="run folder (default runs/<kind>)")
    t.add_argument("--resume", nargs="?", const="", metavar="RUN",
                   help="continue a run: the folder RUN, or --out when RUN is left out")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="cuda: MuJoCo Warp worlds and PPO on the GPU (cpu: native MuJoCo "
                   "on --threads threads); a resumed run may change it")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("eval", help="evaluate a checkpoint or a LeRobot policy at several masses")
    e.add_argument("checkpoint", nargs="?",
                   help="a model_*.pt of a haul run, 'base' for the base alone, "
                   "or a tracker's policy.onnx (Stage 2: tracking on held-out episodes)")
    e.add_argument("--lerobot", metavar="POLICY_DIR",
                   help="instead of a checkpoint: a LeRobot policy (lerobot-train's output "
                   "folder, a checkpoint of it or its pretrained_model/) acting on haul's "
                   "features, cameras rendered live for image policies, its action the 29 "
                   "joint targets at 50 fps; it has no grip action, so the hands hold the "
                   "object with the grip welds as for carrying policies")
    e.add_argument("--dataset", required=True, action="append",
                   help="haul dataset whose held-out episodes are the references; repeat it "
                   "to pool several of the same object (residual checkpoints and the base)")
    e.add_argument("--masses", default="1,3,5",
                   help="comma list, or a range lo:hi:step for the breaking mass")
    e.add_argument("--episodes", type=int, default=4, help="trials per mass")
    e.add_argument("--base", default="loco",
                   help="with 'base': which base runs alone (loco or a tracker policy.onnx)")
    e.add_argument("--seconds", type=float, default=120.0, help="longest trial")
    e.add_argument("--batch", type=int, default=8,
                   help="trials simulated at once (each scene takes about 0.25 GB)")
    e.add_argument("--out", help="folder for results.json, table.md and figure.png (default "
                   "runs/eval/<run folder>-<checkpoint>, never a delivered run's eval/)")
    e.add_argument("--rollouts", metavar="DIR",
                   help="also save every trial as a haul dataset (haul view DIR --compare REF)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_cmd_eval)
    rp = sub.add_parser("report", help="one table and one Figure-2 over several haul evals")
    rp.add_argument("evals", nargs="+", help="folders written by haul eval --out")
    rp.add_argument("--out", required=True, help="folder for table.md and figure.png")
    rp.add_argument("--mass", type=float, help="mass (kg) of the figure's traces "
                    "(default: each evaluation's first)")
    rp.set_defaults(func=_cmd_report)
    b = sub.add_parser("bench", help="measure datagen, camera-rendering or training throughput")
    b.add_argument("what", choices=("datagen", "render", "train"))
    b.add_argument("--workers", type=int, default=2, help="datagen: worker processes")
    b.add_argument("--episodes", type=int, default=4,
                   help="datagen: default-recipe episodes generated per worker count")
    b.add_argument("--envs", type=int, default=64, help="train: parallel envs")
    b.add_argument("--threads", type=int, default=2, help="train: simulation threads")
    b.add_argument("--carry-envs", type=int, default=32,
                   help="train: parallel envs of the Stage-3 carrying env")
    b.add_argument("--dataset", help="train: reference motions (default: a standing reference)")
    b.add_argument("--carry-dataset", action="append",
                   help="train: the carrying env's references (default: two short episodes "
                   "generated first, not timed); repeat it with datasets of other objects "
                   "to bench the object-conditioned env over all of them")
    b.add_argument("--profile", action="store_true",
                   help="datagen: also profile one episode and print where its time goes; "
                   "train: also time the carrying env's PPO iterations part by part")
    b.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="train: cuda steps MuJoCo Warp worlds and runs PPO on the GPU")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench)
    tr = rig_sub.add_parser("track", help="replay a reference with an exported tracker ONNX")
    tr.add_argument("policy", help="policy.onnx written by haul train base")
    tr.add_argument("--dataset", required=True, help="haul dataset holding the reference")
    tr.add_argument("--episode", type=int, default=0, help="episode index")
    tr.add_argument("--start", type=float, default=0.0, help="start time in the reference (s)")
    tr.add_argument("--seconds", type=float, help="how long (default: to the reference's end)")
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=_cmd_rig_track)


def _print_doc(doc: dict, as_json: bool) -> None:
    if as_json:
        emit_json(doc)
    else:
        for k, v in doc.items():
            if isinstance(v, dict):
                print(f"{k}:")
                for kk, vv in v.items():
                    print(f"  {kk}: {vv:.1%}" if kk != "total_s" else f"  {kk}: {vv:.2f}")
            else:
                print(f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: {v}")


def _check_device(device: str) -> None:
    """Refuse a training device this machine lacks, in one sentence."""
    from learning.backends import check_device
    from learning.sim_backend import BackendError

    try:
        check_device(device)
    except BackendError as exc:
        raise CliError(str(exc)) from None


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.device != "cpu" and args.what != "train":
        raise CliError(f"--device {args.device} applies to haul bench train only; "
                       f"haul bench {args.what} runs on the CPU")
    if args.what == "train":
        from learning.bench_train import bench_carry, bench_train

        _check_device(args.device)
        doc = bench_train(dataset=Path(args.dataset) if args.dataset else None,
                          envs=args.envs, threads=args.threads, backend=args.device)
        doc |= bench_carry(dataset=[Path(d) for d in args.carry_dataset]
                           if args.carry_dataset else None,
                           envs=args.carry_envs, threads=args.threads, backend=args.device,
                           profile=args.profile)
    elif args.what == "render":
        from datagen.demos.bench_render import bench_render

        doc = bench_render()
    else:
        from datagen.demos.bench import bench_datagen

        doc = bench_datagen(workers=args.workers, episodes=args.episodes,
                            profile=args.profile)
    _print_doc(doc, args.json)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path("runs") / args.kind
    if args.resume:
        if args.out and Path(args.out) != Path(args.resume):
            raise CliError(f"--resume {args.resume} and --out {args.out} name different runs")
        out = Path(args.resume)
    args.resume = args.resume is not None
    from datagen.dataset.output_dir import check_output

    _check_device(args.device)  # before anything is written
    check_output(out, kind="run", resume=args.resume)
    if args.kind == "base":
        return _train_base(args, out)
    from learning.train import TrainError, train

    try:
        record = train(train_config(args, out))
    except TrainError as exc:
        raise CliError(str(exc)) from exc
    cur = record.curriculum.range if record.curriculum else None
    print(f"haul train {args.kind}: {record.iterations} iterations, {record.env_steps} "
          f"env-steps, {record.wall_s:.0f} s; curriculum at {cur} kg; run in {out}")
    return 0


def train_config(args: argparse.Namespace, out: Path):
    """The TrainConfig of a ``haul train residual|scratch|finetune`` command line."""
    from learning.train import FixedSettings, KeptSettings, TrainConfig

    return TrainConfig(
        kind=args.kind, dataset=tuple(Path(d) for d in args.dataset), out=out,
        iterations=args.iterations, only_object=args.only_object,
        envs=args.envs, mass_target=args.mass_target, base=args.base,
        resume=args.resume, init_from=Path(args.init_from) if args.init_from else None,
        seed=args.seed, threads=args.threads, device=args.device,
        fixed=FixedSettings(leg_scale=args.leg_scale, waist_scale=args.waist_scale,
                            arm_scale=args.arm_scale, path_boost=args.path_boost,
                            object_obs=args.object_obs,
                            command_residual=args.command_residual),
        kept=KeptSettings(mass_replay=args.mass_replay,
                          curriculum_failure=args.curriculum_failure,
                          episode_s=args.episode_s, grip_penalty=args.grip_penalty,
                          anchor_pos_weight=args.anchor_pos_weight,
                          max_path_error=args.max_path_error,
                          object_weights=_object_weights(args.object_weight),
                          arm_limit_cap=args.arm_limit_cap))


def _object_weights(items: list[str] | None) -> tuple[tuple[str, float], ...] | None:
    """``--object-weight NAME=W`` options as (name, weight) pairs (None: not asked)."""
    if items is None:
        return None
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        try:
            weight = float(value)
        except ValueError:
            weight = float("nan")
        if not sep or not name or not weight > 0:
            raise CliError(f"--object-weight {item!r}: give NAME=W with a positive weight W, "
                           "e.g. scaffold_tube=2")
        out.append((name, weight))
    return tuple(out)


def _train_base(args: argparse.Namespace, out: Path) -> int:
    from learning.motion import MotionError
    from learning.train_base import TrainBaseError, train_base

    try:
        meta = train_base(datasets=[Path(d) for d in args.dataset], out=out,
                          iterations=args.iterations, envs=args.envs or 64,
                          device=args.device, threads=args.threads, resume=args.resume,
                          seed=args.seed, warm_start_iterations=args.warm_start,
                          progress=lambda s: print(s, file=sys.stderr, flush=True))
    except (TrainBaseError, MotionError) as exc:
        raise CliError(str(exc)) from exc
    warm = meta.extra.get("warm_start", {}).get("env_steps", 0)
    print(f"haul train base: {meta.iterations} PPO iterations, {meta.env_steps} env-steps "
          f"({warm} of them warm start), {meta.wall_s:.0f} s; run in {out}, tracker "
          f"{out / 'policy.onnx'}")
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
    if (args.checkpoint is None) == (args.lerobot is None):
        raise CliError("haul eval takes a CHECKPOINT ('base', a model_*.pt or a policy.onnx) "
                       "or --lerobot POLICY_DIR, one of the two")
    if args.lerobot is not None:
        return _eval_lerobot(args)
    if args.checkpoint.endswith(".onnx"):
        return _eval_tracker(args)
    from learning.train import TrainError

    masses = _parse_masses(args.masses)
    cp = None if args.checkpoint == "base" else Path(args.checkpoint)
    if cp is not None and not cp.is_file():
        raise CliError(f"checkpoint {cp} does not exist")
    # The default stays under runs/ so a quick check never overwrites the
    # evaluation committed beside a delivered checkpoint.
    out = Path(args.out) if args.out else (
        Path("runs/eval") / f"{cp.parent.name}-{cp.stem}" if cp else Path("runs/base_eval"))
    _check_eval_outputs(args, out)
    try:
        return _evaluate_datasets(args, cp, masses, out)
    except TrainError as exc:
        raise CliError(str(exc)) from exc


def _evaluate_datasets(args: argparse.Namespace, cp: Path | None, masses: list[float],
                       out: Path, *, actor=None) -> int:
    """``--dataset``'s evaluation by checkpoint ``cp`` (None: the base alone) or
    ``actor``: one object's table, or one per object and a summary."""
    from learning.evaluate import evaluate
    from learning.train import group_by_object, resolve_base

    datasets = [Path(d) for d in args.dataset]
    groups = group_by_object(datasets)
    if len(groups) > 1:
        return _eval_objects(args, cp, groups, masses, out, actor=actor)
    res = evaluate(cp, actor=actor, dataset=datasets, masses=masses, episodes=args.episodes,
                   batch=args.batch, max_s=args.seconds,
                   base=resolve_base(args.base) if cp is None and actor is None else None,
                   rollouts=Path(args.rollouts) if args.rollouts else None)
    return _emit_eval(res, out, as_json=args.json)


def _check_eval_outputs(args: argparse.Namespace, out: Path) -> None:
    """The eval folder and any --rollouts folder, checked before minutes of
    simulation, not after."""
    from datagen.dataset.output_dir import check_output

    check_output(out, kind="eval")
    if args.rollouts:
        check_output(args.rollouts, kind="dataset", flag="--rollouts")


def _emit_eval(res: dict, out: Path, *, as_json: bool) -> int:
    """Save one object's evaluation in ``out`` and print it (its table, or JSON)."""
    from learning.evaluate import ends_table, save, strip, table

    save(res, out)
    if as_json:
        emit_json(strip(res))
    else:
        print(table([res]))
        print()
        print(ends_table([res]))
        print(f"results in {out}")
    return 0


def _eval_lerobot(args: argparse.Namespace) -> int:
    """``haul eval --lerobot POLICY_DIR``: the carrying-policy evaluation with a
    LeRobot policy as the actor."""
    from datagen.demos.gl import choose_gl

    choose_gl()  # image policies render; before anything imports mujoco
    from learning.errors import LearningError
    from learning.lerobot_actor import LeRobotActor, policy_folder, policy_name

    masses = _parse_masses(args.masses)
    if args.base != "loco":
        raise CliError("--base chooses the base that runs alone; a LeRobot policy has none")
    try:
        folder = policy_folder(Path(args.lerobot))
    except LearningError as exc:
        raise CliError(str(exc)) from exc
    out = Path(args.out) if args.out else Path("runs/eval") / f"lerobot-{policy_name(folder)}"
    _check_eval_outputs(args, out)
    try:
        actor = LeRobotActor(folder)
        try:
            return _evaluate_datasets(args, None, masses, out, actor=actor)
        finally:
            actor.close()
    except LearningError as exc:
        raise CliError(str(exc)) from exc


def _eval_objects(args: argparse.Namespace, cp: Path | None, groups: dict,
                  masses: list[float], out: Path, *, actor=None) -> int:
    """``haul eval`` over several objects' references: a table per object and a summary."""
    from learning.evaluate_objects import (
        evaluate_objects,
        object_tables,
        save_objects,
        strip_objects,
    )
    from learning.train import resolve_base

    if args.rollouts:
        raise CliError("--rollouts saves trials against one object's references; got "
                       "datasets of several objects")
    doc = evaluate_objects(cp, groups=groups, masses=masses, episodes=args.episodes,
                           batch=args.batch, max_s=args.seconds, actor=actor,
                           base=resolve_base(args.base) if cp is None and actor is None
                           else None)
    save_objects(doc, out)
    if args.json:
        emit_json(strip_objects(doc))
    else:
        print(object_tables(doc))
        print(f"results in {out}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from datagen.dataset.output_dir import check_output
    from learning.evaluate import report

    check_output(args.out, kind="report")
    try:
        md = report([Path(f) for f in args.evals], Path(args.out), mass=args.mass)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    print(md)
    print(f"table.md and figure.png in {args.out}")
    return 0


def _cmd_rig_track(args: argparse.Namespace) -> int:
    from datagen.sim.tracking_policy import TrackingPolicyError
    from learning.motion import MotionError, load_motions
    from learning.replay import replay

    try:
        motion = load_motions(Path(args.dataset), episodes=[args.episode])[0]
        res, _ = replay(Path(args.policy), motion, start=int(round(args.start * 50)),
                        seconds=args.seconds)
    except (TrackingPolicyError, MotionError) as exc:
        raise CliError(str(exc)) from exc
    doc = res.to_dict()
    if args.json:
        sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    else:
        state = f"fell after {res.seconds:.1f} s" if res.fell else f"tracked {res.seconds:.1f} s"
        print(f"episode {res.episode_index} from {res.start_s:.1f} s: {state}; torso error "
              f"{res.anchor_pos_error:.3f} m (max {res.anchor_pos_error_max:.3f}), joint error "
              f"{res.joint_pos_error:.3f} rad; {res.steps_per_s:.0f} control steps/s")
    return 0


def _eval_tracker(args: argparse.Namespace) -> int:
    from datagen.dataset.output_dir import check_output
    from datagen.sim.tracking_policy import TrackingPolicyError
    from learning.motion import MotionError, load_motions
    from learning.replay import evaluate_tracker, tracker_table
    from learning.train import TrainError, split_episodes

    policy = Path(args.checkpoint)
    out = Path(args.out) if args.out else Path("runs/eval") / f"{policy.parent.name}-tracking"
    check_output(out, kind="tracking")
    if len(args.dataset) != 1:
        raise CliError(f"haul eval of a tracker takes one --dataset, got {len(args.dataset)}")
    dataset = Path(args.dataset[0])
    try:
        _, held = split_episodes(dataset)
        motions = load_motions(dataset, episodes=held)
        doc = evaluate_tracker(policy, motions)
    except (TrackingPolicyError, MotionError, TrainError) as exc:
        raise CliError(str(exc)) from exc
    out.mkdir(parents=True, exist_ok=True)
    (out / "tracking.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "tracking.md").write_text(tracker_table(doc) + "\n")
    if args.json:
        emit_json(doc)
    else:
        print(tracker_table(doc))
        print(f"held-out episodes {held} of {dataset}; results in {out}")
    return 0
