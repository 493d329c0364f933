"""Watertight primitive meshes used to assemble the parametric catalog kinds.

Round sections use polygons whose *area* equals the true circle's area, so volumes (and
therefore uniform-density masses) match the analytic values; the second moment of area of a
48-gon with matched area differs from the circle's by < 0.1 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

SECTIONS = 48


def _area_radius(r: float, sections: int = SECTIONS) -> float:
    """Circumradius of a regular polygon with the same area as a circle of radius ``r``."""
    return r * math.sqrt(2.0 * math.pi / (sections * math.sin(2.0 * math.pi / sections)))


def _frame_for_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation matrix whose z column is ``axis`` (unit)."""
    z = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _place(mesh: trimesh.Trimesh, a: np.ndarray, b: np.ndarray) -> trimesh.Trimesh:
    """Move a z-aligned mesh centred at the origin so that it spans from ``a`` to ``b``."""
    t = np.eye(4)
    t[:3, :3] = _frame_for_axis(b - a)
    t[:3, 3] = (a + b) / 2.0
    mesh.apply_transform(t)
    return mesh


@dataclass
class Part:
    """One rigid piece of a catalog object.

    ``visual`` is the true, watertight shape (a hollow tube stays hollow); ``collision`` is a
    convex solid used as its collision hull (a hollow tube's bore is filled: no hand or floor
    can reach inside it).
    """

    name: str
    visual: trimesh.Trimesh
    collision: trimesh.Trimesh


def tube(name: str, a, b, od: float, wall: float | None = None) -> Part:
    """A round tube (hollow when ``wall`` is given and smaller than the radius) from a to b."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    r = od / 2.0
    solid = trimesh.creation.cylinder(radius=_area_radius(r), height=length, sections=SECTIONS)
    if wall is not None and wall < r:
        vis = trimesh.creation.annulus(
            r_min=_area_radius(r - wall), r_max=_area_radius(r), height=length, sections=SECTIONS
        )
    else:
        vis = solid.copy()
    return Part(name, _place(vis, a, b), _place(solid, a, b))


def box(name: str, center, size, rotation: np.ndarray | None = None) -> Part:
    """A solid box of ``size`` centred at ``center`` (optionally rotated)."""
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = rotation
    t[:3, 3] = np.asarray(center, float)
    m = trimesh.creation.box(extents=np.asarray(size, float), transform=t)
    return Part(name, m, m.copy())


def bar(name: str, a, b, section: tuple[float, float], up=(0.0, 0.0, 1.0)) -> Part:
    """A rectangular bar from a to b; ``section`` = (width, height), height along ``up``."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    ex = d / length
    ez = np.asarray(up, float) - np.dot(up, ex) * ex
    ez /= np.linalg.norm(ez)
    ey = np.cross(ez, ex)
    rot = np.column_stack([ex, ey, ez])
    return box(name, (a + b) / 2.0, (length, section[0], section[1]), rotation=rot)


def disk(name: str, center, axis, od: float, thickness: float, bore: float = 0.0) -> Part:
    """A disk (annular when ``bore`` > 0) of diameter ``od`` along ``axis`` at ``center``."""
    c = np.asarray(center, float)
    ax = np.asarray(axis, float)
    ax = ax / np.linalg.norm(ax)
    a = c - ax * thickness / 2.0
    b = c + ax * thickness / 2.0
    if bore > 0.0:
        return tube(name, a, b, od, wall=(od - bore) / 2.0)
    return tube(name, a, b, od)


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = np.asarray(q, float)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def quat_about_x(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2.0), math.sin(angle / 2.0), 0.0, 0.0])
