"""Batched Stage-3 environment: the G1 carrying a real-mass object along a reference.

N copies of datagen's scene (the rig, the object at its real mass, the hand
welds with limited grip) step on CPU threads (``mj_step`` releases the GIL).
The base action comes from a frozen base: the locomotion prior (the pretrained
locomotion policy on the legs and waist, driven along the reference's root
path, with the reference's arm joints as arm targets) or an exported tracker.
The learned policy adds a per-joint-scaled residual. Observations, rewards
and terminations are computed batched from gathered state (``terms``).
"""

from __future__ import annotations

import dataclasses
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from datagen.sim import g1
from datagen.sim.command_tracking import TrackerGains
from datagen.sim.locomotion import RobotState
from datagen.sim.policy_config import builtin_policy
from datagen.sim.rig import CONTROL_DT, DECIMATION, RigConfig
from datagen.sim.rotations import quat_geodesic, quat_rotate, quat_rotate_inverse
from datagen.sim.scene import build_scene, close_hands
from datagen.sim.tracking_policy import (
    TrackerInputs,
    TrackingPolicy,
    action_scale,
    tracker_observation,
)
from learning import terms
from learning.grasp import GraspMonitor, GripStrength
from learning.loco_prior import LOOKAHEAD, LocoPrior
from learning.motion import AdaptiveSampler, Motion, MotionFrames, vec_env_counters

log = logging.getLogger(__name__)
GRIP_GRACE_STEPS = 10
ACTOR_OBS = ("carry", "tracker")
BASE_GAITS = ("continue", "restart")


@dataclass(frozen=True)
class CurriculumConfig:
    target_mass: float = 5.0  # kg
    width: float = 1.0  # kg, masses are drawn from [lo, lo + width]
    start: float = 0.0
    step: float = 0.5
    # Episodes judged per decision: at 10-s episodes, 40 of them take 40k
    # env-steps, so eight raises (0 to 4-5 kg) fit a 400-iteration budget.
    window: int = 40
    max_failure: float = 0.2  # raise when fewer than this fraction failed
    min_mass: float = 0.05
    # Share of episodes drawing from everything up to the current top mass, so
    # lighter loads are not forgotten (measured: at 2-3 kg a residual without
    # it failed a quarter of 0.5-1 kg trials that its base alone completed).
    replay: float = 0.25

    def __post_init__(self) -> None:
        if not (self.target_mass > 0 and self.width > 0 and self.step > 0
                and 0 < self.max_failure < 1 and self.window >= 1 and 0 <= self.replay <= 1):
            raise ValueError(f"invalid curriculum {self}")


