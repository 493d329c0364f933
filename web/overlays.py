"""Toggleable 3D overlays drawn over the robot: grasp frames and IK targets,
foot contacts, balance (CoM, capture point, support polygon coloured by
margin), the object's trajectory, and joint-torque saturation."""

from __future__ import annotations

import logging

import numpy as np
import trimesh

from datagen.sim import g1, stability
from datagen.sim.rotations import quat_mul, quat_rotate
from web.episode_store import Episode
from web.robot_mesh import RobotTrajectory

log = logging.getLogger(__name__)

GREEN = np.array([40, 200, 80])
RED = np.array([230, 50, 40])
GREY = np.array([150, 150, 150])
SATURATION_WARN = 0.8  # |τ| / limit above which a joint is highlighted
SATURATION_HARD = 0.98


def margin_rgb(margin: float, *, scale: float = 0.05) -> tuple[int, int, int]:
    """Red outside the support polygon, green well inside, blended in between."""
    if not np.isfinite(margin):
        return tuple(int(c) for c in GREY)
    t = float(np.clip((margin + scale) / (2 * scale), 0.0, 1.0))
    return tuple(int(c) for c in (1 - t) * RED + t * GREEN)


def _loop_segments(poly_xy: np.ndarray, z: float) -> np.ndarray:
    pts = np.column_stack([poly_xy, np.full(len(poly_xy), z)])
    if len(pts) == 1:
        pts = np.vstack([pts, pts + [0.01, 0, 0]])
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


class Overlay:
    """One overlay: a root frame node whose visibility is the toggle."""

    name = "overlay"
    label = "overlay"
    default = True

    def __init__(self, scene) -> None:
        self.scene = scene
        self.root = scene.add_frame(f"/overlays/{self.name}", show_axes=False,
                                    visible=self.default)
        self.ep: Episode | None = None
        self.traj: RobotTrajectory | None = None
        self._k = -1

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, v: bool) -> None:
        self.root.visible = bool(v)
        if v and self.ep is not None and self._k >= 0 and self.available:
            self._update(self._k)

    @property
    def available(self) -> bool:
        return True

    def set_episode(self, ep: Episode, traj: RobotTrajectory) -> None:
        self.ep, self.traj = ep, traj
        self._k = -1
        self._build()

    def update(self, k: int) -> None:
        self._k = k
        if self.visible and self.available:
            self._update(k)

    def _build(self) -> None:  # per-episode nodes
        pass

    def _update(self, k: int) -> None:
        pass


class GraspOverlay(Overlay):
    """Palm frames, their IK targets and the object's grasp frames, with a line
    from palm to target."""

    name = "grasp"
    label = "grasp frames + IK targets"

    def __init__(self, scene) -> None:
        super().__init__(scene)
        p = f"/overlays/{self.name}"
        self.palms = [scene.add_frame(f"{p}/palm_{s}", axes_length=0.08, axes_radius=0.004)
                      for s in ("left", "right")]
        self.targets = [scene.add_frame(f"{p}/target_{s}", axes_length=0.05, axes_radius=0.007,
                                        origin_color=(255, 0, 255)) for s in ("left", "right")]
        self.grasps = [scene.add_frame(f"{p}/grasp_{s}", axes_length=0.04, axes_radius=0.002,
                                       origin_radius=0.006, origin_color=(255, 255, 0))
                       for s in ("left", "right")]
        self.lines = scene.add_line_segments(f"{p}/error", np.zeros((2, 2, 3)),
                                             colors=(255, 0, 255), line_width=3.0)
        self.object_grasps: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def available(self) -> bool:
        return self.ep is not None and self.ep.get("observation.hand_poses") is not None

    def _update(self, k: int) -> None:
        ep = self.ep
        hands = ep.get("observation.hand_poses")
        targets = ep.get("observation.grasp_targets")
        if hands is None:
            return
        hp = hands[k].reshape(2, 7)
        tp = targets[k].reshape(2, 7) if targets is not None else hp
        for i in range(2):
            self.palms[i].position, self.palms[i].wxyz = hp[i, :3], hp[i, 3:]
            self.targets[i].position, self.targets[i].wxyz = tp[i, :3], tp[i, 3:]
        self.lines.points = np.stack([hp[:, :3], tp[:, :3]], axis=1)
        obj = ep.get("observation.object_pose")
        for i, side in enumerate(("left", "right")):
            g = self.object_grasps.get(side)
            node = self.grasps[i]
            node.visible = g is not None and obj is not None
            if g is not None and obj is not None:
                node.position = obj[k, :3] + quat_rotate(obj[k, 3:7], g[0])
                node.wxyz = quat_mul(obj[k, 3:7], g[1])


