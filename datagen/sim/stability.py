"""Static-stability figures: combined CoM, capture point, support polygon, margin.

The reference method calls an object unwieldy when the combined robot+object
capture point ξ = c + ċ/ω₀ (ω₀ = √(g/c_z)) leaves the support polygon of the
feet in contact. These functions are pure numpy on recorded states, so the
same code serves generation (per frame) and ``haul dataset info`` (per object).
"""

from __future__ import annotations

import math

import numpy as np

from datagen.sim.rotations import quat_rotate

GRAVITY = 9.81
# Sole corners of a G1 foot in its ankle-roll frame (the foot collision
# capsules of mjlab's MJCF span x -0.054..0.132, y ±0.026, sole at z -0.035).
SOLE_CORNERS = np.array(
    [[0.132, 0.026, -0.035], [0.132, -0.026, -0.035], [-0.054, -0.026, -0.035],
     [-0.054, 0.026, -0.035]]
)


def combined_com(robot_mass: float, robot_com: np.ndarray, object_mass: float | np.ndarray,
                 object_com: np.ndarray) -> np.ndarray:
    m = np.asarray(object_mass, dtype=float)[..., None]
    return (robot_mass * robot_com + m * object_com) / (robot_mass + m)


def capture_point(com: np.ndarray, com_vel: np.ndarray) -> np.ndarray:
    """Instantaneous capture point (x, y) on the ground."""
    omega = np.sqrt(GRAVITY / np.maximum(com[..., 2], 1e-3))
    return com[..., :2] + com_vel[..., :2] / omega[..., None]


