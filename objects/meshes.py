"""Loading, checking and repairing user meshes (OBJ, STL, PLY, GLB/GLTF, OFF)."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .catalog import Grasp
from .errors import ObjectError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: Plausible size (largest bounding-box side, metres, after units and ``scale``) of a
#: construction object: a small fitting to a long tube.
PLAUSIBLE_SIZE = (0.02, 15.0)
DEFAULT_MAX_FACES = 50_000
#: glTF is +Y up by specification; haul's carry frame is +Z up: rotate +90 deg about x.
GLTF_TO_ZUP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)


@dataclass
class MeshReport:
    """What happened to a user mesh on its way in."""

    source: str
    faces_in: int
    repairs: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def is_mesh_path(name: str | Path) -> bool:
    return Path(name).suffix.lower() in MESH_SUFFIXES


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Read one file as a single triangle mesh (scenes are flattened), refusing bad files."""
    if not path.is_file():
        raise ObjectError(f"mesh file {str(path)!r} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ObjectError(
            f"unsupported mesh file {path.name!r}; valid formats: " + ", ".join(MESH_SUFFIXES)
        )
    if suffix == ".stl":
        _check_binary_stl_length(path)
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad input
        raise ObjectError(f"cannot read mesh file {path.name!r}: {exc}") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else trimesh.Trimesh()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ObjectError(f"mesh file {path.name!r} is empty (no triangles)")
    if not np.all(np.isfinite(loaded.vertices)):
        raise ObjectError(f"mesh file {path.name!r} has non-finite (NaN or inf) vertices")
    mesh = trimesh.Trimesh(
        np.asarray(loaded.vertices, float), np.asarray(loaded.faces, int), process=False
    )
    if suffix in (".glb", ".gltf"):
        mesh.apply_transform(GLTF_TO_ZUP)
    return mesh


