"""The G1 simulation rig: mjlab's MJCF, mjlab's actuator model, a floor.

``RigBuilder`` assembles an ``MjSpec`` (the hooks later stages need: attach an
object, add sites, set friction) and compiles it into a ``Rig``, which keeps
the compiled model with the index arrays that map haul's joint order onto
MuJoCo's qpos/qvel/ctrl layout.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import mujoco
import numpy as np

from datagen.sim import g1
from datagen.sim.errors import SimError
from datagen.sim.rotations import yaw_quat

log = logging.getLogger(__name__)

PHYSICS_DT = 0.005
CONTROL_DT = 0.02
DECIMATION = round(CONTROL_DT / PHYSICS_DT)

_FOOT_GEOM = re.compile(r"^(left|right)_foot[1-7]_collision$")
# Explicit Euler at the 5 ms step resolves a foot strike in one step: the
# ankle-roll velocity spikes past 12 standard deviations for one physics step at
# touchdown, which neither a 1 ms Euler step nor implicitfast at 5 ms (mjlab's
# default, ``mjlab.sim.sim.MujocoCfg``) shows (both stay under 4). Euler stays
# the default because the MuJoCo Warp backend matches native stepping with it
# (tests/test_learning_warp_parity.py) and does not yet with implicitfast
# (qvel apart by 3.6 rad/s over the test's 0.5 s, against 0.06 with Euler).
INTEGRATORS = {"implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
               "euler": mujoco.mjtIntegrator.mjINT_EULER}


def as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """``idx`` as a slice when it is one ascending block (the G1's arm joints
    and dofs are), else unchanged: indexing with it then gives views."""
    idx = np.asarray(idx)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


class RigError(SimError):
    """The rig cannot be built as asked."""


@dataclass(frozen=True)
class RigConfig:
    floor_friction: float = 1.0
    foot_friction: float = 0.6
    self_collision: bool = True
    # Gains (kp, kd) per joint; None means mjlab's natural-frequency gains.
    kp: np.ndarray | None = None
    kd: np.ndarray | None = None
    timestep: float = PHYSICS_DT
    integrator: str = "euler"

    def __post_init__(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise RigError(f"RigConfig.integrator {self.integrator!r} is unknown; choose one of "
                           f"{', '.join(INTEGRATORS)}")
        for name in ("floor_friction", "foot_friction", "timestep"):
            if not getattr(self, name) > 0:
                raise RigError(f"RigConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("kp", "kd"):
            v = getattr(self, name)
            if v is not None and np.asarray(v).shape != (g1.NUM_JOINTS,):
                raise RigError(f"RigConfig.{name} needs 29 values, got {np.asarray(v).shape}")


def rig_config(*, policy_gains: bool = True, **overrides) -> RigConfig:
    """A rig config whose PD gains come from the locomotion policy's ONNX metadata."""
    if policy_gains and "kp" not in overrides:
        from datagen.sim.policy_config import builtin_policy

        pol = builtin_policy("ppo")
        overrides.setdefault("kp", pol.kp)
        overrides.setdefault("kd", pol.kd)
    return RigConfig(**overrides)


