"""The Stage-1 scene: the rig, the object, trestle stands and the two hand welds."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.rig import Rig, RigBuilder, RigConfig
from datagen.sim.rotations import quat_mul, quat_rotate, yaw_quat

# The object is simulated with negligible mass so the locomotion policy never
# meets a disturbance it was not trained for (the reference method's 0.01 g).
MASSLESS_KG = 1e-5
OBJECT_BODY = "object"
WELD_NAMES = ("grasp_left", "grasp_right")
STAND_TOP_THICKNESS = 0.03
STAND_MARGIN = 0.03  # m of stand top beyond the object's footprint
# A rack's rails on either side (along x) of the object's footprint keep a
# thin upright load (a frame on its edge) from toppling once set down; they
# are lower than the lift height, so the lifted load clears them. They rise a
# third of the load's height, at most RAIL_HEIGHT, so the hands reaching for a
# low load (a board on edge) pass over them; a load under RAIL_MIN_LOAD tall
# (a tube lying flat) gets none: a hand closing round it would hit them.
RAIL_HEIGHT = 0.12
RAIL_SHARE = 1 / 3
RAIL_MIN_LOAD = 0.1
RAIL_GAP = 0.03
# The top leaves the hands' stations free: a hand closing round a bar that
# lies on the top (a tube) would otherwise meet the top. It becomes two pads
# when at least MIN_PAD of top is left at each end.
HAND_CLEARANCE = 0.06
MIN_PAD = 0.05


@dataclass
class StandSpec:
    name: str
    top_center: np.ndarray  # world (3,), centre of the top face
    half_size: np.ndarray  # (2,) half extents of the top in x, y (stand frame)
    yaw: float
    rail_height: float = RAIL_HEIGHT  # m above the top; 0 for no rails
    gap_half: float = 0.0  # m: half-width (along y) of the top's gap between two pads

    def to_dict(self) -> dict:
        return {"name": self.name, "top_center": self.top_center.tolist(),
                "half_size": self.half_size.tolist(), "yaw": self.yaw,
                "rail_height": self.rail_height, "gap_half": self.gap_half}

    @classmethod
    def from_dict(cls, d: dict) -> StandSpec:
        """The inverse of ``to_dict`` (as stored in ``meta/haul_episodes.jsonl``)."""
        return cls(str(d["name"]), np.asarray(d["top_center"], float),
                   np.asarray(d["half_size"], float), float(d["yaw"]),
                   float(d.get("rail_height", RAIL_HEIGHT)), float(d.get("gap_half", 0.0)))


def stand_for(name: str, build, rest_pos: np.ndarray, rest_quat: np.ndarray) -> StandSpec:
    """A trestle whose top supports the object's lowest point at its rest pose."""
    pts = build.visual_mesh.vertices
    world = rest_pos + quat_rotate(np.broadcast_to(rest_quat, (len(pts), 4)), pts)
    bottom = float(world[:, 2].min())
    tall = float(world[:, 2].max()) - bottom
    rails = min(RAIL_HEIGHT, RAIL_SHARE * tall) if tall >= RAIL_MIN_LOAD else 0.0
    yaw = 2 * np.arctan2(rest_quat[3], rest_quat[0])
    c, s = np.cos(-yaw), np.sin(-yaw)
    local = (world[:, :2] - rest_pos[:2]) @ np.array([[c, s], [-s, c]])
    lo, hi = local.min(axis=0), local.max(axis=0)
    center_local = (lo + hi) / 2
    half = (hi - lo) / 2 + STAND_MARGIN
    half[0] = max(half[0], 0.05)
    cw, sw = np.cos(yaw), np.sin(yaw)
    center_xy = rest_pos[:2] + np.array([cw * center_local[0] - sw * center_local[1],
                                         sw * center_local[0] + cw * center_local[1]])
    grasps = np.array([rest_pos + quat_rotate(rest_quat, build.grasp_frames[k][0])
                       for k in ("left", "right")])
    grasp_y = ((grasps[:, :2] - rest_pos[:2]) @ np.array([[c, s], [-s, c]]))[:, 1]
    gap = float(np.abs(grasp_y - center_local[1]).max()) + HAND_CLEARANCE
    gap = gap if half[1] - gap >= MIN_PAD else 0.0
    return StandSpec(name, np.array([center_xy[0], center_xy[1], bottom]), half, float(yaw),
                     rails, gap)


