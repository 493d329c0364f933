"""Bimanual grasp candidates for any mesh, and the carry pose each implies.

The G1 carries with both palms level in front of it, palm frames aligned with
its heading frame (x forward, y left, z up), as for the catalog's scaffold
frame. So a grasp candidate is a *carry orientation* of the object (one of the
24 rotations that map the mesh's axes onto the carry frame's) and two palm
points on it: the left one ``separation`` to the left of the right one, at the
same height and depth. Palm points come from the mesh's cross-section at each
hand's lateral station:

- **bar**: a section no wider than a hand's wrap (``WRAP``): the palm at its
  centre, around the bar (tubes, rungs, ledgers, handles);
- **top edge** / **near edge**: the top or the robot-facing rim of a larger
  section, where that rim is thin enough to wrap (boards, panels, sheets);

with the stations centred on the centre of mass (so the load splits evenly
between the hands), or at the object's two lateral ends when it is narrow
enough to hold by its opposite edges;

- **ends**: an object too narrow for the hands to hold it from above or around
  (a part shorter than the smallest hand separation) is squeezed between the
  palms pressed on its two lateral end faces, the palm centres just outside
  them at the faces' centres.

Each candidate carries a geometric cost (lower is better) made of the moment
of the load about the hands, the reach the carry pose needs to keep the
object clear of the torso and the legs' swing, its clearance of the floor, how
much of it blocks the line of sight, and the hand separation's distance from
the comfortable one. What only a simulation can tell (the arms' reach under
IK, collisions over the gait) is checked on the rig by
``datagen.sim.carry_plan``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from .catalog import HAND_SEPARATION, HAND_SEPARATION_RANGE

#: A G1 hand wraps a section up to this wide (m): a bar, or a rim this thick.
WRAP = 0.07
#: How deep into a rim the palm centre sits (m).
RIM_INSET = 0.02
#: Half-width of a hand's lateral station (m): the slab whose section it grips.
STATION_HALF = 0.012
SEPARATIONS = (0.36, 0.40, 0.42, 0.45, 0.48)
#: Hands may differ this much in height or depth (m) and still count as level.
LEVEL_TOL = 0.03

# Carry-pose envelope in the heading frame (m), from the scaffold frame's
# measured pose (hands 0.40 m ahead, 0.92 m up) and the G1's arm reach.
HANDS_X = (0.30, 0.50)
HANDS_Z = (0.80, 1.00)
HANDS_Z_DEFAULT = 0.92
#: The grasp midpoint's pose when no plan gives one: the scaffold frame's measured pose.
FALLBACK_HANDS = (0.40, 0.0, HANDS_Z_DEFAULT)
#: Nothing of the object behind this x (m) at torso height (z above LEG_TOP)...
TORSO_FRONT = 0.20
#: ...nor behind this x below it, where knees and feet swing forward.
LEG_FRONT = 0.34
LEG_TOP = 0.70
FLOOR_CLEARANCE = 0.10
#: Object above this height within the head's width blocks the line of sight.
SIGHT_Z = 1.15
SIGHT_HALF_WIDTH = 0.25

KIND_COST = {"bar": 0.0, "top-edge": 0.02, "near-edge": 0.04, "ends": 0.06}
#: An end grasp's palm centre sits this far outside the end face (m): the hand's
#: collision capsule radius, so the palm rests on the face.
END_OUT = 0.035
#: End faces whose common area (seen along the hands' axis) is narrower than this
#: (m) in either direction give the palms nothing to press on together.
END_FACE_MIN = 0.02


@dataclass(frozen=True)
class GraspCandidate:
    """One carry orientation and palm pair, in the rotated, bounding-box-centred frame."""

    rotation: np.ndarray  # 3x3, input object frame -> carry frame (an axis permutation)
    left: np.ndarray  # (3,) left palm position
    right: np.ndarray  # (3,) right palm position
    kind: str  # "bar", "top-edge", "near-edge"
    hands: np.ndarray  # (3,) grasp midpoint in the heading frame at the carry pose
    costs: dict[str, float] = field(default_factory=dict)

    @property
    def separation(self) -> float:
        return float(self.left[1] - self.right[1])

    @property
    def cost(self) -> float:
        return float(sum(self.costs.values()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "rotation": np.round(self.rotation, 9).tolist(),
            "left": np.round(self.left, 6).tolist(),
            "right": np.round(self.right, 6).tolist(),
            "kind": self.kind,
            "orientation": rotation_label(self.rotation),
            "separation": round(self.separation, 6),
            "hands": np.round(self.hands, 6).tolist(),
            "costs": {k: round(v, 6) for k, v in self.costs.items()},
            "cost": round(self.cost, 6),
        }


def axis_rotations() -> list[np.ndarray]:
    """The 24 proper rotations that map coordinate axes onto coordinate axes,
    the identity first."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            r = np.zeros((3, 3))
            for row, (col, sgn) in enumerate(zip(perm, signs, strict=True)):
                r[row, col] = sgn
            if np.linalg.det(r) > 0:
                out.append(r)
    out.sort(key=lambda r: -np.trace(r))
    return out