def _check_binary_stl_length(path: Path) -> None:
    """Refuse a binary STL cut short: its header's triangle count fixes the file's length
    (84 + 50 bytes a triangle), which a truncated copy does not reach."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        start = fh.read(4096)
    head = start[:84]
    if head[:5].lower() == b"solid" and b"facet" in start:
        return  # ASCII STL
    if len(head) < 84:
        raise ObjectError(
            f"mesh file {path.name!r} is truncated: {size} bytes, shorter than a binary STL's "
            "84-byte header"
        )
    count = int.from_bytes(head[80:84], "little")
    expected = 84 + 50 * count
    if size < expected:
        raise ObjectError(
            f"mesh file {path.name!r} is truncated: its header declares {count} triangles "
            f"({expected} bytes) but the file has {size} bytes"
        )


def check_not_empty(mesh: trimesh.Trimesh, name: str, faces_in: int) -> None:
    """Refuse a mesh that repair reduced to nothing (every face degenerate or duplicate)."""
    if len(mesh.faces) == 0:
        raise ObjectError(
            f"mesh {name!r} is empty after repair: all {faces_in} of its faces were "
            "degenerate (zero area) or duplicates"
        )


def file_to_object_transform(path: Path, units: str | None, scale: float) -> np.ndarray:
    """4x4 from file coordinates to (uncentred) object coordinates: axes, units, scale."""
    t = GLTF_TO_ZUP.copy() if path.suffix.lower() in (".glb", ".gltf") else np.eye(4)
    s = UNITS[units or "m"] * scale
    return np.diag([s, s, s, 1.0]) @ t


def check_units(mesh: trimesh.Trimesh, name: str, units: str | None, scale: float = 1.0) -> float:
    """Metres per file unit; refuses implausible sizes (after ``scale``) instead of
    rescaling silently."""
    if units is not None and units not in UNITS:
        raise ObjectError(f"invalid --units {units!r}: valid choices are mm, cm, m")
    factor = UNITS[units or "m"]
    size = float(np.max(mesh.extents)) * factor * scale
    lo, hi = PLAUSIBLE_SIZE
    if lo <= size <= hi:
        return factor
    if scale != 1.0:
        raise ObjectError(
            f"mesh {name!r} is implausibly {'large' if size > hi else 'small'}: its largest side "
            f"is {size:g} m read as {units or 'm'} at scale={scale:g} (plausible: {lo:g}-{hi:g} "
            "m); check --units and --param scale"
        )
    raw = float(np.max(mesh.extents))
    fits = sorted(
        (u for u, f in UNITS.items() if lo <= raw * f <= hi and u != (units or "m")),
        key=lambda u: abs(np.log10(raw * UNITS[u])),  # the reading closest to ~1 m
    )
    hint = (
        f"if the file is in {fits[0]} pass --units {fits[0]} (largest side {raw * UNITS[fits[0]]:g} m)"
        if fits
        else "check the file's units (--units mm|cm|m)"
    )
    raise ObjectError(
        f"mesh {name!r} is implausibly {'large' if size > hi else 'small'}: its largest side is "
        f"{size:g} m read as {units or 'm'} (plausible: {lo:g}-{hi:g} m); {hint}"
    )


def _cancel_duplicate_faces(m: trimesh.Trimesh) -> None:
    """Drop repeated triangles: same-orientation copies collapse to one, opposite-orientation
    pairs cancel (they enclose nothing), so the surface stays closed. A mesh made only of
    such pairs is a double-sided surface (as scene exporters write thin parts): it keeps
    one side of each pair, an open surface, instead of cancelling to nothing."""
    f = np.asarray(m.faces)
    if len(f) == 0:
        return
    order = np.argsort(f, axis=1)
    key = np.take_along_axis(f, order, axis=1)
    # orientation: +1 if the sorting permutation is even (a rotation of 0,1,2)
    even = (order == [0, 1, 2]).all(1) | (order == [1, 2, 0]).all(1) | (order == [2, 0, 1]).all(1)
    sign = np.where(even, 1, -1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    net = np.zeros(len(uniq), int)
    np.add.at(net, inv.ravel(), sign)
    inv = inv.ravel()
    if np.all(net == 0):  # a double-sided surface: keep the first side of each pair
        first = np.unique(inv, return_index=True)[1]
        net = np.ones_like(net)
        sign = np.zeros(len(f), int)
        sign[first] = 1
    want = np.sign(net)[inv]
    cand = np.nonzero((want != 0) & (sign == want))[0]
    _, firsts = np.unique(inv[cand], return_index=True)
    keep = np.zeros(len(f), bool)
    keep[cand[firsts]] = True
    if not keep.all():
        m.update_faces(keep)


def repair(mesh: trimesh.Trimesh, report: MeshReport) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate/duplicate faces, fix winding and inverted
    normals and fill small holes, recording each repair in ``report``."""
    m = mesh.copy()
    nv = len(m.vertices)
    m.merge_vertices()
    if len(m.vertices) < nv:
        report.repairs.append(f"merged {nv - len(m.vertices)} duplicate vertices")
    nf = len(m.faces)
    m.update_faces(m.nondegenerate_faces())
    _cancel_duplicate_faces(m)
    m.remove_unreferenced_vertices()
    if len(m.faces) < nf:
        report.repairs.append(f"removed {nf - len(m.faces)} degenerate or duplicate faces")
    before = m.faces.copy()
    trimesh.repair.fix_winding(m)
    flipped = int(np.sum(np.any(m.faces != before, axis=1)))
    if flipped:
        report.repairs.append(f"made winding consistent on {flipped} faces")
    if is_closed(m) and m.volume < 0:
        m.invert()
        report.repairs.append("flipped inverted normals (negative volume)")
    if not is_closed(m):
        nf = len(m.faces)
        trimesh.repair.fill_holes(m)
        if len(m.faces) > nf:
            report.repairs.append(f"filled small holes with {len(m.faces) - nf} faces")
        if is_closed(m) and m.volume < 0:
            m.invert()
            report.repairs.append("flipped inverted normals (negative volume)")
    return m