class RigBuilder:
    """Builds the G1 scene spec; call hooks, then ``compile()``."""

    def __init__(self, config: RigConfig | None = None) -> None:
        self.config = config or rig_config()
        self.spec = mujoco.MjSpec.from_file(str(g1.g1_xml_path()))
        self._object_bodies: list[str] = []
        self._configure()

    def _configure(self) -> None:
        cfg = self.config
        spec = self.spec
        spec.option.timestep = cfg.timestep
        spec.option.integrator = INTEGRATORS[cfg.integrator]
        spec.option.iterations = 10
        spec.option.ls_iterations = 20
        world = spec.worldbody
        floor = world.add_geom()
        floor.name = "floor"
        floor.type = mujoco.mjtGeom.mjGEOM_PLANE
        floor.size = [0, 0, 0.05]
        floor.friction = [cfg.floor_friction, 0.005, 0.0001]
        floor.rgba = [0.35, 0.38, 0.4, 1.0]
        floor.contype = 1
        floor.conaffinity = 1
        light = world.add_light()
        light.pos = [0, 0, 3.0]
        light.dir = [0, 0, -1]
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL

        # Collision model as mjlab's FULL_COLLISION: feet condim 3 with priority,
        # everything else condim 1.
        for geom in spec.geoms:
            if not geom.name.endswith("_collision"):
                continue
            geom.contype = 1 if cfg.self_collision else 0
            geom.conaffinity = 1
            if _FOOT_GEOM.match(geom.name):
                geom.condim = 3
                geom.priority = 1
                geom.friction = [cfg.foot_friction, 0.005, 0.0001]
            else:
                geom.condim = 1

        consts = g1.actuator_constants()
        kp = consts.stiffness if cfg.kp is None else np.asarray(cfg.kp)
        kd = consts.damping if cfg.kd is None else np.asarray(cfg.kd)
        for i, jn in enumerate(g1.JOINT_NAMES):
            joint = spec.joint(jn)
            if joint is None:
                raise RigError(f"G1 MJCF has no joint {jn!r}")
            joint.armature = float(consts.armature[i])
            act = spec.add_actuator()
            act.name = jn.removesuffix("_joint")
            act.target = jn
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_position(kp=float(kp[i]), kv=float(kd[i]))
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-float(consts.effort_limit[i]), float(consts.effort_limit[i])]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE

    # -- hooks ---------------------------------------------------------------
    def set_floor_friction(self, mu: float) -> None:
        """Set the ground's friction. The feet carry contact priority (as in
        mjlab), so their friction is what a foot-floor contact uses: it is
        scaled by the same factor relative to the nominal floor friction of 1."""
        floor, foot = _frictions(self.config, mu)
        self.spec.geom("floor").friction = floor
        for geom in self.spec.geoms:
            if _FOOT_GEOM.match(geom.name):
                geom.friction = foot

    def add_site(
        self, body: str, name: str, *, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), size=0.01
    ) -> mujoco.MjsSite:
        parent = self.spec.worldbody if body == "world" else self.spec.body(body)
        if parent is None:
            names = [b.name for b in self.spec.bodies]
            raise RigError(f"no body {body!r} to add site {name!r} to; bodies: {', '.join(names)}")
        site = parent.add_site()
        site.name = name
        site.pos = list(pos)
        site.quat = list(quat)
        site.size = [size, size, size]
        site.group = 5
        return site

    def add_body(self, name: str, *, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)):
        body = self.spec.worldbody.add_body()
        body.name = name
        body.pos = list(pos)
        body.quat = list(quat)
        return body

    def attach_object(self, build, *, name: str = "object", pos=(0, 0, 1.0), quat=(1, 0, 0, 0),
                      mass: float | None = None, collide_with_hands: bool = False):
        """Add an object build (from ``objects``) as a free body."""
        from objects import add_to_spec

        body = add_to_spec(self.spec, build, name=name, pos=pos, quat=quat, mass=mass)
        if not collide_with_hands:
            for hb in ("left_wrist_roll_link", "left_wrist_pitch_link", "left_wrist_yaw_link",
                       "right_wrist_roll_link", "right_wrist_pitch_link", "right_wrist_yaw_link"):
                ex = self.spec.add_exclude()
                ex.bodyname1 = hb
                ex.bodyname2 = name
        self._object_bodies.append(name)
        return body

    def compile(self) -> Rig:
        model = self.spec.compile()
        return Rig(model=model, spec=self.spec, config=self.config,
                   object_bodies=tuple(self._object_bodies))


def _frictions(config: RigConfig, mu: float) -> tuple[list[float], list[float]]:
    """(floor, foot) friction rows (sliding, torsional, rolling) for a ground of
    sliding friction ``mu``."""
    if not mu > 0:
        raise RigError(f"floor friction must be > 0, got {mu}")
    return [mu, 0.005, 0.0001], [config.foot_friction * mu, 0.005, 0.0001]