def _clusters(xz: np.ndarray, radius: float) -> list[np.ndarray]:
    """Connected groups of section points (a bar's ring, a board's outline): points
    closer than about ``radius`` join, found as labelled cells of an occupancy grid."""
    from scipy import ndimage

    if len(xz) == 0:
        return []
    cell = radius / 2
    idx = np.floor((xz - xz.min(axis=0)) / cell).astype(int)
    grid = np.zeros(idx.max(axis=0) + 1, bool)
    grid[idx[:, 0], idx[:, 1]] = True
    grid = ndimage.binary_dilation(grid, np.ones((3, 3), bool))
    labels, count = ndimage.label(grid, np.ones((3, 3), int))
    of_point = labels[idx[:, 0], idx[:, 1]]
    return [xz[of_point == k] for k in range(1, count + 1) if np.sum(of_point == k) >= 3]


def _runs(x: np.ndarray, *, gap: float) -> list[np.ndarray]:
    """``x`` sorted and split wherever consecutive values are more than ``gap`` apart."""
    xs = np.sort(x)
    return np.split(xs, np.nonzero(np.diff(xs) > gap)[0] + 1) if len(xs) else []


def _section_grasps(section: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Palm points (x, z) a hand can wrap on one station's section."""
    out: list[tuple[str, np.ndarray]] = []
    for c in _clusters(section, radius=0.02):
        lo, hi = c.min(axis=0), c.max(axis=0)
        if np.all(hi - lo <= WRAP):
            out.append(("bar", (lo + hi) / 2))
            continue
        # A section's top can hold several rims (a tub's near and far walls):
        # each run of top points no wider than a wrap is one.
        top = c[c[:, 1] > hi[1] - 0.03]
        for rim in _runs(top[:, 0], gap=0.02):
            if np.ptp(rim) <= WRAP:
                out.append(("top-edge", np.array([rim.mean(), hi[1] - RIM_INSET])))
        near = c[c[:, 0] < lo[0] + 0.03]
        if np.ptp(near[:, 1]) <= WRAP:
            out.append(("near-edge", np.array([lo[0] + RIM_INSET, near[:, 1].mean()])))
    return out


def _stations(y: np.ndarray, com_y: float) -> list[tuple[float, float]]:
    """(left y, right y) pairs: centred on the CoM, or at the two lateral ends."""
    lo, hi = float(y.min()) + 0.02, float(y.max()) - 0.02
    out = [(com_y + s / 2, com_y - s / 2) for s in SEPARATIONS
           if com_y - s / 2 >= lo and com_y + s / 2 <= hi]
    ends = (hi - 0.01, lo + 0.01)
    if HAND_SEPARATION_RANGE[0] <= ends[0] - ends[1] <= HAND_SEPARATION_RANGE[1] + 0.05:
        out.append(ends)
    return out


def _end_grasp(p: np.ndarray, end_section) -> tuple[np.ndarray, np.ndarray] | None:
    """Palm points (left, right) squeezing the object between its two lateral end faces,
    or ``None`` when the separation that needs is out of range or the faces share too
    little area to press on. ``end_section(y)`` is the (x, z) section outline at
    lateral ``y``. The palms face each other on one line through the faces' common
    area, so the squeeze forces oppose."""
    lo, hi = float(p[:, 1].min()), float(p[:, 1].max())
    sep = hi - lo + 2 * END_OUT
    if not HAND_SEPARATION_RANGE[0] <= sep <= HAND_SEPARATION_RANGE[1]:
        return None
    low, high = np.full(2, -np.inf), np.full(2, np.inf)
    for y in (hi - 0.01, lo + 0.01):
        c = end_section(y)
        if len(c) < 3:
            return None
        low, high = np.maximum(low, c.min(axis=0)), np.minimum(high, c.max(axis=0))
    if np.any(high - low < END_FACE_MIN):
        return None
    x, z = (low + high) / 2
    return np.array([x, hi + END_OUT, z]), np.array([x, lo - END_OUT, z])


def carry_hands(points: np.ndarray, mid: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Grasp midpoint in the heading frame that keeps ``points`` (carry frame) clear of
    the torso, the legs' swing and the floor, as close to the body as that allows;
    ``None`` and why when no pose in the envelope does."""
    rel = points - mid
    z_h = HANDS_Z_DEFAULT
    low = float(rel[:, 2].min())
    if z_h + low < FLOOR_CLEARANCE:
        z_h = FLOOR_CLEARANCE - low
    if z_h > HANDS_Z[1] + 1e-9:
        return None, f"reaches {-low:.2f} m below the hands: more than the carry height allows"
    z_h = max(z_h, HANDS_Z[0])
    z = rel[:, 2] + z_h
    front = np.where(z > LEG_TOP, TORSO_FRONT, LEG_FRONT)
    x_h = max(HANDS_X[0], float(np.max(front - rel[:, 0])))
    if x_h > HANDS_X[1] + 1e-9:
        return None, (f"reaches {100 * (x_h - HANDS_X[1]):.1f} cm further back than the arms "
                      "can hold it clear of the body and legs")
    return np.array([x_h, 0.0, z_h]), ""


def _costs(points: np.ndarray, com: np.ndarray, mid: np.ndarray, hands: np.ndarray,
           kind: str, separation: float) -> dict[str, float]:
    world = points - mid + hands
    sight = (world[:, 2] > SIGHT_Z) & (np.abs(world[:, 1]) < SIGHT_HALF_WIDTH)
    return {
        # Lever arms of the load about the hands (m): lateral imbalance loads one
        # wrist, forward offset both; a CoM above the hands must be balanced.
        "com_lateral": 2.0 * abs(com[1] - mid[1]),
        "com_forward": 1.0 * abs(com[0] - mid[0]),
        "com_above": 0.5 * max(0.0, com[2] - mid[2]),
        "reach": 1.0 * (hands[0] - HANDS_X[0]),
        "sight": 0.5 * float(np.mean(sight)),
        "separation": 0.5 * abs(separation - HAND_SEPARATION),
        "kind": KIND_COST[kind],
    }


def section_outline(mesh: trimesh.Trimesh, normal: np.ndarray, y: float, *,
                    step: float = 0.01) -> np.ndarray:
    """The mesh's cross-section outline in the plane ``normal · p = y`` (mesh frame), as
    3D points at most ``step`` apart (faces lying in the plane are not cut)."""
    segs = trimesh.intersections.mesh_plane(mesh, plane_normal=normal,
                                            plane_origin=np.asarray(normal) * y)
    if len(segs) == 0:
        return np.zeros((0, 3))
    a, b = segs[:, 0], segs[:, 1]
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k + 1) / k for k in n])
    i = np.repeat(np.arange(len(segs)), n + 1)
    return a[i] + (b[i] - a[i]) * t[:, None]


def section_points(mesh: trimesh.Trimesh, rot: np.ndarray, y: float, *,
                   step: float = 0.01) -> np.ndarray:
    """The cross-section outline of ``mesh`` turned by ``rot``, in the plane at lateral
    position ``y``, as (x, z) points at most ``step`` apart. The plane is cut in the
    mesh's own frame: no rotated copy is made."""
    return section_outline(mesh, rot[1], y, step=step) @ rot[[0, 2]].T


def grasp_candidates(
    mesh: trimesh.Trimesh, com: np.ndarray, *, samples: int = 20000, limit: int = 12
) -> tuple[list[GraspCandidate], list[str]]:
    """Ranked grasp candidates for ``mesh`` (bounding-box-centred object frame, CoM
    ``com`` in it), and one line per carry orientation that gave none, saying why."""
    pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=0)
    pts = np.asarray(pts, float)
    found: list[GraspCandidate] = []
    rejected: list[str] = []
    # The four orientations that share a lateral axis cut the same sections.
    outlines: dict[tuple[tuple[float, ...], float], np.ndarray] = {}

    def section(rot: np.ndarray, y: float) -> np.ndarray:
        key = (tuple(rot[1]), y)
        if key not in outlines:
            outlines[key] = section_outline(mesh, rot[1], y)
        return outlines[key] @ rot[[0, 2]].T

    for rot in axis_rotations():
        p = pts @ rot.T
        c = rot @ com
        label = rotation_label(rot)
        stations = _stations(p[:, 1], float(c[1]))
        ends = _end_grasp(p, lambda y, rot=rot: section(rot, y))
        if not stations and ends is None:
            width = float(np.ptp(p[:, 1]))
            rejected.append(
                f"{label}: {width:.2f} m across the hands, too narrow for a "
                f"{HAND_SEPARATION_RANGE[0]:.2f} m hand separation and its end faces "
                "too small or offset to squeeze"
                if width - 0.06 < HAND_SEPARATION_RANGE[0] else
                f"{label}: the centre of mass is too near one end for hands centred on it")
            continue
        before = len(found)
        why = ""
        if ends is not None:
            left, right = ends
            mid = (left + right) / 2
            hands, why = carry_hands(p, mid)
            if hands is not None:
                found.append(GraspCandidate(
                    rotation=rot, left=left, right=right, kind="ends", hands=hands,
                    costs=_costs(p, c, mid, hands, "ends", left[1] - right[1])))
        for yl, yr in stations:
            gl = _section_grasps(section(rot, yl))
            gr = _section_grasps(section(rot, yr))
            for (kl, xl), (kr, xr) in itertools.product(gl, gr):
                if kl != kr or np.any(np.abs(xl - xr) > LEVEL_TOL):
                    continue
                left = np.array([xl[0], yl, xl[1]])
                right = np.array([xr[0], yr, xr[1]])
                mid = (left + right) / 2
                hands, reason = carry_hands(p, mid)
                if hands is None:
                    why = reason
                    continue
                found.append(GraspCandidate(
                    rotation=rot, left=left, right=right, kind=kl, hands=hands,
                    costs=_costs(p, c, mid, hands, kl, yl - yr)))
        if len(found) == before:
            rejected.append(f"{label}: " + (why or "no level pair of wrappable sections "
                                            "(bars or rims) at the hands' stations"))
    found.sort(key=lambda g: g.cost)
    return _distinct(found)[:limit], rejected


def _distinct(cands: list[GraspCandidate]) -> list[GraspCandidate]:
    """Drop candidates that repeat a better one's orientation, kind and palms within 2 cm."""
    out: list[GraspCandidate] = []
    for g in cands:
        if not any(np.allclose(g.rotation, h.rotation) and g.kind == h.kind
                   and np.linalg.norm(g.left - h.left) < 0.02
                   and np.linalg.norm(g.right - h.right) < 0.02 for h in out):
            out.append(g)
    return out


def rotation_label(rot: np.ndarray) -> str:
    """Which input axes become the carry frame's x, y, z (e.g. 'x=+z y=-x z=+y')."""
    names = "xyz"
    parts = []
    for row, out_axis in enumerate(names):
        col = int(np.argmax(np.abs(rot[row])))
        parts.append(f"{out_axis}={'+' if rot[row, col] > 0 else '-'}{names[col]}")
    return "carry " + " ".join(parts)

