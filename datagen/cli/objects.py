"""``haul objects list|build|show``.

``datagen.cli.main`` calls :func:`register` on its subparsers.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from datagen.cli.output import emit_json
from objects import catalog as cat
from objects.build import ObjectBuild, build_object, load_build
from objects.errors import ObjectError
from objects.meshes import DEFAULT_MAX_FACES, MESH_SUFFIXES, is_mesh_path, parse_grasp_arg
from objects.physics import parse_extra_mass

log = logging.getLogger(__name__)


def _parse_params(items: list[str] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ObjectError(f"invalid --param {item!r}: expected key=value")
        out[key.strip()] = value.strip()
    return out


def _parse_grasps(items: list[str] | None) -> Any:
    if not items:
        return None
    sides: dict[str, Any] = {}
    other: list[Any] = []
    for item in items:
        g = parse_grasp_arg(item)
        if isinstance(g, tuple):
            sides[g[0]] = g[1]
        else:
            other.append(g)
    if other and sides or len(other) > 1:
        raise ObjectError(
            "invalid --grasp: give either left=... and right=..., or one sidecar file, or auto"
        )
    if other:
        return other[0]
    if set(sides) != {"left", "right"}:
        missing = {"left", "right"} - set(sides)
        raise ObjectError(f"invalid --grasp: the {' and '.join(sorted(missing))} grasp is missing")
    return sides


def summary(b: ObjectBuild) -> dict[str, Any]:
    """The JSON document ``build`` and ``show`` print for a build folder."""
    m = b.meta
    return {
        "name": b.name,
        "dir": str(b.dir.resolve()),
        "build_hash": b.build_hash,
        "cache_hit": b.cache_hit,
        "source_kind": m.get("source_kind"),
        "params": m.get("params"),
        "mass": b.mass,
        "com": b.com.tolist(),
        "inertia": b.inertia.tolist(),
        "principal_moments": m.get("principal_moments"),
        "principal_axes": m.get("principal_axes"),
        "extents": b.extents.tolist(),
        "grasps": m["grasps"],
        "grasp_source": m.get("grasp_source"),
        "hull_count": m["collision"]["hull_count"],
        "volume_error": m["collision"]["volume_error"],
        "repairs": (m.get("mesh") or {}).get("repairs", []),
        "notes": m.get("notes", []),
        "files": {
            "mjcf": str(b.mjcf_path.resolve()),
            "usd": str(b.usd_path.resolve()),
            "meta": str((b.dir / "meta.json").resolve()),
        },
    }


def _print_summary(s: dict[str, Any]) -> None:
    ext = " x ".join(f"{v:.3f}" for v in s["extents"])
    com = ", ".join(f"{v:+.3f}" for v in s["com"])
    lines = [
        f"{s['name']}  ({'cached' if s['cache_hit'] else 'built'})  {s['dir']}",
        f"  mass {s['mass']:.3f} kg   CoM ({com}) m   size {ext} m",
        f"  principal moments {', '.join(f'{v:.4g}' for v in s['principal_moments'])} kg m^2",
        f"  {s['hull_count']} collision hulls, hull volume error {100 * s['volume_error']:+.2f} %",
    ]
    for side in ("left", "right"):
        g = s["grasps"][side]
        pos = ", ".join(f"{v:+.3f}" for v in g["pos"])
        lines.append(f"  grasp {side:5s} pos ({pos})  quat {np.round(g['quat'], 3).tolist()}")
    lines += [f"  repaired: {r}" for r in s["repairs"]]
    lines += [f"  note: {n}" for n in s["notes"]]
    lines.append(f"  MJCF {s['files']['mjcf']}")
    lines.append(f"  USD  {s['files']['usd']}")
    sys.stdout.write("\n".join(lines) + "\n")


def cmd_list(args: argparse.Namespace) -> int:
    kinds = [cat.describe(cat.get_kind(n)) for n in cat.catalog_names()]
    if args.json:
        emit_json({"kinds": kinds, "mesh_formats": list(MESH_SUFFIXES)})
        return 0
    for k in kinds:
        sys.stdout.write(
            f"{k['name']:18s} {k['summary']}\n{'':18s} source: {k['source']}; default mass "
            f"{k['default_mass_kg']} kg (full size {k['full_size_mass_kg']} kg)\n"
        )
    sys.stdout.write("user meshes: " + " ".join(MESH_SUFFIXES) + "\n")
    return 0


def cmd_build(args: argparse.Namespace) -> int:
    if args.verbose:
        _verbose()
    coacd: dict[str, Any] = {}
    if args.threshold is not None:
        coacd["threshold"] = args.threshold
    if args.max_hulls is not None:
        coacd["max_convex_hull"] = args.max_hulls
    if args.preprocess is not None:
        coacd["preprocess_mode"] = args.preprocess
    if args.seed is not None:
        coacd["seed"] = args.seed
    if args.out is not None:
        from datagen.dataset.output_dir import check_output

        check_output(args.out, kind="build")
    source: str | Path = Path(args.object) if is_mesh_path(args.object) else args.object
    b = _build(
        source,
        rig_check=not args.no_rig_check,
        rotate=_parse_rotate(args.rotate),
        params=_parse_params(args.param),
        mass=args.mass,
        out_dir=args.out,
        units=args.units,
        grasps=_parse_grasps(args.grasp),
        extra_masses=[parse_extra_mass(t) for t in args.extra_mass or []],
        simplify=args.simplify,
        max_faces=args.max_faces,
        coacd=coacd,
        use_cache=not args.no_cache,
        progress=True,
        allow_loose_hulls=args.allow_loose_hulls,
    )
    s = summary(b)
    if args.json:
        emit_json(s)
    else:
        _print_summary(s)
    return 0


def _parse_rotate(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        r = tuple(float(v) for v in text.split(","))
    except ValueError:
        r = ()
    if len(r) != 3:
        raise ObjectError(f"invalid --rotate {text!r}: give ROLL,PITCH,YAW in degrees, e.g. 90,0,0")
    return r  # type: ignore[return-value]


def _build(source: str | Path, *, rig_check: bool, **kwargs: Any) -> ObjectBuild:
    """A build whose planned grasps (meshes without --grasp) passed the rig's checks,
    unless ``rig_check`` is off (geometry alone)."""
    if rig_check and isinstance(source, Path) and kwargs.get("grasps") is None:
        from datagen.sim.carry_plan import plan_build

        return plan_build(source, **kwargs)
    return build_object(source, **kwargs)


def cmd_grasps(args: argparse.Namespace) -> int:
    """Ranked grasp pairs of a catalog kind or a mesh, with why the others failed."""
    import numpy as np

    from objects.grasps import grasp_candidates

    source: str | Path = Path(args.object) if is_mesh_path(args.object) else args.object
    b = _build(source, rig_check=not args.no_rig_check, rotate=_parse_rotate(args.rotate),
               params=_parse_params(args.param), mass=args.mass, units=args.units,
               progress=not args.json)
    plan = b.meta.get("grasp_plan")
    if plan is None:  # catalog kinds keep their designed grasps; show the alternatives
        cands, rejected = grasp_candidates(b.visual_mesh, np.asarray(b.com))
        plan = {"choice": None, "candidates": [c.to_dict() for c in cands],
                "rejected_orientations": rejected, "rig_checks": None}
    checks = {c["index"]: c for c in plan.get("rig_checks") or []}
    doc = {
        "object": b.name,
        "build_dir": str(b.dir),
        "grasp_source": b.meta["grasp_source"],
        "grasps": b.meta["grasps"],
        "carry_pose": b.carry_pose,
        "choice": plan["choice"],
        "candidates": [c | {"rank": i, "rig_check": checks.get(i)}
                       for i, c in enumerate(plan["candidates"])],
        "rejected_orientations": plan["rejected_orientations"],
    }
    if args.json:
        emit_json(doc)
        return 0
    out = [f"{b.name}: grasps {doc['grasp_source']}, carry pose {doc['carry_pose']}"]
    for c in doc["candidates"]:
        rc = c["rig_check"]
        verdict = ("rig: not checked" if rc is None else
                   "rig: passed" if rc["passed"] else f"rig: {rc['reason']}")
        mark = "*" if c["rank"] == doc["choice"] else " "
        out.append(f"{mark}{c['rank']:2d} {c['kind']:9s} {c['orientation']:22s} "
                   f"sep {c['separation']:.2f} m  hands {c['hands']}  cost {c['cost']:.3f}  "
                   f"{verdict}")
    for r in doc["rejected_orientations"]:
        out.append(f"  rejected {r}")
    sys.stdout.write("\n".join(out) + "\n")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    target = args.target
    p = Path(target)
    if p.is_dir():
        s = summary(load_build(p))
        if args.json:
            emit_json(s)
        else:
            _print_summary(s)
        return 0
    if target in cat.KINDS:
        k = cat.get_kind(target)
        d = cat.describe(k) | {"doc": k.doc}
        if args.json:
            emit_json(d)
        else:
            sys.stdout.write(f"{k.name}: {k.summary}\n\n{k.doc}\n\nparameters:\n")
            for name, spec in d["params"].items():
                sys.stdout.write(
                    f"  {name:16s} default {spec['default']!s:8s} {spec['doc']}; "
                    f"valid: {spec['valid']}\n"
                )
        return 0
    raise ObjectError(
        f"{target!r} is neither a build folder nor a catalog name; valid catalog names: "
        + ", ".join(cat.catalog_names())
    )


def _verbose() -> None:
    lg = logging.getLogger("objects")
    if not lg.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        lg.addHandler(h)
    lg.setLevel(logging.INFO)


def _add_planning_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rotate", metavar="ROLL,PITCH,YAW",
                   help="turn a mesh (degrees about its file's x, y, z) before planning")
    p.add_argument("--no-rig-check", action="store_true",
                   help="rank a mesh's planned grasps by geometry alone (no IK or gait check)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``objects`` command group (list, build, show) to ``subparsers``."""
    p = subparsers.add_parser(
        "objects",
        help="build construction objects into MJCF/USD",
        description="Catalog objects and user meshes for carrying.",
    )
    sub = p.add_subparsers(dest="objects_command", metavar="{list,build,grasps,show}")
    sub.required = True

    pl = sub.add_parser("list", help="list the catalog kinds")
    pl.add_argument("--json", action="store_true", help="print one JSON document")
    pl.set_defaults(func=cmd_list)

    pb = sub.add_parser("build", help="build a catalog kind or a mesh into a build folder")
    pb.add_argument(
        "object",
        metavar="NAME|MESH",
        help="catalog name or mesh file (" + " ".join(MESH_SUFFIXES) + ")",
    )
    pb.add_argument("--mass", type=float, help="total mass in kg (default: the catalog's)")
    pb.add_argument("--out", type=Path, help="build folder (default: in the haul cache)")
    pb.add_argument("--units", choices=("mm", "cm", "m"), help="units of a mesh file")
    pb.add_argument(
        "--param",
        action="extend",
        nargs="+",
        metavar="KEY=VALUE",
        help="kind parameter (see 'haul objects show NAME'); meshes: scale, thickness",
    )
    pb.add_argument(
        "--simplify",
        action="store_true",
        help="simplify meshes over --max-faces instead of refusing them",
    )
    pb.add_argument(
        "--max-faces",
        type=int,
        default=DEFAULT_MAX_FACES,
        help=f"face limit for meshes (default {DEFAULT_MAX_FACES})",
    )
    pb.add_argument(
        "--grasp",
        action="append",
        metavar="SPEC",
        help="left=X,Y,Z[,QW,QX,QY,QZ] and right=..., a JSON sidecar, or auto",
    )
    pb.add_argument(
        "--extra-mass",
        action="append",
        metavar="KG@X,Y,Z[:SX,SY,SZ]",
        help="point or box mass (object frame), part of the total mass",
    )
    pb.add_argument("--threshold", type=float, help="CoACD concavity threshold (0.01-1)")
    pb.add_argument("--max-hulls", type=int, help="CoACD max_convex_hull (-1: no limit)")
    pb.add_argument("--preprocess", choices=("auto", "on", "off"), help="CoACD preprocess mode")
    pb.add_argument("--seed", type=int, help="CoACD random seed")
    pb.add_argument("--no-cache", action="store_true", help="ignore and do not fill caches")
    pb.add_argument(
        "--allow-loose-hulls",
        action="store_true",
        help="accept collision hulls whose volume is more than 200%% off the mesh's",
    )
    _add_planning_args(pb)
    pb.add_argument("--json", action="store_true", help="print one JSON document")
    pb.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    pb.set_defaults(func=cmd_build)

    pg = sub.add_parser("grasps", help="ranked bimanual grasp pairs of a catalog kind or mesh")
    pg.add_argument("object", metavar="NAME|MESH")
    pg.add_argument("--mass", type=float, help="total mass in kg (default: the catalog's)")
    pg.add_argument("--units", choices=("mm", "cm", "m"), help="units of a mesh file")
    pg.add_argument("--param", action="extend", nargs="+", metavar="KEY=VALUE",
                    help="kind parameter; meshes: scale, thickness")
    _add_planning_args(pg)
    pg.add_argument("--json", action="store_true", help="print one JSON document")
    pg.set_defaults(func=cmd_grasps)

    ps = sub.add_parser("show", help="describe a catalog kind or a build folder")
    ps.add_argument("target", metavar="NAME|BUILD_DIR")
    ps.add_argument("--json", action="store_true", help="print one JSON document")
    ps.set_defaults(func=cmd_show)
