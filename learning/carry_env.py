"""Batched Stage-3 environment: the G1 carrying a real-mass object along a reference.

N copies of datagen's scene (the rig, the object at its real mass, the hand
welds with limited grip) step on a ``SimBackend`` (native MuJoCo on CPU
threads). The base action comes from a frozen base: the locomotion prior (the
pretrained locomotion policy on the legs and waist, driven along the
reference's root path, with the reference's arm joints as arm targets) or an
exported tracker. The learned policy adds a per-joint-scaled residual.
Observations are computed batched from gathered state (``terms``), rewards
and terminations as named pure terms (``carry_terms``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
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
from datagen.sim.rotations import quat_rotate, quat_rotate_inverse
from datagen.sim.scene import build_scene, weld_data
from datagen.sim.tracking_policy import (
    TrackerInputs,
    TrackingPolicy,
    action_scale,
    tracker_observation,
)
from learning import carry_terms, terms
from learning.arm_load import reference_arm_load
from learning.backends import make_backend
from learning.carry_terms import RewardConfig, TerminationLimits
from learning.descriptor import DESCRIPTOR_NAMES, build_descriptor
from learning.errors import LearningError
from learning.grasp import GripStrength, WeldWrenches, grip_check, grip_check_world
from learning.loco_prior import LOOKAHEAD, LocoPrior
from learning.motion import AdaptiveSampler, Motion, MotionFrames, vec_env_counters
from learning.sim_backend import BACKENDS, NativeBackend

log = logging.getLogger(__name__)
GRIP_GRACE_STEPS = 10
GRIP_CHECK_SUBSTEPS = 2  # physics steps between grip checks (10 ms)
ENDED_KEPT = 200  # ended episodes kept for the training log's rates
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
    # The simulation backend (learning.backends): "cpu" native MuJoCo on
    # ``threads`` threads, "cuda" MuJoCo Warp on the GPU, "warp-cpu" MuJoCo Warp
    # on its CPU device (parity tests). Records without it ran on "cpu".
    backend: str = "cpu"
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
    # An object-conditioned policy: the actor also sees the object's descriptor
    # (learning.descriptor: extents, nominal mass, CoM and inertia about the grasp
    # midpoint, hand separation). The true mass is the nominal one scaled by
    # U(1 - mass_noise, 1 + mass_noise); it, the floor friction and the CoM shift
    # reach the critic only.
    object_obs: bool = False
    mass_noise: float = 0.15
    # The residual also corrects the locomotion prior's velocity command: three
    # more actions, command_scale (m/s, m/s, rad/s) per unit, added after the path
    # tracker. Carrying a load ahead, the policy walks faster than its command;
    # joint residuals alone cannot slow its gait down.
    command_residual: bool = False
    command_scale: tuple[float, float, float] = (0.2, 0.1, 0.3)
    # Training only, several objects: the worlds are shared among the objects in
    # proportion to these weights ((name, weight) pairs; objects not named weigh
    # 1), so the kinds that fail most get more of the experience.
    object_weights: tuple[tuple[str, float], ...] = ()
    # Training only: each world's mass at most this share of its object's static
    # arm limit (``learning.arm_load`` over its references' carry pose), so no
    # world trains at a mass no policy can hold (None: the curriculum's masses).
    arm_limit_cap: float | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; choose one of "
                             f"{', '.join(BACKENDS)}")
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
        if not 0 <= self.mass_noise < 0.5:
            raise ValueError(f"mass_noise must be within 0..0.5, got {self.mass_noise}")
        if self.command_residual and (self.base != "loco" or not self.residual):
            raise ValueError("command_residual corrects the locomotion prior's command: it "
                             "needs base='loco' and a residual policy")
        if len(self.command_scale) != 3 or min(self.command_scale) <= 0:
            raise ValueError(f"command_scale needs three positive scales, got "
                             f"{self.command_scale}")
        if any(not w > 0 for _, w in self.object_weights):
            raise ValueError(f"object weights must be positive, got {self.object_weights}")
        if self.arm_limit_cap is not None and not 0 < self.arm_limit_cap <= 1:
            raise ValueError(f"arm_limit_cap is a share of the arm limit within (0, 1], got "
                             f"{self.arm_limit_cap}")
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
                   "path_boost", "object_obs", "mass_noise", "command_residual",
                   "command_scale")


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


def may_train_on_several_objects(cfg: CarryEnvConfig) -> bool:
    """Whether one policy of ``cfg`` may train over several objects: it sees
    which object it holds (the descriptor), or it is the blind fine-tuning
    baseline (``observe_object`` False), which by design sees no object and is
    trained on the mix to show what that costs."""
    return cfg.object_obs or not cfg.observe_object


def require_object_obs(cfg: CarryEnvConfig) -> None:
    """Refuse one policy over several objects that cannot tell them apart
    (``may_train_on_several_objects``)."""
    if not may_train_on_several_objects(cfg):
        raise LearningError("one policy over several objects must see which object it "
                            "holds: train it with the object descriptor (object_obs)")


def split_envs(total: int, parts: int, weights: list[float] | None = None) -> list[int]:
    """``total`` worlds shared among ``parts`` objects in proportion to
    ``weights`` (default: evenly), at least one each, the remainder to the
    largest fractions (ties to the earlier object)."""
    if parts < 1 or total < parts:
        raise LearningError(f"{total} envs cannot be shared among {parts} objects: pass "
                            f"--envs {max(parts, 1)} or more")
    w = np.ones(parts) if weights is None else np.asarray(weights, dtype=float)
    # One world each first, the rest by weight.
    quota = (total - parts) * w / w.sum()
    counts = 1 + np.floor(quota).astype(int)
    order = sorted(range(parts), key=lambda i: (-(quota[i] - np.floor(quota[i])), i))
    for i in order[:total - int(counts.sum())]:
        counts[i] += 1
    return [int(c) for c in counts]


def object_weights(cfg: CarryEnvConfig, names: list[str]) -> list[float]:
    """Each of ``names``' weight in ``cfg.object_weights`` (1 when not named),
    every named object checked to be one of them."""
    given = dict(cfg.object_weights)
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise LearningError(f"object weights name {', '.join(unknown)}, not among the "
                            f"trained objects: {', '.join(names)}")
    return [float(given.get(n, 1.0)) for n in names]


class CarryEnv:
    """rsl-rl VecEnv interface (``get_observations``, ``step``) over N carry scenes.

    Besides the VecEnv calls, evaluation uses ``reset_to`` (every world at a
    chosen reference frame and mass), ``gait_tracks`` (to share the replayed
    gait phases between batches), ``state``, ``ref_now`` and ``last_metrics``.

    Its worlds may hold several objects (``objects``): each object has its own
    scene, references and share of the worlds (``world_object``, fixed), and the
    batched state, observation, reward and base are computed over all worlds at
    once, so one object-conditioned policy trains on every object at the cost
    of one env."""

    def __init__(self, motions: list[Motion] | None, build, cfg: CarryEnvConfig, *,
                 device: str = "cpu", eval_mass: float | None = None,
                 gait_tracks: list | None = None, record_wrench: bool = False,
                 objects: list[tuple[str, list[Motion], object]] | None = None) -> None:
        """``gait_tracks``: the motions' ``LocoPrior.phase_track``s when already
        replayed (an evaluation's later batches), else replayed here.
        ``record_wrench``: keep ``wrench_mean``, each hand's force and torque on
        the object (world frame, torque about its grasp site) averaged over the
        physics steps of the last control step. ``objects``: (name, motions,
        build) of each object, the worlds shared among them in order
        (``split_envs``; give ``motions`` and ``build`` as None); the cpu backend
        only, whose worlds may simulate different scenes."""
        if objects is None:
            objects = [(build.name, motions, build)]
        elif motions is not None or build is not None:
            raise LearningError("give either motions and build, or objects")
        if len(objects) > 1:
            require_object_obs(cfg)
        self.cfg = cfg
        self.record_wrench = record_wrench
        self.wrench_mean: np.ndarray | None = None
        self.object_names = [name for name, _, _ in objects]
        self.builds = [b for _, _, b in objects]
        self.object_motions = [list(ms) for _, ms, _ in objects]
        self.motions = [mo for ms in self.object_motions for mo in ms]
        self._motion_offset = np.cumsum([0] + [len(ms) for ms in self.object_motions])
        self.build = self.builds[0]
        vec_env_counters(self, cfg.num_envs, cfg.episode_s, cfg.seed, device)
        n = cfg.num_envs
        self.world_object = np.repeat(np.arange(len(objects)), split_envs(
            n, len(objects), object_weights(cfg, self.object_names)))
        # Each world's object's grasp midpoint (its frame): where the object's
        # position error is taken.
        self.object_point = np.stack([
            (b.grasp_frames["left"][0] + b.grasp_frames["right"][0]) / 2
            for b in self.builds])[self.world_object]
        if cfg.command_residual:
            self.num_actions = g1.NUM_JOINTS + 3
        self.eval_mass = eval_mass
        pol = builtin_policy("ppo")
        self.rig_config = RigConfig(kp=pol.kp, kd=pol.kd)
        # One scene per object is the template of its worlds; the backend keeps
        # what differs per world (the object's mass, inertia and CoM, friction,
        # the weld poses). The scenes share one structure, so every index into
        # the batched state is the first scene's.
        self.scenes = []
        for b, ms in zip(self.builds, self.object_motions, strict=True):
            m0 = ms[0].at(0)
            self.scenes.append(build_scene(b, config=self.rig_config,
                                           object_pos=m0["object_pose"][:3],
                                           object_quat=m0["object_pose"][3:], mass=b.mass,
                                           weld_solref=cfg.weld_solref))
        self.scene = sc = self.scenes[0]
        self.rig = rig = sc.rig
        mm = rig.model
        # Per object, the heaviest mass training draws (kg).
        self.mass_cap = np.full(len(self.builds), np.inf)
        if cfg.arm_limit_cap is not None:
            for k, (b, ms) in enumerate(zip(self.builds, self.object_motions, strict=True)):
                load = reference_arm_load(b, ms[-1], rig_config=self.rig_config)
                self.mass_cap[k] = cfg.arm_limit_cap * load.max_mass
                log.info("%s: training masses capped at %.2f kg (%.0f %% of its %.2f kg arm "
                         "limit)", self.object_names[k], self.mass_cap[k],
                         100 * cfg.arm_limit_cap, load.max_mass)
        self.arm_dofs = rig.qvel_adr[list(g1.ARM_JOINTS)]
        # Watched bodies: the torso (anchor), the object and the hands, whose
        # poses place the welds at a reset.
        self._bodies = np.array([rig.torso_id, sc.object_body, *rig.hand_ids])
        # Per object: the object's inertia and CoM at its nominal mass.
        self._base_inertia = np.stack([s.rig.model.body_inertia[s.object_body]
                                       for s in self.scenes])
        self._base_ipos = np.stack([s.rig.model.body_ipos[s.object_body] for s in self.scenes])
        self._build_mass = np.array([b.mass for b in self.builds], dtype=float)
        foot_bodies = set(rig.foot_ids.tolist())
        self._foot_geoms = np.array([g for g in range(mm.ngeom) if mm.geom_bodyid[g] in foot_bodies
                                     and mm.geom_contype[g] != 0])
        # Floor and feet: randomized together (the feet carry the contact priority).
        self._friction_geoms = np.r_[rig.floor_geom, self._foot_geoms]
        self._friction0 = mm.geom_friction[self._friction_geoms].copy()
        for name, s in zip(self.object_names[1:], self.scenes[1:], strict=True):
            m = s.rig.model
            if not (np.array_equal(m.geom_bodyid[self._friction_geoms],
                                   mm.geom_bodyid[self._friction_geoms])
                    and np.array_equal(m.geom_friction[self._friction_geoms], self._friction0)
                    and np.array_equal(s.weld_ids, sc.weld_ids)
                    and np.array_equal(s.grasp_site_ids, sc.grasp_site_ids)
                    and s.object_body == sc.object_body
                    and s.object_qpos_adr == sc.object_qpos_adr):
                raise LearningError(f"the scenes of {self.object_names[0]} and {name} "
                                    "place the floor, feet, welds or object differently; their "
                                    "worlds cannot share one env")
        # The feed-forward compensates the arms' weight before each physics
        # step; kinematics are left as the last step's forward pass computed
        # them, which the delivered policies were trained and evaluated with.
        several = len(self.scenes) > 1
        self.sim = make_backend(cfg.backend, mm, n, bodies=self._bodies,
                                contact_bodies=np.zeros(0, dtype=int), threads=cfg.threads,
                                root_body=rig.pelvis_id, bias_dofs=self.arm_dofs, refresh=False,
                                scenes=[s.rig.model for s in self.scenes] if several else None,
                                world_scene=self.world_object if several else None)
        self.prior = LocoPrior(n, path_boost=cfg.path_boost)
        self._gait_tracks = None
        if cfg.base == "loco" and cfg.base_gait == "continue":
            self._gait_tracks = gait_tracks or [
                self.prior.phase_track(mo.arrays["policy_command"]) for mo in self.motions]
        self.tracker_base = (None if cfg.base == "loco"
                             else TrackingPolicy(cfg.base, num_envs=n))
        # Each object's references are sampled for its own worlds.
        self.samplers = [AdaptiveSampler(ms, horizon_s=0.0, rng=self.rng)
                         for ms in self.object_motions]
        self.sampler = self.samplers[0]
        self.frames = MotionFrames(self.motions)
        self.curriculum = MassCurriculum(cfg.curriculum)
        self._tracker_scale = action_scale()
        self.scale = residual_scale(cfg)
        self.limits = TerminationLimits(
            max_object_error=cfg.max_object_error, max_object_rot_error=cfg.max_object_rot_error,
            min_pelvis_height=cfg.min_pelvis_height, max_path_error=cfg.max_path_error)
        # The grip checks' weld reader, and which worlds they judge this step.
        # The native backend runs them on its threads between physics steps;
        # other backends step and check all worlds in turn.
        self._weld_reader = WeldWrenches(mm, sc.weld_ids)
        self._checked = np.zeros(n, dtype=bool)
        self._world_checks = isinstance(self.sim, NativeBackend)
        lim = rig.joint_limits
        self.q_lo, self.q_hi = lim[:, 0], lim[:, 1]
        # Per-env episode state.
        hands = len(sc.weld_ids)
        self.motion_idx = np.zeros(n, dtype=int)
        self.cell_idx = np.zeros(n, dtype=int)
        self.t0 = np.zeros(n, dtype=int)
        self.mass = np.zeros(n)  # simulated (true) kg
        self.nominal_mass = np.zeros(n)  # what the descriptor says, kg
        self.friction_mu = np.full(n, float(self._friction0[0, 0]))
        self.com_shift = np.zeros((n, 3))
        self.descriptor = np.zeros((n, len(DESCRIPTOR_NAMES)), dtype=np.float32)
        self.command_offset = np.zeros((n, 3))
        self.last_action = np.zeros((n, g1.NUM_JOINTS))
        self.base_targets = np.zeros((n, g1.NUM_JOINTS))
        self.dropped = np.zeros(n, dtype=bool)
        self.ep_return = np.zeros(n)
        # Per hand: consecutive overloaded grip checks, and the control step's
        # largest wrench-to-strength ratio.
        self._grip_over = np.zeros((n, hands), dtype=int)
        self.grip_load = np.zeros((n, hands))
        self._ended: deque[dict] = deque(maxlen=ENDED_KEPT)
        self.reset_all()

    # -- public interface beyond the VecEnv ----------------------------------------------
    @property
    def gait_tracks(self) -> list | None:
        """The motions' replayed gait phases (None when the base does not start
        mid-gait): pass them to the next env over the same motions."""
        return self._gait_tracks

    @property
    def ended_episodes(self) -> list[dict]:
        """The last ENDED_KEPT ended episodes, oldest first: length_s, failed, mass,
        dropped, fell, off_path."""
        return list(self._ended)

    def reset_to(self, motion_ids: np.ndarray, starts: np.ndarray, *,
                 masses: np.ndarray | None = None) -> TensorDict:
        """Start every world's episode at frame ``starts[e]`` of motion
        ``motion_ids[e]`` (and, given, at ``masses[e]`` kg; later resets draw
        masses as before). Returns the new observation."""
        n = self.num_envs
        if len(motion_ids) != n or len(starts) != n or (masses is not None and len(masses) != n):
            raise ValueError(f"reset_to takes one motion, start and mass per world ({n})")
        self._reset(np.arange(n), starts=np.asarray(starts), motion_ids=np.asarray(motion_ids),
                    masses=None if masses is None else np.asarray(masses, dtype=float))
        self.update_base()
        self.obs = self._observe()
        return self.obs

    # -- reset ------------------------------------------------------------------------
    def reset_all(self) -> None:
        self._reset(np.arange(self.num_envs))
        self.update_base()
        self.obs = self._observe()

    def _reset(self, ids: np.ndarray, *, starts: np.ndarray | None = None,
               motion_ids: np.ndarray | None = None, masses: np.ndarray | None = None) -> None:
        if len(ids) == 0:
            return
        mi, st, cells = self._sample(ids)
        if motion_ids is not None:
            mi = motion_ids
        if starts is not None:
            st = starts
        if masses is None and self.eval_mass is not None:
            masses = np.full(len(ids), self.eval_mass)
        elif masses is None:
            masses = np.minimum(self.curriculum.sample(self.rng, len(ids)),
                                self.mass_cap[self.world_object[ids]])
        true = np.asarray(masses, dtype=float)
        if self.cfg.object_obs and self.cfg.randomize and self.eval_mass is None:
            true = true * self.rng.uniform(1 - self.cfg.mass_noise, 1 + self.cfg.mass_noise,
                                           len(ids))
        for j, e in enumerate(ids):
            self.motion_idx[e], self.t0[e], self.cell_idx[e] = mi[j], st[j], cells[j]
            self.mass[e] = true[j]
            self.nominal_mass[e] = masses[j]
            if self.cfg.object_obs:
                self.descriptor[e] = build_descriptor(self.builds[self.world_object[e]],
                                                      mass=max(masses[j], 1e-3)).vector()
        self.command_offset[ids] = 0.0
        self._reset_worlds(np.asarray(ids, dtype=int))
        self.episode_length_buf[torch.as_tensor(ids)] = 0
        self.last_action[ids] = 0.0
        self.dropped[ids] = False
        self.ep_return[ids] = 0.0
        self._grip_over[ids] = 0
        self.grip_load[ids] = 0.0
        if self._gait_tracks is not None:
            self.prior.reset_along(ids, self._gait_tracks,
                                   [mo.arrays["action"] for mo in self.motions],
                                   self.motion_idx[ids], self.t0[ids], self._ref(ids, 0)["root_pose"])
        else:
            self.prior.reset(ids, self._ref(ids, 0)["root_pose"])
        if self.tracker_base is not None:
            self.tracker_base.reset(ids)

    def _sample(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (global motion index), start frame and sampler cell for
        each world of ``ids``, each drawn by its object's sampler."""
        if len(self.samplers) == 1:
            return self.samplers[0].sample(len(ids))
        mi, st, cells = (np.zeros(len(ids), dtype=int) for _ in range(3))
        obj = self.world_object[ids]
        for k in np.unique(obj):
            sel = obj == k
            m_k, st[sel], cells[sel] = self.samplers[k].sample(int(sel.sum()))
            mi[sel] = m_k + self._motion_offset[k]
        return mi, st, cells

    def _update_samplers(self, ids: np.ndarray, failed: np.ndarray) -> None:
        obj = self.world_object[ids]
        for k in np.unique(obj):
            sel = obj == k
            self.samplers[k].update(self.cell_idx[ids[sel]], failed[sel])

    def _reset_worlds(self, ids: np.ndarray) -> None:
        """Worlds ``ids`` at their episode's mass, randomization and start frame,
        the object welded in both hands where the reference holds it."""
        k = len(ids)
        sc, rig, m = self.scene, self.rig, self.rig.model
        ob = sc.object_body
        mass = self.mass[ids]
        obj = self.world_object[ids]
        self.sim.set_model_field(ids, "body_mass", ob, mass)
        self.sim.set_model_field(ids, "body_inertia", ob, np.stack(
            [self._base_inertia[obj[j]] * mass[j] / self._build_mass[obj[j]] for j in range(k)]))
        ipos = self._base_ipos[obj].copy()
        if self.cfg.randomize and self.eval_mass is None:
            friction = np.repeat(self._friction0[None], k, axis=0)
            for j in range(k):  # per world: CoM shift, then floor friction
                shift = self.rng.uniform(-1, 1, 3) * self.cfg.com_offset
                ipos[j] = self._base_ipos[obj[j]] + shift
                mu = self.rng.uniform(*self.cfg.friction)
                self.com_shift[ids[j]], self.friction_mu[ids[j]] = shift, mu
                friction[j, 0, 0] = mu
                friction[j, 1:, 0] = self.rig.config.foot_friction * mu
            self.sim.set_model_field(ids, "geom_friction", self._friction_geoms, friction)
        self.sim.set_model_field(ids, "body_ipos", ob, ipos)
        qpos = np.repeat(m.qpos0[None], k, axis=0)
        qvel = np.zeros((k, m.nv))
        ctrl = np.zeros((k, m.nu))
        a, v = rig.root_qpos_adr, rig.root_qvel_adr
        oq, ov = sc.object_qpos_adr, sc.object_qvel_adr
        for j, e in enumerate(ids):
            ref = self.motions[self.motion_idx[e]].at(self.t0[e])
            qpos[j, a:a + 7] = ref["root_pose"]
            qpos[j, rig.qpos_adr] = ref["joint_pos"]
            qvel[j, v:v + 3] = ref["root_vel"][:3]
            qvel[j, v + 3:v + 6] = ref["root_vel"][3:]
            qvel[j, rig.qvel_adr] = ref["joint_vel"]
            qpos[j, oq:oq + 7] = ref["object_pose"]
            qvel[j, ov:ov + 3] = ref["object_vel"][:3]
            qvel[j, ov + 3:ov + 6] = quat_rotate_inverse(ref["object_pose"][3:],
                                                         ref["object_vel"][3:])
            ctrl[j, rig.ctrl_idx] = ref["action"]
        self.sim.reset(ids, qpos, qvel, ctrl)
        # Close the hands: each weld holds the object where it is now.
        s = self.sim.state()
        welds = np.empty((k, len(sc.weld_ids), mujoco.mjNEQDATA))
        for j, e in enumerate(ids):
            pos, quat = s.xpos[e], s.xquat[e]
            for h in range(len(sc.weld_ids)):
                welds[j, h] = weld_data(pos[2 + h], quat[2 + h], pos[1], quat[1])
        self.sim.set_model_field(ids, "eq_data", sc.weld_ids, welds)
        self.sim.set_eq_active(ids, sc.weld_ids, np.ones((k, len(sc.weld_ids)), dtype=bool))
        self.sim.forward(ids)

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
        s = self.sim.state()
        rig, sc = self.rig, self.scene
        a, v = rig.root_qpos_adr, rig.root_qvel_adr
        oq, ov = sc.object_qpos_adr, sc.object_qvel_adr
        obj = s.qpos[:, oq:oq + 7].copy()
        objv = s.qvel[:, ov:ov + 6].copy()
        objv[:, 3:] = quat_rotate(obj[:, 3:], objv[:, 3:])  # body -> world angular velocity
        return {"root_pose": s.qpos[:, a:a + 7].copy(), "root_vel": s.qvel[:, v:v + 6].copy(),
                "joint_pos": s.qpos[:, rig.qpos_adr], "joint_vel": s.qvel[:, rig.qvel_adr],
                "object_pose": obj, "object_vel": objv,
                "anchor_pose": np.concatenate([s.xpos[:, 0], s.xquat[:, 0]], axis=1)}

    def _observe_state(self) -> None:
        self.state = self._gather()
        self.ref_now = self._ref(np.arange(self.num_envs))

    def update_base(self) -> None:
        """Observe the state and compute the frozen base's joint targets for it.
        Call once per control step: both bases advance internal state (gait
        phase, last action)."""
        self._observe_state()
        s, ref = self.state, self.ref_now
        ids = np.arange(self.num_envs)
        if self.tracker_base is not None:
            self.base_targets = self.tracker_base.act(self._tracker_inputs())
        else:
            rs = RobotState(s["joint_pos"], s["joint_vel"], s["root_pose"][:, 3:7],
                            s["root_vel"][:, 3:6], s["root_vel"][:, :3])
            offset = self.command_offset if self.cfg.command_residual else None
            self.base_targets = self.prior.targets(rs, s["root_pose"][:, :3], ref,
                                                   self._ref(ids, LOOKAHEAD),
                                                   command_offset=offset)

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
        if self.cfg.object_obs:
            parts.append(self.descriptor)
        if self.cfg.command_residual:
            parts.append(self.command_offset / np.asarray(self.cfg.command_scale))
        actor = np.concatenate(parts, axis=1)
        e_p, e_r = terms.relative_object_errors(root, s["object_pose"], ref["root_pose"],
                                                ref["object_pose"], about=self.object_point)
        privileged = [self.mass[:, None], e_p[:, None], e_r[:, None],
                      self.dropped[:, None].astype(float)]
        if self.cfg.object_obs:
            privileged += [(self.mass / np.maximum(self.nominal_mass, 1e-3))[:, None],
                           self.friction_mu[:, None], self.com_shift]
        critic = np.concatenate([actor, *privileged], axis=1)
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
    def world_checked_physics(self, targets: np.ndarray) -> np.ndarray | None:
        """The actuator controls for ``targets`` (n, 29) when this env's control
        step is a native-backend step with each world's grip checked on its own
        thread (``_check_world`` every GRIP_CHECK_SUBSTEPS), ready to be stepped,
        alone or with other envs' worlds (``sim_backend.step_together``); None when
        it is not (other backends, recorded wrenches): then call ``physics``."""
        if self.record_wrench or not self._world_checks:
            return None
        self._checked = self._start_physics()
        return self._ctrl_for(targets)

    def _start_physics(self) -> np.ndarray:
        """Clear the control step's grip loads; the worlds whose grip is judged."""
        self.grip_load[:] = 0.0
        # The first 0.2 s after a reset are exempt: the episode starts from a
        # massless demo's state, and the arms' sag under the sudden load is
        # an artifact of the reset, not of the policy.
        return self.episode_length_buf.numpy() >= GRIP_GRACE_STEPS

    def _ctrl_for(self, targets: np.ndarray) -> np.ndarray:
        ctrl = np.zeros((self.num_envs, self.rig.model.nu))
        ctrl[:, self.rig.ctrl_idx] = targets
        return ctrl

    def physics(self, targets: np.ndarray) -> None:
        """One control step of physics toward joint ``targets`` (n, 29), the grip
        checked every GRIP_CHECK_SUBSTEPS physics steps."""
        ctrl = self.world_checked_physics(targets)
        if ctrl is not None:
            # Each world's checks on the thread that steps it: one pass of the
            # thread pool per control step instead of one per check and step.
            self.sim.step(ctrl, DECIMATION, check=self._check_world, every=GRIP_CHECK_SUBSTEPS)
            return
        ctrl = self._ctrl_for(targets)
        checked = self._start_physics()
        if not self.record_wrench:
            for _ in range(DECIMATION // GRIP_CHECK_SUBSTEPS):
                self.sim.step(ctrl, GRIP_CHECK_SUBSTEPS)
                self._check_grip(checked)
            return
        # One physics step at a time: the weld forces of every step, averaged,
        # are what changed the object's momentum over the control step.
        sc = self.scene
        self.wrench_mean = np.zeros((self.num_envs, len(sc.weld_ids), 6))
        for i in range(DECIMATION):
            self.sim.step(ctrl, 1)
            self.wrench_mean += self.sim.weld_wrenches(sc.weld_ids, sc.grasp_site_ids,
                                                       vectors=True) / DECIMATION
            if (i + 1) % GRIP_CHECK_SUBSTEPS == 0:
                self._check_grip(checked)

    def _check_grip(self, checked: np.ndarray) -> None:
        """Release the hands whose wrench has exceeded the grip (``grip_check``)."""
        welds = self.scene.weld_ids
        wrench = self.sim.weld_wrenches(welds, self.scene.grasp_site_ids)
        holding = self.sim.eq_active(welds)
        self._grip_over, load, let_go = grip_check(wrench, holding & checked[:, None],
                                                   self._grip_over, self.cfg.grip)
        self.grip_load = np.maximum(self.grip_load, load)
        worlds = np.nonzero(let_go.any(axis=1))[0]
        if len(worlds):
            self.sim.set_eq_active(worlds, welds, holding[worlds] & ~let_go[worlds])
            self.dropped[worlds] = True

    def _check_world(self, e: int, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """``_check_grip`` for world ``e`` alone, on its own ``MjData`` (called by
        the native backend between physics steps; each world's rows are written
        by one thread only)."""
        if not self._checked[e]:
            # Nothing to judge: counts and loads stay as they are (``grip_check``
            # of unchecked hands), so the wrench read is skipped.
            return
        welds = self.scene.weld_ids
        holding = data.eq_active[welds].astype(bool).tolist()
        if not any(holding):
            return
        wrench = self._weld_reader.held_magnitudes(data, self.scene.grasp_site_ids, holding)
        let_go = grip_check_world(wrench, holding, self._grip_over[e], self.grip_load[e],
                                  self.cfg.grip)
        for h in let_go:
            data.eq_active[welds[h]] = 0
        if let_go:
            self.dropped[e] = True

    def targets_for(self, action: np.ndarray) -> np.ndarray:
        """Joint targets for ``action`` (its first 29 numbers: the command
        corrections, when there are any, act through the base's next step)."""
        action = action[:, :g1.NUM_JOINTS]
        if self.cfg.residual:
            return self.base_targets + self.scale * action
        if self.cfg.actor_obs == "tracker":
            return g1.DEFAULT_JOINT_POS + self._tracker_scale * action
        return g1.DEFAULT_JOINT_POS + 0.25 * action

    def step(self, actions: torch.Tensor):
        a, prev = self.begin_step(actions)
        self.physics(self.applied_targets)
        return self.end_step(a, prev)

    def begin_step(self, actions: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """``step`` up to its physics: the clipped action and the last one, with
        ``applied_targets`` set. ``physics(applied_targets)`` (or a joint pass)
        then ``end_step`` finish it; ``MultiCarryEnv`` steps its objects' worlds
        between the two."""
        a = np.clip(actions.detach().cpu().numpy().astype(np.float64), -10, 10)
        prev = self.last_action.copy()
        # Kept for recorders: the joint targets this step sent to the actuators.
        self.applied_targets = self.targets_for(a)
        return a, prev

    def end_step(self, a: np.ndarray, prev: np.ndarray):
        """``step`` after its physics (see ``begin_step``); returns what ``step`` does."""
        if self.cfg.command_residual:
            self.command_offset = a[:, g1.NUM_JOINTS:] * np.asarray(self.cfg.command_scale)
            a = a[:, :g1.NUM_JOINTS]
        self.last_action = a
        self.episode_length_buf += 1
        self._observe_state()
        x, reward, term = self._score(a, prev)
        terminated = np.any(np.stack(list(term.values())), axis=0)
        timeout = (self.episode_length_buf.numpy() >= self.max_episode_length) | self._ref_done()
        done = terminated | timeout
        self.ep_return += reward
        fell, off_path = term["fell"], term["off_path"]
        self.last_metrics = {"object_pos_error": x.object_pos_error,
                             "object_rot_error": x.object_rot_error,
                             "joint_error": x.joint_error, "anchor_pos_error": x.anchor_pos_error,
                             "fell": fell, "lost": term["object_position"] | term["object_rotation"],
                             "off_path": off_path, "grip_load": x.grip_load.max(axis=1),
                             "dropped": term["dropped"],
                             # The step's last poses before any reset replaces them.
                             "root_quat": self.state["root_pose"][:, 3:7].copy(),
                             "object_quat": self.state["object_pose"][:, 3:7].copy()}
        ids = np.nonzero(done)[0]
        log_info = {}
        if len(ids):
            failed = terminated[ids]
            self._update_samplers(ids, failed)
            several = len(self.builds) > 1
            for e, f in zip(ids, failed, strict=True):
                ended = {"length_s": float(self.episode_length_buf[e]) * CONTROL_DT,
                         "failed": bool(f), "mass": float(self.mass[e]),
                         "dropped": bool(self.dropped[e]), "fell": bool(fell[e]),
                         "off_path": bool(off_path[e])}
                if several:
                    ended["object"] = self.object_names[self.world_object[e]]
                self._ended.append(ended)
                if self.eval_mass is None:
                    self.curriculum.record(bool(f))
            self._reset(ids)
        # Once per step, after the resets, so no base advances its gait twice.
        self.update_base()
        if self._ended:
            recent = self._ended
            log_info = {
                "/carry/episode_length_s": float(np.mean([ep["length_s"] for ep in recent])),
                "/carry/failure_rate": float(np.mean([ep["failed"] for ep in recent])),
                "/carry/drop_rate": float(np.mean([ep["dropped"] for ep in recent])),
                "/carry/off_path_rate": float(np.mean([ep["off_path"] for ep in recent])),
                "/carry/mass_lo": float(self.curriculum.range[0]),
                "/carry/mass_hi": float(self.curriculum.range[1]),
            }
            if len(self.builds) > 1:
                for name in self.object_names:
                    mine = [ep["failed"] for ep in recent if ep["object"] == name]
                    if mine:
                        log_info[f"/carry/failure_rate/{name}"] = float(np.mean(mine))
        log_info["/carry/grip_load"] = float(np.mean(self.last_metrics["grip_load"]))
        log_info["/carry/anchor_pos_error"] = float(np.mean(x.anchor_pos_error))
        self.obs = self._observe()
        extras = {"time_outs": torch.as_tensor(timeout & ~terminated), "log": log_info}
        return (self.obs, torch.as_tensor(reward, dtype=torch.float32),
                torch.as_tensor(done), extras)

    def _score(self, action: np.ndarray, prev_action: np.ndarray
               ) -> tuple[carry_terms.CarryInputs, np.ndarray, dict[str, np.ndarray]]:
        """The step's term inputs, reward and termination terms, from the
        observed state and its reference frame."""
        x = carry_terms.carry_inputs(self.state, self.ref_now, action=action,
                                     prev_action=prev_action, joint_lo=self.q_lo,
                                     joint_hi=self.q_hi, grip_load=self.grip_load.copy(),
                                     dropped=self.dropped, object_point=self.object_point)
        reward = carry_terms.total_reward(carry_terms.reward_terms(x, self.cfg.reward))
        return x, reward, carry_terms.termination_terms(x, self.limits)

    def object_of_world(self) -> list[str]:
        """Each world's object name."""
        return [self.object_names[k] for k in self.world_object]

    def close(self) -> None:
        self.sim.close()


def env_config(**overrides) -> CarryEnvConfig:
    """A CarryEnvConfig with nested overrides (curriculum=..., reward=... as dicts)."""
    base = CarryEnvConfig()
    for key in ("curriculum", "reward"):
        if isinstance(overrides.get(key), dict):
            overrides[key] = dataclasses.replace(getattr(base, key), **overrides[key])
    return dataclasses.replace(base, **overrides)
