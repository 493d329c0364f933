"""Building an object (catalog kind or user mesh) into a self-contained build folder."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import platform
import shutil
import time
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from . import catalog as cat
from .catalog import HAND_SEPARATION_RANGE, Grasp, ParamSpec
from .decompose import CoacdParams, Decomposition, cache_root, decompose, make_coacd_params
from .errors import ObjectError
from .export import write_mjcf, write_usd
from .geometry import matrix_from_quat, quat_from_matrix
from .grasps import FALLBACK_HANDS, carry_hands, grasp_candidates
from .meshes import (
    DEFAULT_MAX_FACES,
    MeshReport,
    check_not_empty,
    check_units,
    face_slabs,
    file_to_object_transform,
    grasps_from_mapping,
    is_closed,
    is_mesh_path,
    load_mesh,
    merge_shells,
    read_sidecar,
    repair,
    sidecar_for,
    simplify,
    thicken,
)
from .physics import ExtraMass, MassProperties, make_extra_mass, mesh_mass_properties

log = logging.getLogger(__name__)

FORMAT = "haul.objects/1"
MASS_RANGE = (0.0, 100.0)
META_KEYS = ("format", "name", "build_hash", "mass", "com", "inertia", "extents", "grasps", "files")
MESH_PARAMS = (
    ParamSpec("scale", 1.0, "uniform scale after unit conversion", lo=0.05, hi=2.0),
    ParamSpec(
        "thickness",
        0.0,
        "shell thickness for open/flat meshes (m, 0 = automatic: 1 % of the largest "
        "extent, 5-20 mm)",
        lo=-1e-12,
        hi=0.5,
        unit="m",
    ),
)

GraspInput = Mapping[str, Any] | str | Path | None


@dataclass
class ObjectBuild:
    """A finished build folder: ``meta.json``, ``object.xml`` (MJCF), ``object.usda``,
    ``visual.obj`` and ``hulls/hull_NNN.obj``. All poses are in the object's carry frame."""

    dir: Path
    meta: dict[str, Any]
    cache_hit: bool = False

    @property
    def name(self) -> str:
        return str(self.meta["name"])

    @property
    def build_hash(self) -> str:
        return str(self.meta["build_hash"])

    @property
    def mjcf_path(self) -> Path:
        return self.dir / self.meta["files"]["mjcf"]

    @property
    def usd_path(self) -> Path:
        return self.dir / self.meta["files"]["usd"]

    @property
    def mass(self) -> float:
        return float(self.meta["mass"])

    @property
    def com(self) -> np.ndarray:
        return np.asarray(self.meta["com"], float)

    @property
    def inertia(self) -> np.ndarray:
        return np.asarray(self.meta["inertia"], float)

    @property
    def extents(self) -> np.ndarray:
        return np.asarray(self.meta["extents"], float)

    @property
    def grasp_frames(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {
            side: (np.asarray(g["pos"], float), np.asarray(g["quat"], float))
            for side, g in self.meta["grasps"].items()
        }

    @property
    def carry_pose(self) -> dict[str, Any]:
        """Planned grasp-midpoint pose in the heading frame (builds made before the
        plan was recorded get it from their extents)."""
        return self.meta.get("carry_pose") or _carry_pose(
            self.visual_mesh, self.grasp_frames, self.meta.get("grasp_plan"))

    @property
    def carry_hands(self) -> np.ndarray:
        """The planned grasp midpoint in the heading frame, or the scaffold frame's
        measured one (objects.grasps.FALLBACK_HANDS) when no plan fits."""
        return np.asarray(self.carry_pose.get("hands") or FALLBACK_HANDS, float)

    @functools.cached_property
    def visual_mesh(self) -> trimesh.Trimesh:
        return _read_obj(self.dir / self.meta["files"]["visual"])

    @functools.cached_property
    def hulls(self) -> list[trimesh.Trimesh]:
        return [_read_obj(self.dir / f) for f in self.meta["files"]["hulls"]]

    @property
    def hull_paths(self) -> list[Path]:
        return [self.dir / f for f in self.meta["files"]["hulls"]]

    @property
    def visual_path(self) -> Path:
        return self.dir / self.meta["files"]["visual"]


def _read_obj(path: Path) -> trimesh.Trimesh:
    m = trimesh.load(str(path), force="mesh", process=False)
    return trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)