def is_closed(mesh: trimesh.Trimesh) -> bool:
    """True when every directed edge is matched by its reverse: the surface bounds a volume
    (allowing components that touch along an edge, which ``is_watertight`` rejects)."""
    if mesh.is_watertight:
        return True
    e = np.asarray(mesh.edges, np.int64)
    if len(e) == 0:
        return False
    n = int(e.max()) + 1
    fwd = np.sort(e[:, 0] * n + e[:, 1])
    rev = np.sort(e[:, 1] * n + e[:, 0])
    return bool(np.array_equal(fwd, rev))


def merge_shells(mesh: trimesh.Trimesh, report: MeshReport) -> trimesh.Trimesh:
    """A closed mesh of several closed shells (parts modelled separately and left
    overlapping: the bars of a sawhorse) as one solid, their boolean union
    (manifold3d), recorded in ``report``. Overlapping shells count the shared
    material twice in the mesh's volume and inertia, and CoACD's manifold
    pre-processing inflates their hulls. A mesh with an inner shell facing in
    (a void) or whose union is not one closed solid is returned as it was."""
    parts = mesh.split(only_watertight=False)
    if len(parts) < 2 or any(p.volume <= 0 for p in parts):
        return mesh
    try:
        merged = trimesh.boolean.union(parts, engine="manifold")
    except Exception as exc:  # noqa: BLE001 - any engine failure leaves the mesh as loaded
        log.info("kept the %d shells apart: their union failed (%s)", len(parts), exc)
        return mesh
    if not (is_closed(merged) and 0 < merged.volume <= mesh.volume * (1 + 1e-6)):
        return mesh
    report.repairs.append(
        f"merged its {len(parts)} closed shells into one solid (boolean union: "
        f"{mesh.volume - merged.volume:.3g} m³ of overlap was counted twice)")
    return merged


def thicken(mesh: trimesh.Trimesh, thickness: float) -> trimesh.Trimesh:
    """Turn an open (or flat) surface into a closed shell ``thickness`` thick, offsetting the
    vertices by half the thickness along their normals both ways and stitching the rims."""
    m = mesh.copy()
    m.merge_vertices()
    n = np.asarray(m.vertex_normals, float)
    v = np.asarray(m.vertices, float)
    nv = len(v)
    top = v + n * thickness / 2.0
    bottom = v - n * thickness / 2.0
    faces = [m.faces, m.faces[:, ::-1] + nv]
    edges = m.edges  # directed, in face order
    key = np.sort(edges, axis=1)
    uniq, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    rim = edges[counts[inv] == 1]
    if len(rim):
        a, b = rim[:, 0], rim[:, 1]
        faces.append(np.column_stack([b, a, a + nv]))
        faces.append(np.column_stack([b, a + nv, b + nv]))
    out = trimesh.Trimesh(np.vstack([top, bottom]), np.vstack(faces), process=True)
    trimesh.repair.fix_normals(out)
    return out


def face_slabs(mesh: trimesh.Trimesh, thickness: float) -> trimesh.Trimesh:
    """A closed solid for a surface too tangled to offset as one shell (edges shared by
    more than two faces): every face becomes a triangular slab ``thickness`` thick,
    centred on it. The slabs overlap a little where faces meet, so the solid's volume
    exceeds area x thickness by that much."""
    v = np.asarray(mesh.vertices, float)
    f = np.asarray(mesh.faces, np.int64)
    tri = v[f]  # (F, 3, 3)
    n = np.asarray(mesh.face_normals, float)[:, None, :] * (thickness / 2.0)
    verts = np.concatenate([tri + n, tri - n], axis=1).reshape(-1, 3)  # 6 per face
    # One slab's faces, outward for a counter-clockwise top triangle (0, 1, 2)
    # over its bottom copy (3, 4, 5).
    slab = np.array([[0, 1, 2], [3, 5, 4],
                     [0, 3, 4], [0, 4, 1], [1, 4, 5], [1, 5, 2], [2, 5, 3], [2, 3, 0]])
    faces = (slab[None] + 6 * np.arange(len(f))[:, None, None]).reshape(-1, 3)
    return trimesh.Trimesh(verts, faces, process=False)