class ContactOverlay(Overlay):
    """Sole outlines of both feet: green in contact, grey in the air."""

    name = "contacts"
    label = "foot contacts"

    def __init__(self, scene) -> None:
        super().__init__(scene)
        self.lines = scene.add_line_segments(f"/overlays/{self.name}/soles",
                                             np.zeros((8, 2, 3)), colors=(150, 150, 150),
                                             line_width=4.0)
        self.contact = np.zeros(2, bool)

    @property
    def available(self) -> bool:
        return self.ep is not None and self.ep.get("observation.foot_poses") is not None

    def _update(self, k: int) -> None:
        fp = self.ep.get("observation.foot_poses")[k].reshape(2, 7)
        c = self.ep.get("observation.contacts")
        self.contact = (c[k] > 0.5) if c is not None else np.zeros(2, bool)
        corners = stability.foot_corners(fp[:, :3], fp[:, 3:])  # (2, 4, 2)
        segs = np.concatenate([_loop_segments(corners[i], 0.004) for i in range(2)])
        cols = np.concatenate([np.broadcast_to(GREEN if self.contact[i] else GREY, (4, 2, 3))
                               for i in range(2)])
        self.lines.points = segs
        self.lines.colors = cols.astype(np.uint8)


class BalanceOverlay(Overlay):
    """Combined CoM (and its ground projection), capture point, and the support
    polygon of the feet in contact, coloured by the capture point's margin."""

    name = "balance"
    label = "CoM, capture point, support polygon"

    def __init__(self, scene) -> None:
        super().__init__(scene)
        p = f"/overlays/{self.name}"
        self.com = scene.add_icosphere(f"{p}/com", radius=0.03, color=(255, 200, 0),
                                       subdivisions=2, cast_shadow=False)
        self.com_ground = scene.add_icosphere(f"{p}/com_ground", radius=0.015,
                                              color=(255, 200, 0), subdivisions=1)
        self.capture = scene.add_icosphere(f"{p}/capture_point", radius=0.025,
                                           color=(0, 120, 255), subdivisions=2)
        self.plumb = scene.add_line_segments(f"{p}/plumb", np.zeros((1, 2, 3)),
                                             colors=(255, 200, 0), line_width=2.0)
        self.polygon = scene.add_line_segments(f"{p}/support", np.zeros((3, 2, 3)),
                                               colors=tuple(GREEN), line_width=5.0)
        self.margin = float("nan")
        self.polygon_xy = np.zeros((0, 2))

    @property
    def available(self) -> bool:
        return self.ep is not None and self.ep.get("observation.com") is not None

    def _update(self, k: int) -> None:
        ep = self.ep
        com = ep.get("observation.com")[k]
        self.com.position = com
        self.com_ground.position = (com[0], com[1], 0.003)
        self.plumb.points = np.array([[com, [com[0], com[1], 0.003]]])
        cp = ep.get("observation.capture_point")
        if cp is not None:
            self.capture.position = (cp[k, 0], cp[k, 1], 0.003)
        m = ep.get("observation.support_margin")
        self.margin = float(m[k, 0]) if m is not None else float("nan")
        fp = ep.get("observation.foot_poses")
        if fp is not None:
            f = fp[k].reshape(2, 7)
            c = ep.get("observation.contacts")
            contact = (c[k] > 0.5) if c is not None else np.ones(2, bool)
            poly = stability.support_polygon(stability.foot_corners(f[:, :3], f[:, 3:]), contact)
            self.polygon_xy = poly
            segs = _loop_segments(poly, 0.006)
            self.polygon.points = segs
            self.polygon.colors = np.broadcast_to(
                np.array(margin_rgb(self.margin), np.uint8), segs.shape).copy()


class TraceOverlay(Overlay):
    """The object's whole path as a polyline, coloured from start (light) to end."""

    name = "trace"
    label = "object trajectory"
    max_points = 2000

    def __init__(self, scene) -> None:
        super().__init__(scene)
        self.lines = None
        self.n_points = 0

    @property
    def available(self) -> bool:
        return self.ep is not None and self.ep.get("observation.object_pose") is not None

    def _build(self) -> None:
        if self.lines is not None:
            self.lines.remove()
            self.lines = None
        if not self.available:
            return
        p = self.ep.get("observation.object_pose")[:, :3]
        step = max(1, int(np.ceil(len(p) / self.max_points)))
        p = np.vstack([p[::step], p[-1:]])
        self.n_points = len(p)
        t = np.linspace(0, 1, len(p) - 1)[:, None]
        cols = ((1 - t) * np.array([255, 230, 150]) + t * np.array([200, 60, 0])).astype(np.uint8)
        self.lines = self.scene.add_line_segments(
            f"/overlays/{self.name}/path", np.stack([p[:-1], p[1:]], axis=1),
            colors=np.repeat(cols[:, None], 2, axis=1), line_width=2.0)