def foot_corners(foot_pos: np.ndarray, foot_quat: np.ndarray) -> np.ndarray:
    """World xy of the sole corners: (..., 2 feet, 4 corners, 2)."""
    pts = foot_pos[..., :, None, :] + quat_rotate(foot_quat[..., :, None, :], SOLE_CORNERS)
    return pts[..., :2]


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points, monotone chain."""
    # A handful of points a frame: plain floats beat numpy scalars here.
    # Sorted by x, then y, without repeats.
    rows = sorted(set(map(tuple, np.round(points, 9).tolist())))
    if len(rows) <= 2:
        return np.array(rows, dtype=float).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in rows:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in rows[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1], dtype=float)


def support_polygon(corners: np.ndarray, contacts: np.ndarray) -> np.ndarray:
    """Hull of the sole corners of the feet in contact (both feet when none are)."""
    feet = [i for i in range(2) if contacts[i]] or [0, 1]
    return _hull(corners[feet].reshape(-1, 2))


def signed_margins(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distances from points (M, 2) to a convex CCW polygon's boundary: positive
    inside, negative outside."""
    points = np.atleast_2d(points)
    if len(polygon) == 0:
        return np.full(len(points), np.nan)
    if len(polygon) == 1:
        return -np.linalg.norm(points - polygon[0], axis=1)
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    if len(polygon) == 2:
        a, b = a[:1], b[:1]
    ab = b - a  # (E, 2)
    ap = points[:, None, :] - a[None]  # (M, E, 2)
    t = np.clip(np.sum(ap * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)
    if len(polygon) < 3:
        return -d
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = np.all(cross >= 0, axis=1)
    return np.where(inside, d, -d)


def signed_margin(point: np.ndarray, polygon: np.ndarray) -> float:
    return float(signed_margins(np.asarray(point)[None], polygon)[0])


def _padded_edges(points: np.ndarray, polygons: list[np.ndarray]):
    """Each frame's polygon edges, padded to one count, against its points (F, M, 2):
    (vertices a (F, 1, E, 2), edges ab (F, 1, E, 2), a→point (F, M, E, 2), the
    frames whose polygon has fewer than 3 vertices).

    A polygon is padded by repeating its last vertex: that adds zero-length
    edges, which change neither the nearest boundary point nor the inside test."""
    F = len(polygons)
    E = max((len(p) for p in polygons), default=1)
    a = np.zeros((F, max(E, 1), 2))
    small = []
    for i, poly in enumerate(polygons):
        if len(poly) < 3:
            small.append(i)
            continue
        a[i, :len(poly)] = poly
        a[i, len(poly):] = poly[-1]
    ab = (np.roll(a, -1, axis=1) - a)[:, None]
    ap = points[:, :, None, :] - a[:, None]
    return a[:, None], ab, ap, small


def frame_margins(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """``signed_margins`` of each frame's points (F, M, 2) to that frame's polygon,
    all frames at once: (F, M)."""
    a, ab, ap, small = _padded_edges(points, polygons)
    t = np.clip(np.sum(ap * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    closest = a + t[..., None] * ab
    d = np.linalg.norm(points[:, :, None, :] - closest, axis=-1).min(axis=2)
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
    out = np.where(np.all(cross >= 0, axis=2), d, -d)
    for i in small:
        out[i] = signed_margins(points[i], polygons[i])
    return out


def frame_outside(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Whether each frame's points (F, M, 2) have a negative ``signed_margins`` to
    that frame's polygon: (F, M). Only the inside test, no distances (a point
    outside is strictly right of an edge, so its distance is positive)."""
    _, ab, ap, small = _padded_edges(points, polygons)
    out = ~np.all(ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0] >= 0, axis=2)
    for i in small:
        out[i] = signed_margins(points[i], polygons[i]) < 0
    return out


def margins(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Signed margin of each frame's point (F, 2) to that frame's polygon."""
    if len(points) != len(polygons):
        raise ValueError(f"{len(points)} points but {len(polygons)} polygons")
    return frame_margins(np.asarray(points, dtype=float)[:, None, :], polygons)[:, 0]


#: The share of its balanced frames an object's weight must tip for its
#: critical mass (``critical_mass``).
CRITICAL_SHARE = 0.5


def frame_critical_masses(
    *,
    robot_mass: float,
    robot_com: np.ndarray,
    robot_com_vel: np.ndarray,
    object_com: np.ndarray,
    object_com_vel: np.ndarray,
    polygons: list[np.ndarray],
    max_mass: float = 30.0,
    step: float = 0.1,
) -> np.ndarray:
    """Per frame, the smallest object mass (kg, on a ``step`` grid) at which the
    combined capture point leaves that frame's polygon (``inf`` if not up to
    ``max_mass``), for the frames balanced without the object. Walking, the
    robot's own capture point leaves a single foot's polygon at every step, so
    frames where it is already outside without the object are left out."""
    masses = np.arange(0.0, max_mass + step / 2, step)
    out: list[np.ndarray] = []
    chunk = 256  # frames at a time: (chunk, masses, edges, 2) work arrays stay small
    for s in range(0, len(polygons), chunk):
        sl = slice(s, s + chunk)
        c = combined_com(robot_mass, robot_com[sl, None], masses, object_com[sl, None])
        cv = combined_com(robot_mass, robot_com_vel[sl, None], masses, object_com_vel[sl, None])
        outside = frame_outside(capture_point(c, cv), polygons[sl])  # (frames, masses)
        ok = ~outside[:, 0]  # balanced without the object
        tips = np.any(outside[ok], axis=1)
        out.append(np.where(tips, masses[np.argmax(outside[ok], axis=1)], np.inf))
    return np.concatenate(out) if out else np.zeros(0)


def critical_mass(per_frame: np.ndarray, frames: int, *, share: float = CRITICAL_SHARE
                  ) -> tuple[float, float]:
    """The smallest of ``frame_critical_masses`` (``per_frame``, of an episode of
    ``frames`` frames) at which the combined capture point leaves the support
    polygon in at least ``share`` of the frames the robot balances alone;
    ``inf`` when there are none. Returns (critical mass, fraction of frames used).

    Along a walk some frames always balance on an edge, where a tenth of a
    kilogram tips them; a figure over a share of the frames says what mass makes
    the carry unbalanced rather than where the gait came closest to the edge
    (a ``share`` of one frame gives that closest frame's)."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share must be in (0, 1], got {share}")
    used = len(per_frame) / max(frames, 1)
    if not len(per_frame):
        return float("inf"), used
    k = max(0, math.ceil(share * len(per_frame) - 1e-9) - 1)
    return float(np.sort(per_frame)[k]), used
