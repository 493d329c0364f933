"""Shared helpers for the objects tests (imported by the other test_objects_* modules)."""

from __future__ import annotations

import numpy as np
import trimesh


def _ear_clip(poly: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangulate a simple counter-clockwise polygon by ear clipping."""
    idx = list(range(len(poly)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, m = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i], poly[j], poly[m]
            if cross(a, b, c) <= 1e-12:
                continue
            inside = False
            for q in idx:
                if q in (i, j, m):
                    continue
                p = poly[q]
                if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i, j, m))
                idx.pop(k)
                break
        else:
            raise ValueError("polygon is not simple")
    tris.append(tuple(idx))
    return tris


def prism(poly_yz, depth: float) -> trimesh.Trimesh:
    """A closed prism: a simple polygon in the y-z plane extruded along x by ``depth``."""
    poly = np.asarray(poly_yz, float)
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if area < 0:
        poly = poly[::-1]
    n = len(poly)
    tris = np.array(_ear_clip(poly))
    v = np.vstack(
        [
            np.column_stack([np.full(n, -depth / 2), poly]),
            np.column_stack([np.full(n, depth / 2), poly]),
        ]
    )
    faces = [tris[:, ::-1], tris + n]
    for i in range(n):
        j = (i + 1) % n
        faces.append([[i, j, j + n], [i, j + n, i + n]])
    m = trimesh.Trimesh(v, np.vstack(faces), process=True)
    trimesh.repair.fix_normals(m)
    return m


def u_shape(width: float = 0.6, height: float = 0.35, bar: float = 0.04, depth: float = 0.04):
    """A manifold U (a handle-like bracket) in the y-z plane."""
    w, h, b = width / 2, height, bar
    return prism(
        [(-w, 0), (w, 0), (w, h), (w - b, h), (w - b, b), (-w + b, b), (-w + b, h), (-w, h)],
        depth,
    )


FAST_COACD = {"mcts_iterations": 60, "mcts_nodes": 15, "preprocess_resolution": 40}


def test_u_shape_is_a_closed_solid():
    m = u_shape(0.6, 0.35, 0.04, 0.04)
    assert m.is_watertight and m.is_winding_consistent
    area = 0.6 * 0.04 + 2 * 0.04 * (0.35 - 0.04)
    assert abs(m.volume - area * 0.04) < 1e-12