class MassCurriculum:
    """Start light; raise the mass range when recent episodes mostly succeed."""

    def __init__(self, cfg: CurriculumConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.start
        self.history: list[bool] = []
        self.schedule: list[tuple[int, float]] = [(0, self.lo)]
        self.episodes = 0

    @property
    def range(self) -> tuple[float, float]:
        hi = min(self.lo + self.cfg.width, self.cfg.target_mass)
        return max(self.lo, self.cfg.min_mass), max(hi, self.cfg.min_mass)

    def at_target(self) -> bool:
        return self.lo + self.cfg.width >= self.cfg.target_mass

    def record(self, failed: bool) -> bool:
        """Count an ended episode; True when the range was raised."""
        self.episodes += 1
        self.history.append(bool(failed))
        self.history = self.history[-self.cfg.window:]
        if (len(self.history) >= self.cfg.window and not self.at_target()
                and np.mean(self.history) < self.cfg.max_failure):
            self.lo = min(self.lo + self.cfg.step, self.cfg.target_mass - self.cfg.width)
            self.history = []
            self.schedule.append((self.episodes, self.lo))
            return True
        return False

    def restore(self, record: dict) -> None:
        """Continue from a run's haul_run.json: the range reached, and the
        schedule with its episode counts."""
        self.lo = float(record.get("curriculum_lo", self.lo))
        self.episodes = int(record.get("curriculum_episodes", 0))
        self.schedule = [tuple(x) for x in record.get("curriculum_schedule", [])] or self.schedule

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        lo, hi = self.range
        m = rng.uniform(lo, hi, size=n)
        if self.cfg.replay > 0:
            light = rng.random(n) < self.cfg.replay
            m[light] = rng.uniform(self.cfg.min_mass, hi, size=int(light.sum()))
        return m


@dataclass(frozen=True)
class RewardConfig:
    object_weight: float = 2.0  # on r_o
    lam_p: float = 10.0  # 1/m   (exp(-e_p / 0.1 m))
    lam_w: float = 0.5
    lam_theta: float = 3.33  # 1/rad (exp(-e_θ / 0.3 rad))
    joint_weight: float = 0.5
    joint_sigma: float = 1.0  # rad, L2 over 29 joints
    anchor_rot_weight: float = 0.5
    anchor_rot_sigma: float = 0.4  # rad
    lin_vel_weight: float = 0.5
    lin_vel_sigma: float = 0.5  # m/s
    action_rate: float = 0.05
    joint_limit: float = 1.0
    # Off by default (records without it ran without it): a penalty on each
    # hand's grip load above ``grip_onset`` of its strength. Drops ended most
    # 5-kg training episodes of the locomotion-prior residual.
    grip_load: float = 0.0
    grip_onset: float = 0.5
    # Off by default (records without it ran without it): BeyondMimic's
    # global anchor (torso) position term, weight 0.5 there. The object errors
    # are taken in the robot's heading frame, so nothing else rewards staying
    # on the path: a locomotion-prior residual trained without it (2,850
    # iterations) kept its torso 3.7-4.9 m from it on average at 4-5 kg. σ is wider than BeyondMimic's 0.3 m so that a torso a
    # metre off still feels a pull back (exp(-1/0.25) = 0.02, against 1e-5).
    anchor_pos_weight: float = 0.0
    anchor_pos_sigma: float = 0.5  # m

    def __post_init__(self) -> None:
        if not (self.grip_load >= 0 and 0 <= self.grip_onset < 1):
            raise ValueError(f"reward grip_load must be >= 0 and grip_onset in [0, 1), got "
                             f"{self.grip_load} and {self.grip_onset}")
        if not (self.anchor_pos_weight >= 0 and self.anchor_pos_sigma > 0):
            raise ValueError(f"reward anchor_pos_weight must be >= 0 and anchor_pos_sigma > 0, "
                             f"got {self.anchor_pos_weight} and {self.anchor_pos_sigma}")


@dataclass(frozen=True)
class CarryEnvConfig:
    num_envs: int = 32
    # Training episodes from random start points; evaluation runs whole
    # references. Short episodes give the curriculum more decisions per budget.
    episode_s: float = 10.0
    leg_scale: float = 0.05  # rad per unit residual on hips, knees and ankles
    arm_scale: float = 0.3  # rad per unit residual on arms
    # The waist carries the payload's moment: 5 kg held 0.35 m ahead is about
    # 17 N·m at waist pitch (kp 28.5), a 0.6 rad target offset. At the legs'
    # 0.05 rad per unit that is 12 units, past the ±10 action clip (measured:
    # residuals with the waist at the legs' scale lost 5 kg frames within
    # 1.7 s, the waist bent and the frame sank). Records without waist_scale
    # ran with the waist at leg_scale.
    waist_scale: float = 0.25
    max_object_error: float = 0.25  # m, heading frame
    max_object_rot_error: float = 1.0  # rad
    min_pelvis_height: float = 0.55
    # Training only: an episode also ends (a failure) when the torso is farther
    # than this from the reference's (m; None: no bound). Evaluation leaves it
    # out, as it is not the paper's criterion, and reports successes on the path.
    max_path_error: float | None = None
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    grip: GripStrength = field(default_factory=GripStrength)
    friction: tuple[float, float] = (0.7, 1.2)
    com_offset: float = 0.02  # m, object CoM shift range per axis
    randomize: bool = True
    # Hand compliance: welds with a 50 ms time constant (MuJoCo's default is
    # 20 ms); see datagen.sim.scene.build_scene.
    weld_solref: tuple[float, float] = (0.05, 1.0)
    threads: int = 2
    seed: int = 0
    observe_object: bool = True  # False: the fine-tuning baseline's blind observation
    residual: bool = True  # False: the action is the whole joint target (scratch/fine-tune)
    # The frozen base: "loco" (the locomotion prior) or the path of a Stage-2
    # tracker's policy.onnx (``haul train base``).
    base: str = "loco"
    # "carry": the residual's observation (robot, references, base targets,
    # object). "tracker": the Stage-2 tracker's own 163 numbers and action
    # (default + its action scale · a), for fine-tuning the tracker itself.
    actor_obs: str = "carry"
    # How the locomotion prior starts an episode mid-reference: "continue" puts
    # it in the demonstration's gait phase and last action at the start frame
    # (as Stage 2's teacher is); "restart" starts its gait afresh, so each
    # episode begins with the legs switching from the demonstration's step to
    # a new one under the full payload. Records without base_gait ran "restart".
    base_gait: str = "continue"
    # The locomotion prior's largest correction of its velocity command toward
    # the reference path (m/s), Stage 1's 0.3 by default. Carrying 3 kg the
    # policy walks 0.4-0.5 m/s on a zero command, so 0.3 left the robot metres
    # ahead of its reference; 0.8 lets the command go below zero.
    path_boost: float = TrackerGains.max_pos_boost

    def __post_init__(self) -> None:
        if self.base_gait not in BASE_GAITS:
            raise ValueError(f"unknown base_gait {self.base_gait!r}; choose one of "
                             f"{', '.join(BASE_GAITS)}")
        if self.actor_obs not in ACTOR_OBS:
            raise ValueError(f"unknown actor_obs {self.actor_obs!r}; choose one of "
                             f"{', '.join(ACTOR_OBS)}")
        if self.actor_obs == "tracker" and (self.residual or self.base == "loco"):
            raise ValueError("actor_obs='tracker' fine-tunes a Stage-2 tracker: it needs "
                             "residual=False and a tracker ONNX as base, not 'loco'")
        if min(self.leg_scale, self.arm_scale, self.waist_scale) <= 0:
            raise ValueError(f"residual scales must be positive, got leg {self.leg_scale}, "
                             f"arm {self.arm_scale}, waist {self.waist_scale}")
        if self.max_path_error is not None and not self.max_path_error > 0:
            raise ValueError(f"max_path_error must be positive (m), got {self.max_path_error}")
        if not 0 <= self.path_boost <= 2:
            raise ValueError(f"path_boost must be within 0..2 m/s, got {self.path_boost}")
        if self.num_envs < 1 or self.threads < 1 or self.episode_s <= 0:
            raise ValueError(f"num_envs, threads and episode_s must be positive, got "
                             f"{self.num_envs}, {self.threads}, {self.episode_s}")


def residual_scale(cfg: CarryEnvConfig) -> np.ndarray:
    """Radians of joint target per unit of residual action, per joint."""
    scale = np.full(g1.NUM_JOINTS, cfg.leg_scale)
    scale[list(g1.WAIST_JOINTS)] = cfg.waist_scale
    scale[list(g1.ARM_JOINTS)] = cfg.arm_scale
    return scale


# Where the last action sits in the carry observation (actor and critic alike):
# after gravity, angular and linear velocity, joint positions and velocities.
LAST_ACTION_OBS = slice(9 + 2 * g1.NUM_JOINTS, 9 + 3 * g1.NUM_JOINTS)

# What a run's policy was trained against, beyond randomization and episode
# settings: evaluation and --resume rebuild these from the run's record.
RECORDED_FIELDS = ("leg_scale", "arm_scale", "waist_scale", "max_object_error",
                   "max_object_rot_error", "min_pelvis_height", "weld_solref", "base_gait",
                   "path_boost")


def recorded_overrides(env_config: dict) -> dict:
    """The RECORDED_FIELDS of a run's haul_run.json ``env_config``, so a policy
    runs with the action scales and limits it was trained with."""
    out = {k: (tuple(v) if isinstance(v, list) else v)
           for k, v in env_config.items() if k in RECORDED_FIELDS}
    if "leg_scale" in out and "waist_scale" not in out:
        out["waist_scale"] = out["leg_scale"]  # recorded when the waist shared it
    if env_config and "base_gait" not in out:
        out["base_gait"] = "restart"  # recorded before the gait was a setting
    if env_config and "path_boost" not in out:
        out["path_boost"] = TrackerGains.max_pos_boost  # recorded before the bound was one
    return out


class CarryEnv:
    """rsl-rl VecEnv interface (``get_observations``, ``step``) over N scenes."""

    def __init__(self, motions: list[Motion], build, cfg: CarryEnvConfig, *,
                 device: str = "cpu", eval_mass: float | None = None,
                 gait_tracks: list | None = None) -> None:
        """``gait_tracks``: the motions' ``LocoPrior.phase_track``s when already
        replayed (an evaluation's later batches), else replayed here."""
        self.cfg = cfg
        self.motions = motions
        self.build = build
        vec_env_counters(self, cfg.num_envs, cfg.episode_s, cfg.seed, device)
        n = cfg.num_envs
        self.eval_mass = eval_mass
        pol = builtin_policy("ppo")
        self.rig_config = RigConfig(kp=pol.kp, kd=pol.kd)
        m0 = motions[0].at(0)
        self.scenes = [build_scene(build, config=self.rig_config, object_pos=m0["object_pose"][:3],
                                   object_quat=m0["object_pose"][3:], mass=build.mass,
                                   weld_solref=cfg.weld_solref)
                       for _ in range(n)]
        self.datas = [mujoco.MjData(s.rig.model) for s in self.scenes]
        self.grasps = [GraspMonitor(s.weld_ids, cfg.grip, grip_sites=s.grasp_site_ids)
                       for s in self.scenes]
        s0 = self.scenes[0]
        self.rig = s0.rig
        self._base_inertia = s0.rig.model.body_inertia[s0.object_body].copy()
        self._base_ipos = s0.rig.model.body_ipos[s0.object_body].copy()
        self.prior = LocoPrior(n, path_boost=cfg.path_boost)
        self._gait_tracks = None
        if cfg.base == "loco" and cfg.base_gait == "continue":
            self._gait_tracks = gait_tracks or [
                self.prior.phase_track(mo.arrays["policy_command"]) for mo in motions]
        self.tracker_base = (None if cfg.base == "loco"
                             else TrackingPolicy(cfg.base, num_envs=n))
        self.sampler = AdaptiveSampler(motions, horizon_s=0.0, rng=self.rng)
        self.frames = MotionFrames(motions)
        self.curriculum = MassCurriculum(cfg.curriculum)
        self._tracker_scale = action_scale()
        self.scale = residual_scale(cfg)
        self.pool = ThreadPoolExecutor(cfg.threads) if cfg.threads > 1 else None
        self.arm_dofs = self.rig.qvel_adr[list(g1.ARM_JOINTS)]
        mm = self.rig.model
        self._foot_geoms = np.array([g for g in range(mm.ngeom)
                                     if mm.geom_bodyid[g] in set(self.rig.foot_ids.tolist())
                                     and mm.geom_contype[g] != 0])
        lim = self.rig.joint_limits
        self.q_lo, self.q_hi = lim[:, 0], lim[:, 1]
        # Per-env episode state.
        self.motion_idx = np.zeros(n, dtype=int)
        self.cell_idx = np.zeros(n, dtype=int)
        self.t0 = np.zeros(n, dtype=int)
        self.mass = np.zeros(n)
        self.last_action = np.zeros((n, g1.NUM_JOINTS))
        self.base_targets = np.zeros((n, g1.NUM_JOINTS))
        self.dropped = np.zeros(n, dtype=bool)
        self.ep_return = np.zeros(n)
        self._ended: list[dict] = []
        self.reset_all()

    # -- reset ------------------------------------------------------------------------
    def reset_all(self) -> None:
        self._reset(np.arange(self.num_envs))
        self._compute_base()
        self.obs = self._observe()

    def _reset(self, ids: np.ndarray, *, starts: np.ndarray | None = None,
               motion_ids: np.ndarray | None = None) -> None:
        if len(ids) == 0:
            return
        mi, st, cells = self.sampler.sample(len(ids))
        if motion_ids is not None:
            mi = motion_ids
        if starts is not None:
            st = starts
        masses = (np.full(len(ids), self.eval_mass) if self.eval_mass is not None
                  else self.curriculum.sample(self.rng, len(ids)))
        for j, e in enumerate(ids):
            self.motion_idx[e], self.t0[e], self.cell_idx[e] = mi[j], st[j], cells[j]
            self.mass[e] = masses[j]
            self._reset_one(int(e))
        self.episode_length_buf[torch.as_tensor(ids)] = 0
        self.last_action[ids] = 0.0
        self.dropped[ids] = False
        self.ep_return[ids] = 0.0
        if self._gait_tracks is not None:
            self.prior.reset_along(ids, self._gait_tracks,
                                   [mo.arrays["action"] for mo in self.motions],
                                   self.motion_idx[ids], self.t0[ids], self._ref(ids, 0)["root_pose"])
        else:
            self.prior.reset(ids, self._ref(ids, 0)["root_pose"])
        if self.tracker_base is not None:
            self.tracker_base.reset(ids)

    def _reset_one(self, e: int) -> None:
        sc, d = self.scenes[e], self.datas[e]
        m = sc.rig.model
        ref = self.motions[self.motion_idx[e]].at(self.t0[e])
        ob = sc.object_body
        m.body_mass[ob] = self.mass[e]
        m.body_inertia[ob] = self._base_inertia * self.mass[e] / self.build.mass
        if self.cfg.randomize and self.eval_mass is None:
            m.body_ipos[ob] = self._base_ipos + self.rng.uniform(-1, 1, 3) * self.cfg.com_offset
            mu = self.rng.uniform(*self.cfg.friction)
            m.geom_friction[sc.rig.floor_geom, 0] = mu
            # Feet carry the contact priority: their friction is the one used.
            m.geom_friction[self._foot_geoms, 0] = self.rig.config.foot_friction * mu
        else:
            m.body_ipos[ob] = self._base_ipos
        mujoco.mj_resetData(m, d)
        rig = sc.rig
        a = rig.root_qpos_adr
        d.qpos[a:a + 7] = ref["root_pose"]
        d.qpos[rig.qpos_adr] = ref["joint_pos"]
        v = rig.root_qvel_adr
        d.qvel[v:v + 3] = ref["root_vel"][:3]
        d.qvel[v + 3:v + 6] = ref["root_vel"][3:]
        d.qvel[rig.qvel_adr] = ref["joint_vel"]
        oq, ov = sc.object_qpos_adr, sc.object_qvel_adr
        d.qpos[oq:oq + 7] = ref["object_pose"]
        d.qvel[ov:ov + 3] = ref["object_vel"][:3]
        d.qvel[ov + 3:ov + 6] = quat_rotate_inverse(ref["object_pose"][3:], ref["object_vel"][3:])
        d.ctrl[rig.ctrl_idx] = ref["action"]
        mujoco.mj_forward(m, d)
        close_hands(sc, d)
        mujoco.mj_forward(m, d)
        self.grasps[e].reset()

    # -- reference ---------------------------------------------------------------------
    def _ref(self, ids: np.ndarray, offset: int = 0) -> dict[str, np.ndarray]:
        t = self.t0[ids] + self.episode_length_buf.numpy()[ids] + offset
        mi = self.motion_idx[ids]
        return self.frames.at(mi, t)

    def _ref_done(self) -> np.ndarray:
        t = self.t0 + self.episode_length_buf.numpy()
        return self.frames.ended(self.motion_idx, t)

    # -- state ---------------------------------------------------------------------------
    def _gather(self) -> dict[str, np.ndarray]:
        rig = self.rig
        a, v = rig.root_qpos_adr, rig.root_qvel_adr
        n = self.num_envs
        root = np.empty((n, 7))
        rootv = np.empty((n, 6))
        q = np.empty((n, 29))
        qd = np.empty((n, 29))
        obj = np.empty((n, 7))
        objv = np.empty((n, 6))
        anchor = np.empty((n, 7))
        sc0 = self.scenes[0]
        oq, ov = sc0.object_qpos_adr, sc0.object_qvel_adr
        for e, d in enumerate(self.datas):
            root[e] = d.qpos[a:a + 7]
            rootv[e] = d.qvel[v:v + 6]
            q[e] = d.qpos[rig.qpos_adr]
            qd[e] = d.qvel[rig.qvel_adr]
            obj[e] = d.qpos[oq:oq + 7]
            objv[e, :3] = d.qvel[ov:ov + 3]
            objv[e, 3:] = d.qvel[ov + 3:ov + 6]
            anchor[e, :3] = d.xpos[rig.torso_id]
            anchor[e, 3:] = d.xquat[rig.torso_id]
        objv[:, 3:] = quat_rotate(obj[:, 3:], objv[:, 3:])  # body -> world angular velocity
        return {"root_pose": root, "root_vel": rootv, "joint_pos": q, "joint_vel": qd,
                "object_pose": obj, "object_vel": objv, "anchor_pose": anchor}

    def _observe_state(self) -> None:
        self.state = self._gather()
        self.ref_now = self._ref(np.arange(self.num_envs))

    def _compute_base(self) -> None:
        """The frozen base's joint targets for the current state. Call once per
        control step: both bases advance internal state (gait phase, last action)."""
        self._observe_state()
        s, ref = self.state, self.ref_now
        ids = np.arange(self.num_envs)
        if self.tracker_base is not None:
            self.base_targets = self.tracker_base.act(self._tracker_inputs())
        else:
            rs = RobotState(s["joint_pos"], s["joint_vel"], s["root_pose"][:, 3:7],
                            s["root_vel"][:, 3:6], s["root_vel"][:, :3])
            self.base_targets = self.prior.targets(rs, s["root_pose"][:, :3], ref,
                                                   self._ref(ids, LOOKAHEAD))

    def _tracker_inputs(self) -> TrackerInputs:
        s, ref = self.state, self.ref_now
        return TrackerInputs(
            root_quat=s["root_pose"][:, 3:7], root_lin_vel=s["root_vel"][:, :3],
            root_ang_vel=s["root_vel"][:, 3:6], joint_pos=s["joint_pos"],
            joint_vel=s["joint_vel"], anchor_pos=s["anchor_pose"][:, :3],
            anchor_quat=s["anchor_pose"][:, 3:], ref_joint_pos=ref["joint_pos"],
            ref_joint_vel=ref["joint_vel"], ref_anchor_pos=ref["anchor_pose"][:, :3],
            ref_anchor_quat=ref["anchor_pose"][:, 3:])

    # -- observations ----------------------------------------------------------------
    def _observe(self) -> TensorDict:
        s, ref = self.state, self.ref_now
        root = s["root_pose"]
        rq = root[:, 3:7]
        lin_b = quat_rotate_inverse(rq, s["root_vel"][:, :3])
        ref_p, ref_q = terms.in_heading_frame(root, ref["root_pose"][:, :3],
                                              ref["root_pose"][:, 3:7])
        parts = [
            terms.projected_gravity(rq), s["root_vel"][:, 3:6], lin_b,
            s["joint_pos"] - g1.DEFAULT_JOINT_POS, 0.1 * s["joint_vel"], self.last_action,
            ref_p, terms.rot6d(ref_q), ref["joint_pos"] - g1.DEFAULT_JOINT_POS,
            0.1 * ref["joint_vel"], self.base_targets - g1.DEFAULT_JOINT_POS,
        ]
        if self.cfg.observe_object:
            op, oq = terms.in_heading_frame(root, s["object_pose"][:, :3], s["object_pose"][:, 3:7])
            rop, roq = terms.in_heading_frame(ref["root_pose"], ref["object_pose"][:, :3],
                                              ref["object_pose"][:, 3:7])
            _, hq = terms.heading_frame(root)
            parts += [
                op, terms.rot6d(oq), quat_rotate_inverse(hq, s["object_vel"][:, :3]),
                quat_rotate_inverse(hq, s["object_vel"][:, 3:]),
                rop, terms.rot6d(roq), quat_rotate_inverse(hq, ref["object_vel"][:, :3]),
                quat_rotate_inverse(hq, ref["object_vel"][:, 3:]),
            ]
        actor = np.concatenate(parts, axis=1)
        e_p, e_r = terms.relative_object_errors(root, s["object_pose"], ref["root_pose"],
                                                ref["object_pose"])
        critic = np.concatenate([actor, self.mass[:, None], e_p[:, None], e_r[:, None],
                                 self.dropped[:, None].astype(float)], axis=1)
        if self.cfg.actor_obs == "tracker":
            # The fine-tuned tracker sees what it saw in Stage 2 (its own last
            # action included); the critic keeps the full carry state.
            actor = tracker_observation(self._tracker_inputs(), self.last_action)
        return TensorDict({"actor": torch.as_tensor(actor, dtype=torch.float32),
                           "critic": torch.as_tensor(critic, dtype=torch.float32)},
                          batch_size=[self.num_envs])

    def get_observations(self) -> TensorDict:
        return self.obs

    # -- stepping ----------------------------------------------------------------------
    def _step_env(self, e: int, targets: np.ndarray) -> None:
        sc, d = self.scenes[e], self.datas[e]
        m = sc.rig.model
        arm_dofs = self.arm_dofs
        d.ctrl[sc.rig.ctrl_idx] = targets
        self.grasps[e].begin_step()
        for k in range(DECIMATION):
            d.qfrc_applied[arm_dofs] = d.qfrc_bias[arm_dofs]
            mujoco.mj_step(m, d)
            # The first 0.2 s after a reset are exempt: the episode starts from a
            # massless demo's state, and the arms' sag under the sudden load is
            # an artifact of the reset, not of the policy.
            if k % 2 == 1 and self.episode_length_buf[e] >= GRIP_GRACE_STEPS \
                    and self.grasps[e].check(m, d):
                self.dropped[e] = True

    def _step_range(self, ids, targets) -> None:
        for e in ids:
            self._step_env(int(e), targets[e])

    def physics(self, targets: np.ndarray) -> None:
        if self.pool is None:
            self._step_range(range(self.num_envs), targets)
            return
        chunks = np.array_split(np.arange(self.num_envs), self.cfg.threads)
        list(self.pool.map(lambda c: self._step_range(c, targets), chunks))

    def targets_for(self, action: np.ndarray) -> np.ndarray:
        if self.cfg.residual:
            return self.base_targets + self.scale * action
        if self.cfg.actor_obs == "tracker":
            return g1.DEFAULT_JOINT_POS + self._tracker_scale * action
        return g1.DEFAULT_JOINT_POS + 0.25 * action

    def step(self, actions: torch.Tensor):
        a = np.clip(actions.detach().cpu().numpy().astype(np.float64), -10, 10)
        prev = self.last_action.copy()
        self.physics(self.targets_for(a))
        self.last_action = a
        self.episode_length_buf += 1
        self._observe_state()
        s, ref = self.state, self.ref_now
        rc = self.cfg.reward
        e_p, e_r = terms.relative_object_errors(s["root_pose"], s["object_pose"],
                                                ref["root_pose"], ref["object_pose"])
        r_obj = terms.object_tracking(e_p, e_r, lam_p=rc.lam_p, lam_w=rc.lam_w,
                                      lam_theta=rc.lam_theta)
        e_q = np.linalg.norm(s["joint_pos"] - ref["joint_pos"], axis=1)
        e_anchor = quat_geodesic(s["anchor_pose"][:, 3:], ref["anchor_pose"][:, 3:])
        e_v = np.linalg.norm(s["root_vel"][:, :2] - ref["root_vel"][:, :2], axis=1)
        e_anchor_p = np.linalg.norm(s["anchor_pose"][:, :3] - ref["anchor_pose"][:, :3], axis=1)
        reward = (rc.object_weight * r_obj
                  + rc.joint_weight * terms.gaussian(e_q, rc.joint_sigma)
                  + rc.anchor_rot_weight * terms.gaussian(e_anchor, rc.anchor_rot_sigma)
                  + rc.lin_vel_weight * terms.gaussian(e_v, rc.lin_vel_sigma)
                  + rc.anchor_pos_weight * terms.gaussian(e_anchor_p, rc.anchor_pos_sigma)
                  - rc.action_rate * terms.action_rate(a, prev)
                  - rc.joint_limit * terms.joint_limit_violation(s["joint_pos"], self.q_lo,
                                                                 self.q_hi))
        grip_load = np.stack([g.load for g in self.grasps])
        if rc.grip_load:
            reward = reward - rc.grip_load * terms.grip_overload(grip_load, onset=rc.grip_onset)
        fell = s["root_pose"][:, 2] < self.cfg.min_pelvis_height
        lost = (e_p > self.cfg.max_object_error) | (e_r > self.cfg.max_object_rot_error)
        bound = np.inf if self.cfg.max_path_error is None else self.cfg.max_path_error
        off_path = e_anchor_p > bound
        terminated = fell | lost | self.dropped | off_path
        timeout = (self.episode_length_buf.numpy() >= self.max_episode_length) | self._ref_done()
        done = terminated | timeout
        self.ep_return += reward
        self.last_metrics = {"object_pos_error": e_p, "object_rot_error": e_r,
                             "joint_error": e_q, "anchor_pos_error": e_anchor_p,
                             "fell": fell, "lost": lost, "off_path": off_path,
                             "grip_load": grip_load.max(axis=1),
                             "dropped": self.dropped.copy()}
        ids = np.nonzero(done)[0]
        log_info = {}
        if len(ids):
            failed = terminated[ids]
            self.sampler.update(self.cell_idx[ids], failed)
            for e, f in zip(ids, failed, strict=True):
                self._ended.append({"length_s": float(self.episode_length_buf[e]) * CONTROL_DT,
                                    "failed": bool(f), "mass": float(self.mass[e]),
                                    "dropped": bool(self.dropped[e]), "fell": bool(fell[e]),
                                    "off_path": bool(off_path[e])})
                if self.eval_mass is None:
                    self.curriculum.record(bool(f))
            self._reset(ids)
        # Once per step, after the resets, so no base advances its gait twice.
        self._compute_base()
        recent = self._ended[-200:]
        if recent:
            log_info = {
                "/carry/episode_length_s": float(np.mean([x["length_s"] for x in recent])),
                "/carry/failure_rate": float(np.mean([x["failed"] for x in recent])),
                "/carry/drop_rate": float(np.mean([x["dropped"] for x in recent])),
                "/carry/off_path_rate": float(np.mean([x["off_path"] for x in recent])),
                "/carry/mass_lo": float(self.curriculum.range[0]),
                "/carry/mass_hi": float(self.curriculum.range[1]),
            }
        log_info["/carry/grip_load"] = float(np.mean(self.last_metrics["grip_load"]))
        log_info["/carry/anchor_pos_error"] = float(np.mean(e_anchor_p))
        self.obs = self._observe()
        extras = {"time_outs": torch.as_tensor(timeout & ~terminated), "log": log_info}
        return (self.obs, torch.as_tensor(reward, dtype=torch.float32),
                torch.as_tensor(done), extras)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def env_config(**overrides) -> CarryEnvConfig:
    """A CarryEnvConfig with nested overrides (curriculum=..., reward=... as dicts)."""
    base = CarryEnvConfig()
    for key in ("curriculum", "reward"):
        if isinstance(overrides.get(key), dict):
            overrides[key] = dataclasses.replace(getattr(base, key), **overrides[key])
    return dataclasses.replace(base, **overrides)