class SaturationOverlay(Overlay):
    """A sphere on each joint whose |torque| nears its effort limit: orange from
    80 %, red at the limit."""

    name = "saturation"
    label = "torque saturation"

    def __init__(self, scene) -> None:
        super().__init__(scene)
        self.limit = g1.actuator_constants().effort_limit
        ball = trimesh.creation.icosphere(subdivisions=1, radius=0.035)
        n = g1.NUM_JOINTS
        self.balls = scene.add_batched_meshes_simple(
            f"/overlays/{self.name}/joints", np.asarray(ball.vertices), np.asarray(ball.faces),
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (n, 1)), batched_positions=np.zeros((n, 3)),
            batched_scales=np.zeros(n), batched_colors=np.tile(RED, (n, 1)), lod="off",
            cast_shadow=False)
        self.ratio = np.zeros(n)
        self.saturated: list[str] = []

    @property
    def available(self) -> bool:
        return self.ep is not None and self.ep.get("observation.effort") is not None

    def _update(self, k: int) -> None:
        tau = self.ep.get("observation.effort")[k]
        self.ratio = np.abs(tau) / self.limit
        hot = self.ratio >= SATURATION_WARN
        self.saturated = [g1.JOINT_NAMES[j] for j in np.flatnonzero(hot)]
        cols = np.where((self.ratio >= SATURATION_HARD)[:, None], RED, [255, 150, 0])
        self.balls.batched_positions = self.traj.joint_anchor[k].astype(np.float32)
        self.balls.batched_scales = np.where(hot, 0.6 + 0.6 * np.clip(self.ratio, 0, 1),
                                             0.0).astype(np.float32)
        self.balls.batched_colors = cols.astype(np.uint8)


FORCE_SCALE = 0.01  # m of arrow per N: the hands' share of a 5 kg frame is about 25 cm
TORQUE_SCALE = 0.05  # m of arrow per N·m
ARROW_HEAD = 0.25  # head length as a share of the arrow


def arrows(origins: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Line segments (3 per arrow, (3k, 2, 3)) drawing ``vectors`` from
    ``origins`` with a two-stroke head in the plane of the arrow and world z."""
    out = []
    for o, v in zip(origins, vectors, strict=True):
        tip = o + v
        length = float(np.linalg.norm(v))
        side = np.cross(v, [0.0, 0.0, 1.0])
        if np.linalg.norm(side) < 1e-9 * max(length, 1e-9):
            side = np.cross(v, [1.0, 0.0, 0.0])
        side = side / max(np.linalg.norm(side), 1e-12) * ARROW_HEAD * length * 0.5
        back = tip - ARROW_HEAD * v
        out += [(o, tip), (tip, back + side), (tip, back - side)]
    return np.asarray(out, dtype=np.float32).reshape(-1, 2, 3)


class WrenchOverlay(Overlay):
    """Heavy demonstrations: each hand's force on the object (red, 1 cm per N)
    and torque (blue, 5 cm per N·m) as arrows from the palm."""

    name = "wrench"
    label = "wrist loads (force, torque)"

    def __init__(self, scene) -> None:
        super().__init__(scene)
        p = f"/overlays/{self.name}"
        self.force = scene.add_line_segments(f"{p}/force", np.zeros((6, 2, 3)),
                                             colors=(230, 40, 40), line_width=4.0)
        self.torque = scene.add_line_segments(f"{p}/torque", np.zeros((6, 2, 3)),
                                              colors=(40, 90, 230), line_width=2.5)

    @property
    def available(self) -> bool:
        return (self.ep is not None and self.ep.get("observation.wrist_wrench") is not None
                and self.ep.get("observation.hand_poses") is not None)

    def _update(self, k: int) -> None:
        w = self.ep.get("observation.wrist_wrench")[k].reshape(2, 6)
        palms = self.ep.get("observation.hand_poses")[k].reshape(2, 7)[:, :3]
        self.force.points = arrows(palms, FORCE_SCALE * w[:, :3])
        self.torque.points = arrows(palms, TORQUE_SCALE * w[:, 3:])


OVERLAYS: tuple[type[Overlay], ...] = (GraspOverlay, ContactOverlay, BalanceOverlay,
                                       TraceOverlay, SaturationOverlay, WrenchOverlay)
