"""``haul carry``: a carrying policy carries an object at its mass to goal waypoints.

Registered by the entry module; ``learning`` is imported only when the command
runs, so building the parser stays cheap.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from datagen.cli.output import emit_json


def register(sub) -> None:
    c = sub.add_parser("carry", help="carry an object at its mass to goal waypoints with a "
                       "carrying policy, and report which were reached")
    c.add_argument("checkpoint", help="a carrying policy's model_<N>.pt")
    c.add_argument("--object", required=True, metavar="KIND|MESH|BUILD_DIR",
                   help="the object: a catalog kind, a mesh file or a build folder")
    c.add_argument("--mass", required=True, type=float, help="the object's mass (kg)")
    c.add_argument("--to", required=True, action="append", metavar="X,Y[,YAW_DEG]",
                   help="a goal (m, m, degrees) from the standing start at the origin facing "
                   "+x; repeat for several, reached in order")
    c.add_argument("--tolerance", default="0.3,15", metavar="M[,DEG]",
                   help="how close a goal must be reached: metres and degrees (default 0.3,15)")
    c.add_argument("--corrections", type=int,
                   help="times a carry that misses the last goal is planned again with that "
                   "goal re-aimed from the misses so far (shooting; default 4, "
                   "learning.carry_goal.CORRECTIONS; 0: one carry)")
    c.add_argument("--recipe", help="recipe whose speeds, carry pose and gates are used "
                   "(default: the object's own datasets/KIND_carry.toml for a catalog kind, "
                   "else the default recipe with the carry pose planned from the object)")
    c.add_argument("--out", help="write the run as a one-episode haul dataset (haul view DIR)")
    c.add_argument("--json", action="store_true", help="print the report as one JSON document")
    c.set_defaults(func=_cmd_carry)


def _cmd_carry(args: argparse.Namespace) -> int:
    from datagen.dataset.output_dir import check_output
    from datagen.demos.recipe import load_recipe
    from learning.carry_goal import (
        CORRECTIONS,
        carry_to,
        object_build,
        object_recipe,
        parse_tolerance,
        parse_waypoint,
    )
    from learning.heavy_demos import load_carrying_policy

    waypoints = [parse_waypoint(t) for t in args.to]
    tolerance = parse_tolerance(args.tolerance)
    out = check_output(args.out, kind="dataset") if args.out else None
    policy = load_carrying_policy(args.checkpoint)
    policy.check_mass(args.mass)
    build = object_build(args.object, mass=args.mass)
    policy.check_object(build)
    recipe = load_recipe(args.recipe) if args.recipe else object_recipe(build)
    result = carry_to(policy, build, mass=args.mass, waypoints=waypoints, tolerance=tolerance,
                      recipe=recipe,
                      corrections=CORRECTIONS if args.corrections is None else args.corrections)
    doc = result.report
    if out is not None:
        from datagen.dataset.provenance import REPO_PREFIX
        from learning.rollouts import write_episodes

        write_episodes(out, repo_id=f"{REPO_PREFIX}/carry",
                       episodes=[(result.frames, result.info, result.task)],
                       haul={"kind": "heavy-carry", "policy": policy.record()},
                       objects={build.build_hash: Path(build.dir)}, recipe=recipe.source)
        doc = doc | {"dataset": str(out), "view_command": f"haul view {out}"}
    if args.json:
        emit_json(doc)
    else:
        print(_text(doc))
    return 0 if doc["all_reached"] else 1


def _text(doc: dict) -> str:
    tol = doc["tolerance"]
    lines = [f"haul carry: {doc['object']} at {doc['mass_kg']:g} kg, {doc['reached']} of "
             f"{len(doc['waypoints'])} goals reached (within {tol['position_m']:g} m and "
             f"{tol['heading_deg']:g}°); carried {doc['duration_s']:.1f} s of a "
             f"{doc['reference_s']:.1f}-s reference, ended: {doc['end']}"]
    for i, w in enumerate(doc["waypoints"]):
        yaw = "" if w["yaw_deg"] is None else f", {w['yaw_deg']:.0f}°"
        when = f"at {w['time_s']:.1f} s" if w["reached"] else "not reached"
        lines.append(f"  goal {i + 1} ({w['x']:g}, {w['y']:g}{yaw}): {when}; error "
                     f"{w['position_error_m']:.2f} m, {w['heading_error_deg']:.0f}°")
    x, y, yaw = doc["final_pose"]
    lines.append(f"  final pose ({x:.2f}, {y:.2f}, {yaw:.0f}°): error "
                 f"{doc['final_position_error_m']:.2f} m, {doc['final_heading_error_deg']:.0f}°")
    lines.append(f"  path: {', '.join(doc['path']) or 'stand'}")
    if len(doc["shots"]) > 1:
        misses = ", ".join(f"{s['final_position_error_m']:.2f} m" for s in doc["shots"])
        lines.append(f"  shots (the last goal moved by each miss): {misses}; kept shot "
                     f"{doc['shot_kept'] + 1}")
    if not math.isnan(doc["max_wrench_residual_n"]):
        lines.append(f"  Newton-Euler residual: {doc['max_wrench_residual_n']:.3f} N, "
                     f"{doc['max_torque_residual_nm']:.3f} N·m")
    if "dataset" in doc:
        lines.append(f"  dataset: {doc['dataset']}  (view it: {doc['view_command']})")
    return "\n".join(lines)
