"""Writers for the MJCF body and the USD rigid body of a build."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

VISUAL_RGBA = "0.85 0.55 0.15 1"
HULL_RGBA = "0.2 0.6 0.9 0.4"


def _fmt(v: Any) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def write_mjcf(
    path: Path,
    *,
    name: str,
    visual_file: str,
    hull_files: list[str],
    mass: float,
    com: np.ndarray,
    principal_moments: np.ndarray,
    principal_quat: np.ndarray,
    grasps: dict[str, tuple[np.ndarray, np.ndarray]],
) -> None:
    """A standalone MJCF model with one body (no joint: attach it, or add a freejoint).

    Mesh files are relative to the XML file, so the build folder can be moved.
    """
    root = ET.Element("mujoco", model=name)
    ET.SubElement(root, "compiler", angle="radian")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "mesh", name=f"{name}_visual", file=visual_file)
    for i, f in enumerate(hull_files):
        ET.SubElement(asset, "mesh", name=f"{name}_hull_{i:03d}", file=f)
    world = ET.SubElement(root, "worldbody")
    body = ET.SubElement(world, "body", name=name)
    ET.SubElement(
        body,
        "inertial",
        pos=_fmt(com),
        mass=f"{mass:.9g}",
        diaginertia=_fmt(principal_moments),
        quat=_fmt(principal_quat),
    )
    ET.SubElement(
        body,
        "geom",
        name=f"{name}_visual",
        type="mesh",
        mesh=f"{name}_visual",
        contype="0",
        conaffinity="0",
        group="2",
        rgba=VISUAL_RGBA,
    )
    for i in range(len(hull_files)):
        ET.SubElement(
            body,
            "geom",
            name=f"{name}_hull_{i:03d}",
            type="mesh",
            mesh=f"{name}_hull_{i:03d}",
            group="3",
            rgba=HULL_RGBA,
        )
    for side in ("left", "right"):
        pos, quat = grasps[side]
        ET.SubElement(
            body,
            "site",
            name=f"{name}/grasp_{side}",
            pos=_fmt(pos),
            quat=_fmt(quat),
            size="0.01",
            rgba="1 0 0 1" if side == "left" else "0 1 0 1",
        )
    ET.indent(root)
    path.write_text(ET.tostring(root, encoding="unicode") + "\n")


def _usd_mesh(stage: Any, prim_path: str, mesh: trimesh.Trimesh) -> Any:
    from pxr import UsdGeom, Vt

    m = UsdGeom.Mesh.Define(stage, prim_path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(mesh.vertices, np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(mesh.faces), 3, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(mesh.faces, np.int32).ravel()))
    lo, hi = mesh.bounds
    m.CreateExtentAttr([tuple(map(float, lo)), tuple(map(float, hi))])
    m.CreateSubdivisionSchemeAttr("none")
    return m


def usd_prim_name(name: str) -> str:
    cleaned = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return cleaned if cleaned and not cleaned[0].isdigit() else f"_{cleaned}"


def write_usd(
    path: Path,
    *,
    name: str,
    visual: trimesh.Trimesh,
    hulls: list[trimesh.Trimesh],
    mass: float,
    com: np.ndarray,
    principal_moments: np.ndarray,
    principal_quat: np.ndarray,
    grasps: dict[str, tuple[np.ndarray, np.ndarray]],
    build_hash: str,
) -> None:
    """A USD rigid body: Z up, metres, kilograms; RigidBodyAPI and MassAPI on the root prim,
    convex-hull collision meshes as children, the visual mesh without collision."""
    from pxr import Gf, Usd, UsdGeom, UsdPhysics

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    root_path = "/" + usd_prim_name(name)
    root = UsdGeom.Xform.Define(stage, root_path)
    stage.SetDefaultPrim(root.GetPrim())
    prim = root.GetPrim()
    prim.SetCustomDataByKey("haul:buildHash", build_hash)
    UsdPhysics.RigidBodyAPI.Apply(prim)
    mass_api = UsdPhysics.MassAPI.Apply(prim)
    mass_api.CreateMassAttr(float(mass))
    mass_api.CreateCenterOfMassAttr(Gf.Vec3f(*map(float, com)))
    mass_api.CreateDiagonalInertiaAttr(Gf.Vec3f(*map(float, principal_moments)))
    w, x, y, z = map(float, principal_quat)
    mass_api.CreatePrincipalAxesAttr(Gf.Quatf(w, x, y, z))

    _usd_mesh(stage, f"{root_path}/visual", visual)
    UsdGeom.Scope.Define(stage, f"{root_path}/collisions")
    for i, h in enumerate(hulls):
        m = _usd_mesh(stage, f"{root_path}/collisions/hull_{i:03d}", h)
        m.CreatePurposeAttr(UsdGeom.Tokens.guide)
        UsdPhysics.CollisionAPI.Apply(m.GetPrim())
        mc = UsdPhysics.MeshCollisionAPI.Apply(m.GetPrim())
        mc.CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
    for side in ("left", "right"):
        pos, quat = grasps[side]
        xf = UsdGeom.Xform.Define(stage, f"{root_path}/grasp_{side}")
        xf.AddTranslateOp().Set(Gf.Vec3d(*map(float, pos)))
        qw, qx, qy, qz = map(float, quat)
        xf.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(qw, qx, qy, qz))
    stage.GetRootLayer().documentation = f"haul object {name} (build {build_hash[:12]})"
    stage.GetRootLayer().Save()


def read_usd_summary(path: Path) -> dict[str, Any]:
    """Read a build's USD back and summarise its schema and mass properties (for checks)."""
    from pxr import Usd, UsdGeom, UsdPhysics

    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    mass_api = UsdPhysics.MassAPI(root)
    q = mass_api.GetPrincipalAxesAttr().Get()
    rigid = [str(p.GetPath()) for p in stage.Traverse() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    coll = []
    for p in stage.Traverse():
        if p.IsA(UsdGeom.Mesh) and p.HasAPI(UsdPhysics.CollisionAPI):
            approx = UsdPhysics.MeshCollisionAPI(p).GetApproximationAttr().Get()
            coll.append({"path": str(p.GetPath()), "approximation": str(approx)})
    visual = stage.GetPrimAtPath(f"{root.GetPath()}/visual")
    return {
        "up_axis": str(UsdGeom.GetStageUpAxis(stage)),
        "meters_per_unit": UsdGeom.GetStageMetersPerUnit(stage),
        "kilograms_per_unit": UsdPhysics.GetStageKilogramsPerUnit(stage),
        "default_prim": str(root.GetPath()) if root else None,
        "rigid_bodies": rigid,
        "mass": mass_api.GetMassAttr().Get(),
        "com": list(mass_api.GetCenterOfMassAttr().Get()),
        "diagonal_inertia": list(mass_api.GetDiagonalInertiaAttr().Get()),
        "principal_axes_wxyz": [q.GetReal(), *q.GetImaginary()],
        "collision_meshes": coll,
        "visual_is_mesh": bool(visual and visual.IsA(UsdGeom.Mesh)),
        "visual_has_collision": bool(visual and visual.HasAPI(UsdPhysics.CollisionAPI)),
    }