def add_stand(spec: mujoco.MjSpec, stand: StandSpec) -> None:
    """Add a trestle rack to any spec (the rig's scene, a viewer's or a renderer's)."""
    body = spec.worldbody.add_body(
        name=stand.name, pos=[stand.top_center[0], stand.top_center[1], 0.0],
        quat=yaw_quat(stand.yaw))
    h = float(stand.top_center[2])
    hx, hy, gap = float(stand.half_size[0]), float(stand.half_size[1]), stand.gap_half
    pads = [(0.0, hy)] if gap <= 0 else [(-(hy + gap) / 2, (hy - gap) / 2),
                                         ((hy + gap) / 2, (hy - gap) / 2)]
    for i, (y, half_y) in enumerate(pads):
        top = body.add_geom()
        top.name = f"{stand.name}/top" if len(pads) == 1 else f"{stand.name}/top{i}"
        top.type = mujoco.mjtGeom.mjGEOM_BOX
        top.size = [hx, half_y, STAND_TOP_THICKNESS / 2]
        top.pos = [0, y, h - STAND_TOP_THICKNESS / 2]
        top.rgba = [0.55, 0.4, 0.25, 1]
    for i, x in enumerate((-1, 1) if stand.rail_height > 0 else ()):
        rail = body.add_geom()
        rail.name = f"{stand.name}/rail{i}"
        rail.type = mujoco.mjtGeom.mjGEOM_BOX
        rail.size = [0.01, stand.half_size[1], stand.rail_height / 2]
        rail.pos = [x * (stand.half_size[0] - STAND_MARGIN + RAIL_GAP + 0.01), 0,
                    h + stand.rail_height / 2]
        rail.rgba = [0.5, 0.35, 0.2, 1]
    leg_h = max(h - STAND_TOP_THICKNESS, 0.01)
    for i, y in enumerate((-1, 1)):
        leg = body.add_geom()
        leg.name = f"{stand.name}/leg{i}"
        leg.type = mujoco.mjtGeom.mjGEOM_BOX
        leg.size = [min(0.02, stand.half_size[0]), 0.02, leg_h / 2]
        leg.pos = [0, y * max(stand.half_size[1] - 0.02, 0.0), leg_h / 2]
        leg.rgba = [0.5, 0.35, 0.2, 1]


@dataclass
class Scene:
    rig: Rig
    object_body: int
    object_qpos_adr: int
    object_qvel_adr: int
    weld_ids: np.ndarray  # (2,) equality ids, left then right
    grasp_site_ids: np.ndarray  # (2,)
    stand_geoms: np.ndarray
    object_geoms: np.ndarray
    robot_mass: float


def build_scene(build, *, config: RigConfig, object_pos, object_quat,
                stands: list[StandSpec] = (), floor_friction: float = 1.0,
                mass: float = MASSLESS_KG, weld_solref: tuple[float, float] | None = None
                ) -> Scene:
    """``weld_solref`` softens the hand welds (time constant s, damping ratio):
    a real hand is compliant, and two rigid welds on a heavy object turn any
    disagreement between the arms into large internal wrenches."""
    b = RigBuilder(config)
    b.set_floor_friction(floor_friction)
    b.attach_object(build, name=OBJECT_BODY, pos=tuple(object_pos), quat=tuple(object_quat),
                    mass=mass)
    for st in stands:
        add_stand(b.spec, st)
    for side, hand in zip(("left", "right"), g1.HAND_BODIES, strict=True):
        eq = b.spec.add_equality()
        eq.name = f"grasp_{side}"
        eq.type = mujoco.mjtEq.mjEQ_WELD
        eq.objtype = mujoco.mjtObj.mjOBJ_BODY
        eq.name1 = hand
        eq.name2 = OBJECT_BODY
        eq.active = False
        if weld_solref is not None:
            eq.solref = list(weld_solref)
    rig = b.compile()
    m = rig.model
    obj = m.body(OBJECT_BODY).id
    jnt = m.body_jntadr[obj]
    robot_mass = float(sum(m.body_mass[i] for i in rig.robot_body_ids))
    stand_geoms = np.array([g for g in range(m.ngeom) if m.geom(g).name.startswith("stand")],
                           dtype=int)
    object_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] == obj
                             and m.geom_contype[g] != 0], dtype=int)
    return Scene(
        rig=rig,
        object_body=obj,
        object_qpos_adr=int(m.jnt_qposadr[jnt]),
        object_qvel_adr=int(m.jnt_dofadr[jnt]),
        weld_ids=np.array([m.equality(n).id for n in WELD_NAMES]),
        grasp_site_ids=np.array([m.site(f"{OBJECT_BODY}/grasp_{s}").id for s in ("left", "right")]),
        stand_geoms=stand_geoms,
        object_geoms=object_geoms,
        robot_mass=robot_mass,
    )