def simplify(mesh: trimesh.Trimesh, max_faces: int, report: MeshReport) -> trimesh.Trimesh:
    """Vertex-clustering simplification until the mesh has at most ``max_faces`` faces."""
    m = mesh
    size = float(np.max(mesh.extents))
    cell = size / 400.0
    for _ in range(30):
        if len(m.faces) <= max_faces:
            break
        q = np.round(mesh.vertices / cell).astype(np.int64)
        uniq, inv = np.unique(q, axis=0, return_inverse=True)
        verts = np.zeros((len(uniq), 3))
        np.add.at(verts, inv, mesh.vertices)
        verts /= np.bincount(inv)[:, None]
        faces = inv[mesh.faces]
        m = trimesh.Trimesh(verts, faces, process=True)
        m.update_faces(m.nondegenerate_faces())
        _cancel_duplicate_faces(m)
        m.remove_unreferenced_vertices()
        cell *= 1.3
    report.repairs.append(
        f"simplified from {len(mesh.faces)} to {len(m.faces)} faces (vertex clustering)"
    )
    return m


def parse_grasp_arg(text: str) -> tuple[str, Grasp] | Path | str:
    """``left=x,y,z[,qw,qx,qy,qz]`` (same for right), a JSON sidecar path, or ``auto``."""
    if text == "auto":
        return "auto"
    if "=" in text:
        side, _, vals = text.partition("=")
        side = side.strip()
        if side not in ("left", "right"):
            raise ObjectError(f"invalid --grasp {text!r}: the side must be left or right")
        try:
            nums = [float(v) for v in vals.split(",")]
        except ValueError:
            nums = []
        if len(nums) not in (3, 7):
            raise ObjectError(
                f"invalid --grasp {text!r}: expected {side}=X,Y,Z or {side}=X,Y,Z,QW,QX,QY,QZ"
            )
        return side, _grasp(nums[:3], nums[3:] or (1, 0, 0, 0), side)
    return Path(text)


def _grasp(pos: Any, quat: Any, side: str) -> Grasp:
    p = np.asarray(pos, float)
    q = np.asarray(quat, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ObjectError(f"invalid {side} grasp position {pos!r}: must be three finite numbers")
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ObjectError(f"invalid {side} grasp quaternion {quat!r}: must be four numbers w,x,y,z")
    return p, q / np.linalg.norm(q)


def read_sidecar(path: Path) -> dict[str, Grasp]:
    """A sidecar JSON file: ``{"left": {"pos": [x,y,z], "quat": [w,x,y,z]}, "right": ...}``."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ObjectError(f"cannot read grasp sidecar {str(path)!r}: {exc}") from None
    return grasps_from_mapping(data, where=f"grasp sidecar {path.name!r}")


def grasps_from_mapping(data: Any, *, where: str = "grasps") -> dict[str, Grasp]:
    if not isinstance(data, Mapping) or set(data) != {"left", "right"}:
        raise ObjectError(f"invalid {where}: must have exactly the keys left and right")
    out = {}
    for side in ("left", "right"):
        g = data[side]
        if isinstance(g, Mapping):
            out[side] = _grasp(g.get("pos"), g.get("quat", (1, 0, 0, 0)), side)
        elif isinstance(g, tuple | list) and len(g) == 2:
            out[side] = _grasp(g[0], g[1], side)
        else:
            raise ObjectError(f"invalid {where}: {side} must be {{'pos': [...], 'quat': [...]}}")
    return out


def sidecar_for(path: Path) -> Path | None:
    """``<mesh>.grasps.json`` next to the mesh, if it exists."""
    cand = path.with_name(path.stem + ".grasps.json")
    return cand if cand.is_file() else None
