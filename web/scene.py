"""The 3D scene: floor, stands, the G1 (one node per body) and the object."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from datagen.sim.rotations import mat_to_quat
from web.robot_mesh import body_names, robot_meshes

log = logging.getLogger(__name__)

ROBOT_OPACITY_GHOST = 0.35
GHOST_RGB = (90, 160, 255)
OBJECT_RGB = (230, 160, 40)
HULL_RGB = (80, 200, 120)
FLOOR_RGB = (200, 200, 196)


class RobotNodes:
    """The G1 drawn with its real meshes, one frame node per body."""

    def __init__(self, scene, *, prefix: str = "/robot", ghost: bool = False) -> None:
        self.prefix = prefix
        self.bodies = body_names()
        self.root = scene.add_frame(prefix, show_axes=False)
        self.frames = [scene.add_frame(f"{prefix}/{b}", show_axes=False) for b in self.bodies]
        counts: dict[str, int] = {}
        for part in robot_meshes():
            j = counts.get(part.body, 0)
            counts[part.body] = j + 1
            scene.add_mesh_simple(
                f"{prefix}/{part.body}/mesh{j}", part.vertices, part.faces,
                color=GHOST_RGB if ghost else part.rgb,
                opacity=ROBOT_OPACITY_GHOST if ghost else None,
                cast_shadow=not ghost, receive_shadow=not ghost,
            )

    def set_pose(self, pos: np.ndarray, wxyz: np.ndarray) -> None:
        for b, h in enumerate(self.frames):
            h.position = pos[b]
            h.wxyz = wxyz[b]

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """The node poses as shown now: (B, 3) positions and (B, 4) quaternions."""
        return (np.array([h.position for h in self.frames]),
                np.array([h.wxyz for h in self.frames]))

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, v: bool) -> None:
        self.root.visible = v


class ObjectNodes:
    """The object's visual mesh, with its convex hulls as a toggleable child."""

    def __init__(self, scene, *, prefix: str = "/object", ghost: bool = False) -> None:
        self.scene = scene
        self.prefix = prefix
        self.ghost = ghost
        self.root = scene.add_frame(prefix, show_axes=False)
        self.hulls = scene.add_frame(f"{prefix}/hulls", show_axes=False, visible=False)
        self._nodes: list = []
        self.build_dir: Path | None = None
        self.grasps: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def set_build(self, build_dir: Path | None, *, dimensions=None) -> None:
        if build_dir is not None and build_dir == self.build_dir:
            return
        for n in self._nodes:
            n.remove()
        self._nodes = []
        self.build_dir = build_dir
        opacity = ROBOT_OPACITY_GHOST if self.ghost else None
        color = GHOST_RGB if self.ghost else OBJECT_RGB
        if build_dir is None:
            dims = tuple(float(d) for d in (dimensions or (0.1, 0.1, 0.1)))
            log.warning("no object build in the dataset; drawing a %s m box", dims)
            self._nodes.append(self.scene.add_box(f"{self.prefix}/box", color=color,
                                                  dimensions=dims, opacity=opacity))
            self.grasps = {}
            return
        from objects import load_build

        build = load_build(build_dir)
        vis = build.visual_mesh
        self._nodes.append(self.scene.add_mesh_simple(
            f"{self.prefix}/visual", np.asarray(vis.vertices), np.asarray(vis.faces),
            color=color, opacity=opacity, side="double"))
        if not self.ghost:
            for i, h in enumerate(build.hulls):
                self._nodes.append(self.scene.add_mesh_simple(
                    f"{self.prefix}/hulls/hull{i}", np.asarray(h.vertices), np.asarray(h.faces),
                    color=HULL_RGB, opacity=0.6, flat_shading=True))
        self.grasps = build.grasp_frames

    def set_pose(self, pose: np.ndarray) -> None:
        self.root.position = pose[:3]
        self.root.wxyz = pose[3:7]

    @property
    def show_hulls(self) -> bool:
        return bool(self.hulls.visible)

    @show_hulls.setter
    def show_hulls(self, v: bool) -> None:
        self.hulls.visible = v


@dataclass(frozen=True)
class BoxGeom:
    name: str
    size: np.ndarray  # full extents (3,)
    pos: np.ndarray
    wxyz: np.ndarray
    rgb: tuple[int, int, int]


def stand_boxes(stands: list[dict]) -> list[BoxGeom]:
    """World boxes of the stands recorded in ``meta/haul_episodes.jsonl``."""
    from datagen.sim.scene import StandSpec, add_stand

    if not stands:
        return []
    spec = mujoco.MjSpec()
    for st in stands:
        add_stand(spec, StandSpec.from_dict(st))
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    quats = mat_to_quat(d.geom_xmat.reshape(-1, 3, 3))
    return [BoxGeom(m.geom(g).name, 2 * m.geom_size[g].copy(), d.geom_xpos[g].copy(), quats[g],
                    tuple(int(round(255 * c)) for c in m.geom_rgba[g][:3]))
            for g in range(m.ngeom)]


class StaticScene:
    """Floor and stands, rebuilt when the episode changes."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self._floor = None
        self._grid = None
        self._stands: list = []
        scene.set_up_direction("+z")

    def set_episode(self, xy_min: np.ndarray, xy_max: np.ndarray, stands: list[dict]) -> None:
        center = (np.asarray(xy_min) + np.asarray(xy_max)) / 2
        size = float(np.max(np.asarray(xy_max) - np.asarray(xy_min))) + 6.0
        size = float(np.ceil(size))
        for n in (self._floor, self._grid, *self._stands):
            if n is not None:
                n.remove()
        self._floor = self.scene.add_box("/floor", color=FLOOR_RGB, dimensions=(size, size, 0.02),
                                         position=(center[0], center[1], -0.011),
                                         cast_shadow=False)
        self._grid = self.scene.add_grid("/floor_grid", width=size, height=size, plane="xy",
                                         position=(center[0], center[1], 0.001),
                                         cell_size=0.5, section_size=1.0)
        self._stands = [
            self.scene.add_box(f"/stands/{g.name}", color=g.rgb, dimensions=tuple(g.size),
                               position=g.pos, wxyz=g.wxyz)
            for g in stand_boxes(stands)
        ]

    @property
    def stand_names(self) -> list[str]:
        return [n.name for n in self._stands]