def weld_data(hand_pos: np.ndarray, hand_quat: np.ndarray, obj_pos: np.ndarray,
              obj_quat: np.ndarray) -> np.ndarray:
    """The ``eq_data`` row of a hand weld that holds the object where it is now
    relative to the hand (anchor at the hand's origin, torque scale 1)."""
    qinv = np.zeros(4)
    mujoco.mju_negQuat(qinv, hand_quat)
    rel = np.zeros(3)
    mujoco.mju_rotVecQuat(rel, obj_pos - hand_pos, qinv)
    qrel = np.zeros(4)
    mujoco.mju_mulQuat(qrel, qinv, obj_quat)
    row = np.zeros(mujoco.mjNEQDATA)
    row[3:6] = rel
    row[6:10] = qrel
    row[10] = 1.0
    return row


def close_hands(scene: Scene, data: mujoco.MjData) -> None:
    """Weld each wrist to the object with the relative pose of this instant."""
    m = scene.rig.model
    po, qo = data.xpos[scene.object_body], data.xquat[scene.object_body]
    for eq, hand in zip(scene.weld_ids, scene.rig.hand_ids, strict=True):
        m.eq_data[eq] = weld_data(data.xpos[hand], data.xquat[hand], po, qo)
        data.eq_active[eq] = 1


def open_hands(scene: Scene, data: mujoco.MjData) -> None:
    data.eq_active[scene.weld_ids] = 0


def weld_errors(scene: Scene, data: mujoco.MjData, *,
                model: mujoco.MjModel | None = None) -> tuple[float, float]:
    """Worst (position m, angle rad) deviation of the object from its weld poses
    (held in ``model``'s equality data, the scene's own by default)."""
    m = model if model is not None else scene.rig.model
    hands = scene.rig.hand_ids
    wrist = np.concatenate([data.xpos[hands], data.xquat[hands]], axis=1)
    obj = np.concatenate([data.xpos[scene.object_body], data.xquat[scene.object_body]])
    pe, ae = weld_pose_errors(wrist, m.eq_data[scene.weld_ids, 3:10], obj,
                              data.eq_active[scene.weld_ids].astype(bool))
    return float(pe), float(ae)


def weld_pose_errors(wrist_pose: np.ndarray, weld_rel: np.ndarray, object_pose: np.ndarray,
                     active: np.ndarray) -> np.ndarray:
    """Worst (position m, angle rad) deviation of the object from the poses its
    active welds hold it at, over any leading (frame) axes.

    ``wrist_pose`` (..., 2, 7) the wrists' world poses, ``weld_rel`` (..., 2, 7)
    each weld's object pose in its wrist's frame (``eq_data[3:10]``),
    ``object_pose`` (..., 7), ``active`` (..., 2); frames without an active weld
    give (0, 0)."""
    hq = wrist_pose[..., 3:]
    want_p = wrist_pose[..., :3] + quat_rotate(hq, weld_rel[..., :3])
    want_q = quat_mul(hq, weld_rel[..., 3:])
    pe = np.linalg.norm(object_pose[..., None, :3] - want_p, axis=-1)
    dot = np.abs(np.sum(want_q * object_pose[..., None, 3:], axis=-1))
    ae = 2 * np.arccos(np.minimum(1.0, dot))
    out = np.stack([np.where(active, pe, 0.0).max(axis=-1),
                    np.where(active, ae, 0.0).max(axis=-1)], axis=-1)
    return out