@dataclass
class Rig:
    """A compiled G1 scene with haul's joint-order index arrays."""

    model: mujoco.MjModel
    spec: mujoco.MjSpec
    config: RigConfig
    object_bodies: tuple[str, ...] = ()
    qpos_adr: np.ndarray = field(init=False)
    qvel_adr: np.ndarray = field(init=False)
    ctrl_idx: np.ndarray = field(init=False)
    arm_dofs: slice | np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        m = self.model
        self.qpos_adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in g1.JOINT_NAMES])
        self.qvel_adr = np.array([m.jnt_dofadr[m.joint(j).id] for j in g1.JOINT_NAMES])
        self.ctrl_idx = np.array([m.actuator(j.removesuffix("_joint")).id for j in g1.JOINT_NAMES])
        # The per-physics-step feed-forward then writes views, not gathered copies.
        self.arm_dofs = as_slice(self.qvel_adr[list(g1.ARM_JOINTS)])
        root = m.joint("floating_base_joint")
        self.root_qpos_adr = int(m.jnt_qposadr[root.id])
        self.root_qvel_adr = int(m.jnt_dofadr[root.id])
        self.pelvis_id = m.body(g1.ROOT_BODY).id
        self.torso_id = m.body(g1.ANCHOR_BODY).id
        self.foot_ids = np.array([m.body(b).id for b in g1.FOOT_BODIES])
        self.hand_ids = np.array([m.body(b).id for b in g1.HAND_BODIES])
        self.palm_site_ids = np.array([m.site(s).id for s in g1.PALM_SITES])
        self.floor_geom = m.geom("floor").id
        self.foot_geoms = np.array([g for g in range(m.ngeom) if _FOOT_GEOM.match(m.geom(g).name)],
                                   dtype=int)
        lo = m.jnt_range[[m.joint(j).id for j in g1.JOINT_NAMES]]
        self.joint_limits = lo.copy()
        self.effort_limit = -m.actuator_forcerange[self.ctrl_idx, 0].copy()
        self.kp = m.actuator_gainprm[self.ctrl_idx, 0].copy()
        self.kd = -m.actuator_biasprm[self.ctrl_idx, 2].copy()
        self.robot_body_ids = np.array(
            [i for i in range(m.nbody) if i != 0 and m.body(i).rootid[0] == self.pelvis_id]
        )

    def set_floor_friction(self, mu: float) -> None:
        """``RigBuilder.set_floor_friction`` on the compiled model: contacts read
        their friction from the model at each step, so this equals compiling
        with ``mu``."""
        floor, foot = _frictions(self.config, mu)
        self.model.geom_friction[self.floor_geom] = floor
        self.model.geom_friction[self.foot_geoms] = foot

    # -- state helpers -------------------------------------------------------
    def make_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def reset(self, data: mujoco.MjData, *, pos=(0.0, 0.0, g1.DEFAULT_ROOT_HEIGHT), yaw=0.0,
              joint_pos: np.ndarray | None = None) -> None:
        mujoco.mj_resetData(self.model, data)
        a = self.root_qpos_adr
        data.qpos[a:a + 3] = pos
        data.qpos[a + 3:a + 7] = yaw_quat(yaw)
        q = g1.DEFAULT_JOINT_POS if joint_pos is None else joint_pos
        data.qpos[self.qpos_adr] = q
        data.ctrl[self.ctrl_idx] = q
        mujoco.mj_forward(self.model, data)

    def joint_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.qpos_adr]  # fancy indexing: already a copy

    def joint_vel(self, data: mujoco.MjData) -> np.ndarray:
        return data.qvel[self.qvel_adr]  # fancy indexing: already a copy

    def root_pose(self, data: mujoco.MjData) -> np.ndarray:
        a = self.root_qpos_adr
        return data.qpos[a:a + 7].copy()

    def root_ang_vel_body(self, data: mujoco.MjData) -> np.ndarray:
        # A free joint's angular velocity in qvel is already in the body frame.
        a = self.root_qvel_adr
        return data.qvel[a + 3:a + 6].copy()

    def root_lin_vel_world(self, data: mujoco.MjData) -> np.ndarray:
        a = self.root_qvel_adr
        return data.qvel[a:a + 3].copy()

    def set_targets(self, data: mujoco.MjData, targets: np.ndarray) -> None:
        data.ctrl[self.ctrl_idx] = targets

    def joint_torques(self, data: mujoco.MjData) -> np.ndarray:
        return data.actuator_force[self.ctrl_idx]  # fancy indexing: already a copy
