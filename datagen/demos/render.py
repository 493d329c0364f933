"""Offscreen camera streams of recorded episodes, rendered with MuJoCo.

Rendering works from *recorded states* after an episode (root pose, joint
positions, object pose → ``mj_kinematics`` → render), so it never touches the
episode runner and can be re-run on any finished dataset.

The G1's visual meshes (≈ 393k faces) render at ≈ 9 frames/s at 224×224 on a
CPU rasterizer (Mesa llvmpipe). The render model therefore replaces every mesh
with a vertex-clustered copy (about 12k faces for the whole robot) and turns off
shadows, reflections, the skybox and multisampling. On llvmpipe an image's cost
is then about half the robot's triangles and half fixed (clearing, the textured
floor, reading the pixels back).

Cameras:

- ``follow``: third-person, looks at the pelvis from behind and to the side of
  the robot's heading (yaw smoothed), so the robot stays framed while it turns.
- ``head``: fixed to ``torso_link`` at head height, looking forward and down at
  the hands and the load.

LeRobot encodes a video at the dataset's fps (50). A recipe may ask for a lower
video fps: each rendered image is then *held* for the dataset frames until the
next render (frame ``i`` shows the state at the latest render time ≤ its
timestamp), so the stored video has one image per data frame and LeRobot's
timestamp lookup stays exact, while only ``fps`` images a second are rendered.
:func:`render_held` returns each camera as its renders and the render each
frame shows (``HeldImages``); the writer skips the held frames rather than
encoding them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from datagen.demos.errors import DemoError
from datagen.demos.gl import choose_gl
from datagen.demos.recipe import VIDEO_CAMERAS as CAMERAS
from datagen.sim.rotations import mat_to_quat, yaw_of

choose_gl()  # before mujoco is imported: it reads MUJOCO_GL once, then

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from datagen.dataset.video import HeldImages  # noqa: E402

log = logging.getLogger(__name__)

HEAD_CAMERA = "haul_head"
# Vertex-clustering cells (m) for the render meshes. The follow camera sees the
# whole G1 from 2.6 m, where a pixel is ≈ 1 cm at 224 px: 2-cm cells keep its
# silhouette and pose, at 40 % of the triangles of 1.2-cm cells, whose images
# cost 1.5x as much. The head camera sees the forearms and hands from 0.3-0.5 m
# (a pixel ≈ 3 mm): the meshes named with ``NEAR_MESHES`` keep 1.2-cm cells, a
# tenth of the robot's triangles.
DECIMATE_CELL = 0.02
NEAR_CELL = 0.012
NEAR_MESHES = ("elbow", "wrist", "hand")
FOLLOW_DISTANCE = 2.6
FOLLOW_ELEVATION = -18.0
FOLLOW_AZIMUTH = 150.0  # degrees from the robot's heading (behind, to its left)
# The rendered floor: a finite plane drawn in 5-m grid cells (MuJoCo draws
# the simulation's infinite plane as a 5-cm grid out to the far clip, which
# took half the render time) under a 1-m checker, so that motion over the
# floor shows in both cameras. Half a side of 60 m holds any recipe path.
FLOOR_HALF_SIZE = 60.0
FLOOR_GRID = 5.0
FLOOR_CELL = 1.0
FLOOR_RGB = ((0.42, 0.44, 0.46), (0.28, 0.30, 0.32))


class RenderError(DemoError):
    """Rendering cannot be done as asked."""


def decimate(vertices: np.ndarray, faces: np.ndarray, *,
             cell: float = DECIMATE_CELL) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering simplification: merge vertices on a ``cell`` grid.

    Each grid cell's vertices collapse to their mean; faces that collapse to
    fewer than three distinct vertices, and duplicates, are dropped."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    keys = np.floor(v / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, cluster, v)
    new_v = sums / counts[:, None]
    nf = cluster[f]
    keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[keep]
    if len(nf):
        # Drop duplicate faces (same vertex set, any rotation) but keep winding.
        canon = np.sort(nf, axis=1)
        _, first = np.unique(canon, axis=0, return_index=True)
        nf = nf[np.sort(first)]
    used = np.unique(nf)
    remap = -np.ones(len(new_v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return new_v[used], remap[nf]


@cache
def _decimated_file(path: str, cell: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    return decimate(np.asarray(m.vertices), np.asarray(m.faces), cell=cell)


def _mesh_path(spec: mujoco.MjSpec, mesh, base: Path) -> Path:
    p = Path(mesh.file)
    if p.is_absolute():
        return p
    meshdir = Path(spec.meshdir) if spec.meshdir else Path()
    if not meshdir.is_absolute():
        meshdir = base / meshdir
    return meshdir / p


def simplify_spec_meshes(spec: mujoco.MjSpec, *, base: Path, cell: float = DECIMATE_CELL,
                         near_cell: float = NEAR_CELL, near: Sequence[str] = NEAR_MESHES,
                         min_faces: int = 500) -> tuple[int, int]:
    """Replace the spec's file meshes with decimated vertex/face arrays: on
    ``near_cell`` where the mesh's name holds a word of ``near``, else on ``cell``.

    Returns (faces before, faces after) over the meshes that were replaced."""
    before = after = 0
    for mesh in spec.meshes:
        if not mesh.file:
            continue
        path = _mesh_path(spec, mesh, base)
        if not path.is_file():
            continue
        import trimesh

        full = trimesh.load(str(path), force="mesh", process=False)
        if len(full.faces) < min_faces:
            continue
        v, f = _decimated_file(str(path),
                               near_cell if any(w in mesh.name for w in near) else cell)
        if len(f) < 4:
            continue
        before += len(full.faces)
        after += len(f)
        mesh.file = ""
        mesh.uservert = v.astype(np.float32).reshape(-1).tolist()
        mesh.userface = f.astype(np.int32).reshape(-1).tolist()
    return before, after


@dataclass
class RenderScene:
    model: mujoco.MjModel
    root_qpos_adr: int
    joint_qpos_adr: np.ndarray
    object_qpos_adr: int | None
    pelvis_id: int
    faces_before: int
    faces_after: int


def build_render_scene(build=None, *, stands: Sequence[dict] = (),
                       cell: float = DECIMATE_CELL) -> RenderScene:
    """The G1 (and the object build, and the stands) with render-cheap meshes."""
    from datagen.sim import g1
    from datagen.sim.rig import RigBuilder, RigConfig
    from datagen.sim.scene import OBJECT_BODY, StandSpec, add_stand

    b = RigBuilder(RigConfig())
    spec = b.spec
    torso = spec.body(g1.ANCHOR_BODY)
    cam = torso.add_camera()
    cam.name = HEAD_CAMERA
    # Head height above torso_link, looking forward and 40° down.
    tilt = np.radians(40.0)
    cam.pos = [0.11, 0.0, 0.42]
    cam.quat = _xyaxes_quat(np.array([0.0, -1.0, 0.0]),
                            np.array([np.sin(tilt), 0.0, np.cos(tilt)]))
    cam.fovy = 80.0
    if build is not None:
        b.attach_object(build, name=OBJECT_BODY, pos=(0, 0, 1.0), mass=1.0)
    for st in stands:
        add_stand(spec, StandSpec.from_dict(st))
    _checker_floor(spec)
    before, after = simplify_spec_meshes(spec, base=g1.g1_xml_path().parent, cell=cell)
    spec.visual.quality.shadowsize = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    spec.visual.rgba.haze = [0.55, 0.65, 0.75, 1.0]
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, 640)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, 480)
    model = spec.compile()
    root = model.joint("floating_base_joint")
    obj_adr = None
    if build is not None:
        jnt = model.body_jntadr[model.body(OBJECT_BODY).id]
        obj_adr = int(model.jnt_qposadr[jnt])
    return RenderScene(
        model=model,
        root_qpos_adr=int(model.jnt_qposadr[root.id]),
        joint_qpos_adr=np.array([model.jnt_qposadr[model.joint(j).id] for j in g1.JOINT_NAMES]),
        object_qpos_adr=obj_adr,
        pelvis_id=model.body(g1.ROOT_BODY).id,
        faces_before=before,
        faces_after=after,
    )


def _checker_floor(spec: mujoco.MjSpec) -> None:
    """Give the floor plane its rendered size and a checker (``FLOOR_*``)."""
    tex = spec.add_texture()
    tex.name = "haul_floor_checker"
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    tex.rgb1, tex.rgb2 = FLOOR_RGB
    tex.width = tex.height = 64
    mat = spec.add_material()
    mat.name = "haul_floor"
    textures = list(mat.textures)
    textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    mat.textures = textures
    mat.texuniform = True
    # A checker texture is two cells a side: one repeat per two metres.
    mat.texrepeat = [1.0 / (2 * FLOOR_CELL)] * 2
    floor = spec.geom("floor")
    floor.size = [FLOOR_HALF_SIZE, FLOOR_HALF_SIZE, FLOOR_GRID]
    floor.material = mat.name
    floor.rgba = [1.0, 1.0, 1.0, 1.0]


def _xyaxes_quat(x: np.ndarray, y: np.ndarray) -> list[float]:
    x = x / np.linalg.norm(x)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    z = np.cross(x, y)
    return mat_to_quat(np.stack([x, y, z], axis=1)).tolist()


class Renderer:
    """Offscreen renderer of recorded states for a set of cameras."""

    def __init__(self, scene: RenderScene, *, width: int = 224, height: int = 224) -> None:
        self.scene = scene
        self.width, self.height = int(width), int(height)
        m = scene.model
        if not (16 <= self.width <= m.vis.global_.offwidth
                and 16 <= self.height <= m.vis.global_.offheight):
            raise RenderError(
                f"video size {self.width}x{self.height} is outside 16x16 .. "
                f"{m.vis.global_.offwidth}x{m.vis.global_.offheight}")
        self.data = mujoco.MjData(m)
        self._r = mujoco.Renderer(m, height=self.height, width=self.width)
        opt = self._r.scene.flags
        opt[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        opt[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        opt[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        opt[mujoco.mjtRndFlag.mjRND_FOG] = 0
        self._follow = mujoco.MjvCamera()
        self._follow.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._follow.distance = FOLLOW_DISTANCE
        self._follow.elevation = FOLLOW_ELEVATION
        self._head = m.camera(HEAD_CAMERA).id

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_state(self, root_pose: np.ndarray, joint_pos: np.ndarray,
                  object_pose: np.ndarray | None = None) -> None:
        s, d = self.scene, self.data
        d.qpos[s.root_qpos_adr:s.root_qpos_adr + 7] = root_pose
        d.qpos[s.joint_qpos_adr] = joint_pos
        if s.object_qpos_adr is not None and object_pose is not None:
            d.qpos[s.object_qpos_adr:s.object_qpos_adr + 7] = object_pose
        mujoco.mj_kinematics(s.model, d)
        mujoco.mj_camlight(s.model, d)  # camera and light poses (not in mj_kinematics)

    def render(self, camera: str, *, heading: float = 0.0) -> np.ndarray:
        if camera == "follow":
            p = self.data.xpos[self.scene.pelvis_id]
            self._follow.lookat[:] = (p[0], p[1], 0.75)
            self._follow.azimuth = np.degrees(heading) + FOLLOW_AZIMUTH
            self._r.update_scene(self.data, camera=self._follow)
        elif camera == "head":
            self._r.update_scene(self.data, camera=self._head)
        else:
            raise RenderError(f"unknown camera {camera!r}; cameras: {', '.join(CAMERAS)}")
        return self._r.render()


def _smoothed_heading(root_quat: np.ndarray, fps: float, tau: float = 0.5) -> np.ndarray:
    yaw = np.unwrap(yaw_of(np.asarray(root_quat, float)))
    out = np.empty_like(yaw)
    a = 1.0 - np.exp(-1.0 / (fps * tau))
    acc = yaw[0] if len(yaw) else 0.0
    for i, y in enumerate(yaw):
        acc += a * (y - acc)
        out[i] = acc
    return out


def render_indices(n_frames: int, *, data_fps: float, video_fps: float) -> np.ndarray:
    """For each data frame, the data frame whose rendered image it shows (held frames)."""
    if video_fps >= data_fps:
        return np.arange(n_frames)
    t = np.arange(n_frames) / data_fps
    k = np.floor(t * video_fps + 1e-9) / video_fps  # latest render time <= t
    return np.minimum(np.round(k * data_fps).astype(int), n_frames - 1)


def render_held(scene: RenderScene, *, root_pose: np.ndarray, joint_pos: np.ndarray,
                object_pose: np.ndarray | None = None, cameras: Sequence[str] = CAMERAS,
                width: int = 224, height: int = 224, fps: float = 10.0,
                data_fps: float = 50.0) -> tuple[dict[str, HeldImages], dict]:
    """Render every camera at ``fps`` for an episode's recorded states.

    Returns ``({camera: HeldImages}, stats)``: each camera's renders, and for
    each data frame the render it shows (held between renders when
    ``fps < data_fps``)."""
    for c in cameras:
        if c not in CAMERAS:
            raise RenderError(f"unknown camera {c!r}; cameras: {', '.join(CAMERAS)}")
    idx = render_indices(len(root_pose), data_fps=data_fps, video_fps=fps)
    # The data frames rendered, and for each data frame its render.
    rendered, index = np.unique(idx, return_inverse=True)
    heading = _smoothed_heading(np.asarray(root_pose)[:, 3:7], data_fps)
    out = {c: np.empty((len(rendered), height, width, 3), dtype=np.uint8) for c in cameras}
    t0 = time.perf_counter()
    with Renderer(scene, width=width, height=height) as r:
        for j, k in enumerate(rendered):
            r.set_state(root_pose[k], joint_pos[k],
                        None if object_pose is None else object_pose[k])
            for c in cameras:
                out[c][j] = r.render(c, heading=float(heading[k]))
    wall = time.perf_counter() - t0
    images = len(rendered) * len(cameras)
    stats = {"images_rendered": images, "render_wall_s": wall,
             "images_per_s": images / wall if wall > 0 else float("inf"),
             "faces_before": scene.faces_before, "faces_after": scene.faces_after}
    return {c: HeldImages(out[c], index) for c in cameras}, stats


def render_episode(scene: RenderScene, *, root_pose: np.ndarray, joint_pos: np.ndarray,
                   object_pose: np.ndarray | None = None, cameras: Sequence[str] = CAMERAS,
                   width: int = 224, height: int = 224, fps: float = 10.0,
                   data_fps: float = 50.0) -> tuple[dict[str, np.ndarray], dict]:
    """:func:`render_held` as one image per data frame: ``({camera: uint8 array
    (T, H, W, 3)}, stats)``."""
    held, stats = render_held(scene, root_pose=root_pose, joint_pos=joint_pos,
                              object_pose=object_pose, cameras=cameras, width=width,
                              height=height, fps=fps, data_fps=data_fps)
    return {c: h.frames() for c, h in held.items()}, stats


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def video_features(cameras: Sequence[str], *, width: int, height: int) -> dict[str, dict]:
    """LeRobot feature entries for the camera streams."""
    return {video_key(c): {"dtype": "video", "shape": (height, width, 3),
                           "names": ["height", "width", "channels"]} for c in cameras}


def render_for_recipe(spec, frames: dict, build, *, stands: Sequence[dict] = (),
                      data_fps: float = 50.0) -> tuple[dict, dict, dict]:
    """Render a finished episode's recorded states as a recipe's ``[video]`` asks.

    Returns ``(videos, extra_features, stats)`` for ``write_shard``."""
    scene = build_render_scene(build, stands=stands)
    held, stats = render_held(
        scene, root_pose=np.asarray(frames["root_pose"]), joint_pos=np.asarray(frames["joint_pos"]),
        object_pose=np.asarray(frames["object_pose"]), cameras=spec.cameras, width=spec.width,
        height=spec.height, fps=spec.fps, data_fps=data_fps)
    log.info("rendered %d images in %.1f s (%.0f/s)", stats["images_rendered"],
             stats["render_wall_s"], stats["images_per_s"])
    videos = {video_key(c): v for c, v in held.items()}
    return videos, video_features(spec.cameras, width=spec.width, height=spec.height), stats