def load_build(build_dir: str | Path) -> ObjectBuild:
    """Re-open an existing build folder, validating its ``meta.json`` and files."""
    d = Path(build_dir)
    meta_path = d / "meta.json"
    if not meta_path.is_file():
        raise ObjectError(f"{str(d)!r} is not a haul object build folder (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ObjectError(f"cannot read {str(meta_path)!r}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ObjectError(f"{str(meta_path)!r} is not a {FORMAT} build description")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise ObjectError(f"{str(meta_path)!r} lacks the keys: {', '.join(missing)}")
    files = meta["files"]
    for f in [files.get("mjcf"), files.get("usd"), files.get("visual"), *files.get("hulls", [])]:
        if not f or not (d / f).is_file():
            raise ObjectError(f"build folder {str(d)!r} is incomplete: missing {f!r}")
    if set(meta["grasps"]) != {"left", "right"}:
        raise ObjectError(f"{str(meta_path)!r} must define exactly the grasps left and right")
    return ObjectBuild(d, meta)


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("haul", "numpy", "scipy", "trimesh", "coacd", "mujoco", "usd-core"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _check_mass(mass: float | None) -> float | None:
    if mass is None:
        return None
    try:
        m = float(mass)
    except (TypeError, ValueError):
        m = float("nan")
    lo, hi = MASS_RANGE
    if not (np.isfinite(m) and lo < m <= hi):
        raise ObjectError(f"invalid mass {mass!r}: valid range is {lo:g} < mass <= {hi:g} kg")
    return m


def _resolve_mesh_params(params: Mapping[str, Any] | None) -> dict[str, Any]:
    specs = {p.name: p for p in MESH_PARAMS}
    out = {p.name: p.default for p in MESH_PARAMS}
    for k, v in (params or {}).items():
        if k not in specs:
            raise ObjectError(
                f"unknown parameter {k!r} for a mesh; valid parameters: {', '.join(specs)}"
            )
        out[k] = specs[k].coerce(v, "mesh")
    if out["thickness"] < 0:
        raise ObjectError(
            f"invalid mesh parameter thickness={out['thickness']:g}: valid range is "
            "0 <= thickness <= 0.5 (m)"
        )
    return out


def _normalise_grasp_input(
    grasps: GraspInput, source: Path | None
) -> tuple[dict[str, Grasp] | None, str]:
    """Grasps given by the caller: a mapping, a sidecar path, "auto", or None."""
    if grasps is None:
        side = sidecar_for(source) if source is not None else None
        if side is not None:
            return read_sidecar(side), f"sidecar {side.name}"
        return None, "auto" if source is not None else "catalog"
    if isinstance(grasps, str) and grasps == "auto":
        return None, "auto"
    if isinstance(grasps, str | Path):
        return read_sidecar(Path(grasps)), f"sidecar {Path(grasps).name}"
    return grasps_from_mapping(grasps), "given"


def _check_grasps(grasps: dict[str, Grasp], notes: list[str]) -> None:
    (pl, _), (pr, _) = grasps["left"], grasps["right"]
    if pl[1] <= pr[1]:
        raise ObjectError(
            f"invalid grasps: the left grasp (y={pl[1]:.3f}) must be to the robot's left of the "
            f"right grasp (y={pr[1]:.3f}), i.e. have the larger y"
        )
    sep = float(np.linalg.norm(pl - pr))
    lo, hi = HAND_SEPARATION_RANGE
    if not lo <= sep <= hi:
        msg = f"grasps are {sep:.3f} m apart, outside the G1's comfortable {lo}-{hi} m"
        log.warning(msg)
        notes.append(msg)


#: Version of the grasp planner (objects.grasps): part of a planned build's hash.
GRASP_PLANNER_VERSION = 1
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _rotation_matrix(rotate: tuple[float, float, float] | None) -> np.ndarray:
    if rotate is None:
        return np.eye(3)
    r = np.asarray(rotate, float)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ObjectError(f"invalid rotate={rotate!r}: must be three angles in degrees "
                          "(roll, pitch, yaw about x, y, z)")
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", r, degrees=True).as_matrix()


def _homogeneous(rot: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    return t


@dataclass
class _GraspPlan:
    mass_properties: MassProperties
    extras: list[ExtraMass]
    grasps: dict[str, Grasp]
    record: dict[str, Any]


def _plan_grasps(
    name: str,
    asm: _Assembled,
    mp: MassProperties,
    extras: list[ExtraMass],
    total: float,
    choice: int,
    checks: list[dict[str, Any]] | None,
) -> _GraspPlan:
    """Turn the (centred) mesh into the chosen candidate's carry orientation and put
    the palms on it; the record lists every candidate and why orientations failed."""
    cands, rejected = grasp_candidates(asm.visual, mp.com)
    if not cands:
        raise ObjectError(
            f"mesh {name!r} offers no bimanual grasp: " + "; ".join(rejected[:4])
            + (f"; {len(rejected) - 4} more carry orientations, none with a grasp"
               if len(rejected) > 4
               else "")
            + "; pass --grasp left=X,Y,Z --grasp right=X,Y,Z, or --rotate it"
        )
    if isinstance(choice, bool) or not isinstance(choice, int) or not 0 <= choice < len(cands):
        raise ObjectError(
            f"invalid grasp choice {choice!r}: valid choices are 0..{len(cands) - 1} "
            f"(the ranked candidates of mesh {name!r})"
        )
    chosen = cands[choice]
    rot = chosen.rotation
    if not np.allclose(rot, np.eye(3)):
        t = _homogeneous(rot)
        asm.visual.apply_transform(t)
        for h in asm.hulls:
            h.apply_transform(t)
        # Axis rotations keep the bounding box centred and boxes axis-aligned.
        extras = [ExtraMass(e.mass, tuple(rot @ np.asarray(e.pos)),
                            tuple(np.abs(rot) @ np.asarray(e.size)), e.name) for e in extras]
        mp = mesh_mass_properties(asm.visual, total, extras)
    runner_up = next((c for i, c in enumerate(cands) if i != choice), None)
    record = {
        "planner_version": GRASP_PLANNER_VERSION,
        "choice": choice,
        "chosen": chosen.to_dict(),
        "runner_up": None if runner_up is None else runner_up.to_dict(),
        "candidates": [c.to_dict() for c in cands],
        "rejected_orientations": rejected,
        "rig_checks": checks,
    }
    grasps = {"left": (chosen.left.copy(), IDENTITY.copy()),
              "right": (chosen.right.copy(), IDENTITY.copy())}
    return _GraspPlan(mp, extras, grasps, record)


def _carry_pose(visual: trimesh.Trimesh, grasps: dict[str, Grasp],
                plan: dict[str, Any] | None) -> dict[str, Any]:
    """Where the grasp midpoint goes in the heading frame, planned from the object's
    extents (objects.grasps.carry_hands), or the rig-checked plan's choice."""
    if plan is not None:
        checks = plan.get("rig_checks") or []
        checked = next((c for c in checks if c.get("index") == plan["choice"]), None)
        hands = checked["hands"] if checked and checked.get("hands") else plan["chosen"]["hands"]
        return {"hands": list(hands), "rpy_deg": [0.0, 0.0, 0.0], "source": "planned"}
    mid = (grasps["left"][0] + grasps["right"][0]) / 2
    hands, why = carry_hands(np.asarray(visual.vertices, float), mid)
    if hands is None:
        return {"hands": None, "rpy_deg": [0.0, 0.0, 0.0], "source": "none", "why": why}
    return {"hands": hands.round(4).tolist(), "rpy_deg": [0.0, 0.0, 0.0], "source": "extents"}


#: Collision hulls whose summed volume is this far (a fraction) off the mesh's are
#: reported, and past the second figure refused: the simulated object would collide
#: where the visible one has no material.
LOOSE_HULLS_WARN = 0.25
LOOSE_HULLS_REFUSE = 2.0


def _hull_volume_error(hulls: list[trimesh.Trimesh], reference: float) -> float:
    """How much more volume the convex hulls hold than ``reference`` (a fraction)."""
    return (float(sum(h.volume for h in hulls)) - reference) / reference


def _decompose_tightest(mesh: trimesh.Trimesh, params: CoacdParams, report: MeshReport, *,
                        use_cache: bool, progress: bool) -> tuple[Decomposition, CoacdParams]:
    """CoACD's decomposition of ``mesh`` with ``params``; and where CoACD's own
    manifold check (``preprocess_mode`` auto) remeshed a mesh that is already one
    watertight solid into hulls looser than ``LOOSE_HULLS_WARN`` (its voxel
    remeshing thickens bars a few voxels thin: the splayed legs of a sawhorse),
    also the decomposition of the mesh as it is, kept when it fits tighter.
    Returns (decomposition, the parameters that made it)."""
    dec = decompose(mesh, params, use_cache=use_cache, progress=progress)
    error = _hull_volume_error(dec.hulls, float(mesh.volume))
    if (params.preprocess_mode != "auto" or error <= LOOSE_HULLS_WARN
            or not mesh.is_watertight or mesh.body_count != 1):
        return dec, params
    direct = dataclasses.replace(params, preprocess_mode="off")
    alt = decompose(mesh, direct, use_cache=use_cache, progress=progress)
    alt_error = _hull_volume_error(alt.hulls, float(mesh.volume))
    if abs(alt_error) >= abs(error):
        return dec, params
    report.repairs.append(
        f"decomposed without CoACD's manifold remeshing (preprocess off): the mesh is one "
        f"watertight solid, and its hulls fit to {alt_error:+.0%} of its volume against "
        f"{error:+.0%} remeshed")
    return alt, direct


def _check_hull_volume(
    name: str, error: float, params: dict[str, Any], notes: list[str], *, allow_loose: bool,
    closed: bool = False,
) -> None:
    if closed:
        hint = ("convex hulls fill the mesh's hollows and gaps (a pipe's bore, the spread of "
                "a trestle's legs); a lower CoACD --threshold fits tighter, or "
                "--allow-loose-hulls accepts them")
    elif params.get("thickness", 0) <= 0:
        hint = ("the open surface was given an automatic shell; pass --param thickness=T "
                "(metres) to set a thicker one, or --allow-loose-hulls to accept them")
    else:
        hint = "try a lower CoACD --threshold, or --allow-loose-hulls to accept them"
    if error > LOOSE_HULLS_REFUSE and not allow_loose:
        raise ObjectError(
            f"mesh {name!r}: its collision hulls' volume is {error:+.0%} off the mesh's "
            f"(refused above {LOOSE_HULLS_REFUSE:+.0%}); {hint}"
        )
    if abs(error) > LOOSE_HULLS_WARN:
        msg = f"collision hulls' volume is {error:+.0%} off the mesh's; {hint}"
        log.warning("%s: %s", name, msg)
        notes.append(msg)


def _target_dir(name: str, build_hash: str, out_dir: str | Path | None) -> Path:
    if out_dir is None:
        return cache_root() / "builds" / f"{name}-{build_hash[:16]}"
    d = Path(out_dir).expanduser()
    if d.exists() and (not d.is_dir() or (any(d.iterdir()) and not (d / "meta.json").is_file())):
        raise ObjectError(
            f"output folder {str(d)!r} exists and is not a haul build folder; choose another --out"
        )
    return d


@dataclass
class _Assembled:
    visual: trimesh.Trimesh
    hulls: list[trimesh.Trimesh]
    grasps: dict[str, Grasp]
    grasp_source: str
    default_mass: float | None
    collision: dict[str, Any]
    report: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _assemble_catalog(kind: cat.Kind, params: dict[str, Any]) -> _Assembled:
    geo = kind.builder(params)
    visual = trimesh.util.concatenate([p.visual for p in geo.parts])
    hulls = [p.collision for p in geo.parts]
    envelope = float(sum(h.volume for h in hulls))
    return _Assembled(
        visual=visual,
        hulls=hulls,
        grasps=geo.grasps,
        grasp_source="catalog",
        default_mass=kind.default_mass(params),
        collision={
            "method": "per-part convex hulls (catalog kinds are unions of convex primitives; "
            "hollow sections are filled)",
            "parts": [p.name for p in geo.parts],
            "reference_volume": envelope,
            "reference": "filled-section envelope volume",
            "coacd": None,
        },
        notes=list(geo.notes),
    )


#: An open surface given no thickness becomes a shell this fraction of its largest
#: extent thick, within these bounds (m): sheet metal and moulded parts are a few
#: millimetres thick, and thinner shells give CoACD hulls that overfill them.
AUTO_SHELL_FRACTION = 0.01
AUTO_SHELL_RANGE = (0.005, 0.02)


def auto_shell_thickness(size: float) -> float:
    """The shell thickness (m) an open surface of largest extent ``size`` gets by default."""
    lo, hi = AUTO_SHELL_RANGE
    return round(float(np.clip(AUTO_SHELL_FRACTION * size, lo, hi)), 4)


def _assemble_mesh(
    path: Path,
    params: dict[str, Any],
    *,
    rotate: np.ndarray,
    units: str | None,
    simplify_mesh: bool,
    max_faces: int,
    coacd_params: CoacdParams,
    use_cache: bool,
    progress: bool,
) -> _Assembled:
    raw = load_mesh(path)
    factor = check_units(raw, path.name, units, params["scale"])
    report = MeshReport(source=str(path), faces_in=len(raw.faces))
    mesh = repair(raw, report)
    check_not_empty(mesh, path.name, report.faces_in)
    if len(mesh.faces) > max_faces:
        if not simplify_mesh:
            raise ObjectError(
                f"mesh {path.name!r} has {len(mesh.faces)} faces, more than the limit of "
                f"{max_faces}; pass --simplify to reduce it (or raise --max-faces)"
            )
        mesh = repair(simplify(mesh, max_faces, report), report)
        check_not_empty(mesh, path.name, report.faces_in)
    mesh.apply_scale(factor * params["scale"])
    mesh.apply_transform(_homogeneous(rotate))
    size = float(np.max(mesh.extents))
    closed = is_closed(mesh) and mesh.volume > 1e-9 * size**3
    if closed:
        mesh = merge_shells(mesh, report)
    shell = 0.0
    if not closed:
        thickness = params["thickness"]
        what = "encloses no volume" if is_closed(mesh) else "is not watertight after repair"
        if thickness <= 0:
            thickness = auto_shell_thickness(size)
            report.repairs.append(
                f"it {what}: thickened the open surface into a {thickness:g} m shell "
                "(automatic; --param thickness=T sets it)")
        else:
            report.repairs.append(f"thickened the open surface into a {thickness:g} m shell")
        shelled = thicken(mesh, thickness)
        if not (is_closed(shelled) and shelled.volume > 0):
            # Edges shared by more than two faces have no one offset direction.
            shelled = face_slabs(mesh, thickness)
            report.repairs.append("the surface is non-manifold: each face became a slab "
                                  f"{thickness:g} m thick instead")
            if not (is_closed(shelled) and shelled.volume > 0):
                raise ObjectError(
                    f"mesh {path.name!r} {what} and could not be thickened into a closed "
                    "solid; repair it in a mesh editor"
                )
        mesh, shell = shelled, thickness
    for r in report.repairs:
        log.info("repaired %s: %s", path.name, r)
    dec, coacd_params = _decompose_tightest(mesh, coacd_params, report, use_cache=use_cache,
                                            progress=progress)
    return _Assembled(
        visual=mesh,
        hulls=dec.hulls,
        grasps={},
        grasp_source="",
        default_mass=None,
        collision={
            "method": "coacd",
            "coacd": coacd_params.to_dict(),
            "coacd_cache_hit": dec.cache_hit,
            "coacd_seconds": dec.seconds,
            "coacd_cache_key": dec.key,
            "reference_volume": float(mesh.volume),
            "reference": "mesh volume",
        },
        report={
            "closed_as_loaded": closed,
            "shell_thickness": shell,
            "faces_in": report.faces_in,
            "repairs": report.repairs,
            "units": units or "m",
            "metres_per_unit": factor,
        },
    )


def build_object(
    source: str | Path,
    params: Mapping[str, Any] | None = None,
    mass: float | None = None,
    out_dir: str | Path | None = None,
    *,
    units: str | None = None,
    grasps: GraspInput = None,
    extra_masses: Iterable[ExtraMass | Mapping[str, Any]] = (),
    simplify: bool = False,
    max_faces: int = DEFAULT_MAX_FACES,
    coacd: CoacdParams | Mapping[str, Any] | None = None,
    use_cache: bool = True,
    progress: bool = False,
    allow_loose_hulls: bool = False,
    rotate: tuple[float, float, float] | None = None,
    grasp_choice: int = 0,
    grasp_checks: list[dict[str, Any]] | None = None,
) -> ObjectBuild:
    """Build a catalog kind (by name) or a user mesh (by path) into a build folder.

    ``out_dir`` is the build folder itself; ``None`` uses ``<cache>/builds/<name>-<hash>``.
    If the folder already holds a build with the same build hash it is reused
    (``cache_hit=True``). For meshes, ``grasps`` (mapping, sidecar path, or ``"auto"``) and
    ``units`` are in the mesh file's coordinates; for catalog kinds, grasps are in the object
    frame. Extra masses are in the object frame and part of the total ``mass``.
    A mesh whose collision hulls' volume is more than ``LOOSE_HULLS_REFUSE`` off the
    mesh's is refused unless ``allow_loose_hulls``.

    A mesh is first turned by ``rotate`` (roll, pitch, yaw in degrees, about the file's
    axes, after units and scale). Without grasps it gets planned ones
    (:mod:`objects.grasps`): the mesh is turned into the carry orientation of candidate
    ``grasp_choice`` of the ranked list (0, the best by geometry, unless a rig check
    chose another) and the palms put on it; ``grasp_checks`` (the rig's verdict on each
    candidate, from ``datagen.sim.carry_plan``) is recorded with the plan.
    """
    t0 = time.perf_counter()
    mass_v = _check_mass(mass)
    extras = [e if isinstance(e, ExtraMass) else make_extra_mass(**dict(e)) for e in extra_masses]
    if isinstance(max_faces, bool) or not isinstance(max_faces, int) or max_faces < 4:
        raise ObjectError(f"invalid max_faces={max_faces!r}: must be an integer >= 4")
    if units is not None and units not in ("mm", "cm", "m"):
        raise ObjectError(f"invalid units {units!r}: valid choices are mm, cm, m")
    if isinstance(coacd, CoacdParams):
        coacd_params = coacd
    else:
        coacd_params = make_coacd_params(**dict(coacd or {}))

    is_mesh = isinstance(source, Path) or is_mesh_path(str(source))
    mesh_path = Path(source).expanduser() if is_mesh else None
    if mesh_path is not None:
        resolved = _resolve_mesh_params(params)
        name = cat_name = mesh_path.stem
        if not mesh_path.is_file():
            raise ObjectError(f"mesh file {str(mesh_path)!r} does not exist or is not a file")
        source_id: dict[str, Any] = {
            "mesh_sha256": _file_sha256(mesh_path),
            "suffix": mesh_path.suffix.lower(),
        }
        kind = None
    else:
        kind = cat.get_kind(str(source))
        resolved = kind.resolve(params)
        name = cat_name = kind.name
        source_id = {"kind": kind.name}
    given_grasps, grasp_source = _normalise_grasp_input(grasps, mesh_path)
    name = "".join(c if c.isalnum() or c in "_-" else "_" for c in cat_name) or "object"

    hash_input = {
        "format": FORMAT,
        "source": source_id,
        "params": resolved,
        "mass": mass_v,
        "extras": [e.to_dict() for e in extras],
        "grasps": None
        if given_grasps is None
        else {k: [v[0].round(9).tolist(), v[1].round(9).tolist()] for k, v in given_grasps.items()},
        "grasp_source": grasp_source,
    }
    if mesh_path is not None:
        hash_input |= {
            "units": units,
            "simplify": simplify,
            "max_faces": max_faces,
            "coacd": coacd_params.to_dict(),
            "rotate": None if rotate is None else [float(a) for a in rotate],
            "merge_shells": True,
        }
        if given_grasps is None:
            hash_input |= {"grasp_planner": GRASP_PLANNER_VERSION, "grasp_choice": grasp_choice,
                           "grasp_checks": grasp_checks}
    build_hash = hashlib.sha256(json.dumps(hash_input, sort_keys=True).encode()).hexdigest()
    target = _target_dir(name, build_hash, out_dir)
    if use_cache and (target / "meta.json").is_file():
        try:
            existing = load_build(target)
            if existing.build_hash == build_hash:
                log.info("reusing cached build %s", target)
                existing.cache_hit = True
                return existing
        except ObjectError as exc:
            log.warning("rebuilding %s: %s", target, exc)

    if mesh_path is not None:
        asm = _assemble_mesh(
            mesh_path,
            resolved,
            rotate=_rotation_matrix(rotate),
            units=units,
            simplify_mesh=simplify,
            max_faces=max_faces,
            coacd_params=coacd_params,
            use_cache=use_cache,
            progress=progress,
        )
    else:
        assert kind is not None
        asm = _assemble_catalog(kind, resolved)

    # object origin: the bounding-box centre
    center = asm.visual.bounds.mean(axis=0)
    asm.visual.apply_translation(-center)
    for h in asm.hulls:
        h.apply_translation(-center)

    total = mass_v if mass_v is not None else asm.default_mass
    if total is None:
        raise ObjectError(
            f"mesh {name!r} has no catalog mass; pass --mass KG "
            f"(valid range: {MASS_RANGE[0]:g} < mass <= {MASS_RANGE[1]:g})"
        )
    mp = mesh_mass_properties(asm.visual, total, extras)

    notes = list(asm.notes)
    grasp_plan: dict[str, Any] | None = None
    if mesh_path is not None:
        if given_grasps is not None:
            t = _homogeneous(_rotation_matrix(rotate)) @ file_to_object_transform(
                mesh_path, units, resolved["scale"])
            rot = t[:3, :3] / np.linalg.norm(t[:3, 0])
            gl = {}
            for side, (p, q) in given_grasps.items():
                pos = (t @ np.append(p, 1.0))[:3] - center
                gl[side] = (pos, quat_from_matrix(rot @ matrix_from_quat(q)))
        else:
            plan = _plan_grasps(name, asm, mp, extras, total, grasp_choice, grasp_checks)
            mp, extras, gl = plan.mass_properties, plan.extras, plan.grasps
            grasp_plan = plan.record
            grasp_source = "planned"
    else:
        if given_grasps is not None:
            gl = given_grasps
        else:
            gl = {k: (p - center, q) for k, (p, q) in asm.grasps.items()}
    _check_grasps(gl, notes)

    hull_volume = float(sum(h.volume for h in asm.hulls))
    volume_error = _hull_volume_error(asm.hulls, asm.collision["reference_volume"])
    if mesh_path is not None:
        _check_hull_volume(mesh_path.name, volume_error, resolved, notes,
                           allow_loose=allow_loose_hulls,
                           closed=bool(asm.report.get("closed_as_loaded")))
    collision = asm.collision | {
        "hull_count": len(asm.hulls),
        "hull_volume": hull_volume,
        "volume_error": volume_error,
        "hull_vertices": [len(h.vertices) for h in asm.hulls],
    }
    meta = _meta(
        name=name,
        build_hash=build_hash,
        source=source_id,
        source_kind="mesh" if mesh_path else "catalog",
        params=resolved,
        mp=mp,
        extras=extras,
        visual=asm.visual,
        grasps=gl,
        grasp_source=grasp_source,
        collision=collision,
        report=asm.report,
        notes=notes,
        center=center,
        default_mass=asm.default_mass,
        kind=kind,
    )
    meta["grasp_plan"] = _jsonable(grasp_plan)
    meta["carry_pose"] = _carry_pose(asm.visual, gl, grasp_plan)
    out = _write_build(target, meta, asm.visual, asm.hulls, mp, gl, t0)
    return out


def _meta(
    *,
    name: str,
    build_hash: str,
    source: dict[str, Any],
    source_kind: str,
    params: dict[str, Any],
    mp: MassProperties,
    extras: list[ExtraMass],
    visual: trimesh.Trimesh,
    grasps: dict[str, Grasp],
    grasp_source: str,
    collision: dict[str, Any],
    report: dict[str, Any],
    notes: list[str],
    center: np.ndarray,
    default_mass: float | None,
    kind: cat.Kind | None,
) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "format": FORMAT,
        "name": name,
        "build_hash": build_hash,
        "source_kind": source_kind,
        "source": source,
        "params": params,
        **mp.to_dict(),
        "mass_default": default_mass,
        "extra_masses": [e.to_dict() for e in extras],
        "extents": visual.extents,
        "bbox_offset": (-center),
        "frame": "carry frame: +x forward, +y robot's left, +z up; origin at bbox centre",
        "grasps": {side: {"pos": p, "quat": q} for side, (p, q) in grasps.items()},
        "grasp_source": grasp_source,
        "grasp_separation": float(np.linalg.norm(grasps["left"][0] - grasps["right"][0])),
        "visual": {
            "faces": len(visual.faces),
            "vertices": len(visual.vertices),
            "volume": float(visual.volume),
            "area": float(visual.area),
            "watertight": bool(visual.is_watertight),
        },
        "collision": collision,
        "mesh": report or None,
        "notes": notes,
        "versions": _versions(),
    }
    if kind is not None:
        meta["catalog"] = {
            "source": kind.source,
            "full_size_mass_kg": kind.full_mass,
            "doc": kind.doc,
        }
    return _jsonable(meta)


def _same_build(target: Path, build_hash: str) -> ObjectBuild | None:
    """The build already at ``target`` if it is complete and has ``build_hash``."""
    if not (target / "meta.json").is_file():
        return None
    try:
        existing = load_build(target)
    except ObjectError:
        return None
    return existing if existing.build_hash == build_hash else None


def _write_build(
    target: Path,
    meta: dict[str, Any],
    visual: trimesh.Trimesh,
    hulls: list[trimesh.Trimesh],
    mp: MassProperties,
    grasps: dict[str, Grasp],
    t0: float,
) -> ObjectBuild:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        (tmp / "hulls").mkdir()
        visual.export(tmp / "visual.obj", file_type="obj", include_normals=False)
        hull_files = []
        for i, h in enumerate(hulls):
            rel = f"hulls/hull_{i:03d}.obj"
            h.export(tmp / rel, file_type="obj", include_normals=False)
            hull_files.append(rel)
        common = dict(
            name=meta["name"],
            mass=mp.mass,
            com=mp.com,
            principal_moments=mp.principal_moments,
            principal_quat=mp.principal_quat,
            grasps=grasps,
        )
        write_mjcf(tmp / "object.xml", visual_file="visual.obj", hull_files=hull_files, **common)
        write_usd(
            tmp / "object.usda", visual=visual, hulls=hulls, build_hash=meta["build_hash"], **common
        )
        meta["files"] = {
            "mjcf": "object.xml",
            "usd": "object.usda",
            "visual": "visual.obj",
            "hulls": hull_files,
        }
        meta["build_seconds"] = time.perf_counter() - t0
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        same = _same_build(target, meta["build_hash"])
        if same is not None:  # another process (a generation worker) built it meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
            return same
        old = None
        if target.exists():
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(target, old)
        try:
            os.replace(tmp, target)
        except OSError:
            same = _same_build(target, meta["build_hash"])
            if same is None:
                raise
            shutil.rmtree(tmp, ignore_errors=True)
            return same
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("built %s in %.2f s -> %s", meta["name"], meta["build_seconds"], target)
    return ObjectBuild(target, meta)
