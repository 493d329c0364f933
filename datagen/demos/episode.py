"""One Stage-1 episode: plan it from a recipe and a seed, simulate it, record it.

Legs and waist run the pretrained locomotion policy (arm observation masked),
driven along the planned path by the command tracker; the arms run bimanual
IK towards grasp targets given by the task script; hands close and open as
weld constraints. Every control step (50 Hz) is recorded.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from datagen.demos.align import AlignConfig, Aligner, heading_error
from datagen.demos.errors import DemoError
from datagen.demos.path import (
    Reference,
    Segment,
    approach,
    describe,
    plan,
    random_segments,
    reanchor,
)
from datagen.demos.recipe import MIN_RACK_HEIGHT, Recipe
from datagen.sim import g1
from datagen.sim.command_tracking import CommandTracker
from datagen.sim.ik import BimanualIK, IKConfig, pose_matrix
from datagen.sim.locomotion import LocomotionPolicy, RobotState
from datagen.sim.policy_config import LocoPolicyConfig, builtin_policy
from datagen.sim.recorder import Contacts, EpisodeRecorder, site_pose
from datagen.sim.rig import CONTROL_DT, DECIMATION, RigConfig
from datagen.sim.rotations import (
    euler_xyz_to_quat,
    mat_to_quat,
    quat_mul,
    quat_rotate,
    quat_slerp,
    wrap_angle,
    yaw_of,
    yaw_quat,
)
from datagen.sim.scene import (
    MASSLESS_KG,
    RAIL_HEIGHT,
    Scene,
    StandSpec,
    build_scene,
    close_hands,
    open_hands,
    stand_for,
    weld_errors,
)

log = logging.getLogger(__name__)

# Phase ids are stored in datasets (observation.task_phase): new phases go last.
PHASES = ("settle", "approach", "reach", "close", "lift", "carry", "place", "release",
          "retreat", "end", "align", "approach_place", "align_place")
PHASE_ID = {p: i for i, p in enumerate(PHASES)}
# Approaches are planned again from the measured pose when they begin; the
# alignments after them run closed-loop for as long as they need.
APPROACH_PHASES = ("approach", "approach_place")
ALIGN_PHASES = ("align", "align_place")
# The lifted load must clear the rack's rails before the robot backs away.
LIFT_CLEARANCE = RAIL_HEIGHT + 0.02
_SHIFT_STEPS = 40  # control steps the hands take to put the load over the place rack
_READY_BACK, _READY_UP = 0.10, 0.05  # m: the ready hands behind and above the pre-grasp
_HELD_PHASES = ("lift", "carry", "approach_place", "align_place", "place")
# Palm poses of the default arm pose, in the heading frame (z from the floor):
# the "free hands" target before a grasp and after a release.
_FREE_PALM = {"left": np.array([0.153, 0.227, 0.68]), "right": np.array([0.153, -0.227, 0.68])}
_FREE_QUAT = {"left": np.array([0.92, 0.06, 0.38, -0.03]),
              "right": np.array([0.92, -0.06, 0.38, 0.03])}
SIDES = ("left", "right")
_LOOKAHEAD = 25  # control steps


@dataclass
class EpisodePlan:
    index: int
    seed: int
    mode: str
    object_params: dict
    nominal_mass: float
    carry_pos: np.ndarray  # object origin in the heading frame
    carry_quat: np.ndarray
    floor_friction: float
    start: tuple[float, float, float]
    segments: list[Segment]
    reference: Reference
    phase: np.ndarray  # (T,) phase id per control step
    stands: list[StandSpec] = field(default_factory=list)
    rest_poses: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    task: str = ""
    hands: np.ndarray | None = None  # the carry pose's grasp midpoint, heading frame

    @property
    def steps(self) -> int:
        return len(self.reference.t)


def episode_seed(recipe_seed: int, attempt: int) -> int:
    return int(np.random.SeedSequence([recipe_seed, attempt]).generate_state(1)[0])


def _smooth(s: np.ndarray | float) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def _heading_pose(x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x, y, 0.0]), yaw_quat(yaw)


def _compose(p1, q1, p2, q2) -> tuple[np.ndarray, np.ndarray]:
    return p1 + quat_rotate(q1, p2), quat_mul(q1, q2)


def carry_object_pose(build, hands: np.ndarray, rpy_deg) -> tuple[np.ndarray, np.ndarray]:
    """Object origin pose in the heading frame that puts the grasp midpoint at ``hands``."""
    q = euler_xyz_to_quat(np.radians(rpy_deg))
    mid = (build.grasp_frames["left"][0] + build.grasp_frames["right"][0]) / 2
    return hands - quat_rotate(q, mid), q


def _object_params(recipe: Recipe, rng: np.random.Generator) -> dict:
    """The object parameters of an episode: the recipe's, with its varied ones
    drawn (an episode's first draws from its generator)."""
    params = dict(recipe.object.params)
    for k, (lo, hi) in sorted(recipe.object.vary.items()):
        params[k] = round(float(rng.uniform(lo, hi)), 4)
    return params


def episode_object_params(recipe: Recipe, attempt: int) -> dict:
    """The object parameters ``plan_episode`` builds attempt ``attempt``'s object with."""
    return _object_params(recipe, np.random.default_rng(episode_seed(recipe.seed, attempt)))


def plan_episode(recipe: Recipe, attempt: int, build_for) -> tuple[EpisodePlan, object]:
    """Sample an episode; ``build_for(params)`` returns the object build to use."""
    seed = episode_seed(recipe.seed, attempt)
    rng = np.random.default_rng(seed)
    ospec = recipe.object
    params = _object_params(recipe, rng)
    build = build_for(params)
    mass = float(rng.uniform(*ospec.mass_range)) if ospec.mass_range else ospec.mass
    c = recipe.carry
    # The recipe's grasp-midpoint position, else the build's planned one.
    hands = np.array(c.hands if c.hands is not None else build.carry_hands, dtype=float)
    hands[2] += rng.uniform(*c.height_range)
    hands[0] += rng.uniform(*c.forward_range)
    carry_pos, carry_quat = carry_object_pose(build, hands, c.rpy_deg)
    friction = float(rng.uniform(*recipe.randomize.floor_friction))
    yaw0 = float(np.radians(rng.uniform(*recipe.randomize.start_yaw_deg)))
    scale = float(rng.uniform(*recipe.randomize.speed_scale))
    if recipe.path.mode == "segments":
        path = list(recipe.path.segments)
    else:
        path = random_segments(recipe.path.random, rng)
    path = [Segment(s.type, s.distance, min(1.0, s.speed * scale), s.angle,
                    min(1.0, s.rate * scale), s.seconds) for s in path]
    t = recipe.task
    segs: list[Segment] = []
    phase_of: list[str] = []
    one_step = Segment("stand", seconds=CONTROL_DT)  # an alignment's first step
    if t.mode == "pick-and-place":
        pre = [(Segment("stand", seconds=t.settle), "settle"),
               (Segment("walk", distance=t.approach_distance, speed=t.approach_speed), "approach"),
               (one_step, "align"),
               (Segment("stand", seconds=t.reach), "reach"),
               (Segment("stand", seconds=t.close), "close"),
               (Segment("stand", seconds=t.lift), "lift"),
               # Back away from the first stand and turn round, so the path
               # does not lead through the stand just emptied.
               (Segment("walk", distance=-0.3, speed=0.2), "carry"),
               (Segment("turn", angle=float(rng.choice([-1.0, 1.0])) * np.pi, rate=0.5), "carry")]
        post = [(Segment("walk", distance=t.approach_distance, speed=t.approach_speed),
                 "approach_place"),
                (one_step, "align_place"),
                (Segment("stand", seconds=t.place), "place"),
                (Segment("stand", seconds=t.release), "release"),
                (Segment("stand", seconds=0.6), "retreat"),
                (Segment("walk", distance=-t.retreat_distance, speed=0.2), "retreat"),
                (Segment("stand", seconds=t.end_stand), "end")]
    else:
        pre = [(Segment("stand", seconds=t.settle), "settle")]
        post = [(Segment("stand", seconds=t.end_stand), "end")]
    for s, ph in pre:
        segs.append(s)
        phase_of.append(ph)
    for s in path:
        segs.append(s)
        phase_of.append("carry")
    for s, ph in post:
        segs.append(s)
        phase_of.append(ph)
    # Start with a little run-up room: the reference starts at the origin.
    ref = plan(segs, start=(0.0, 0.0, yaw0), dt=CONTROL_DT)
    max_steps = int(round(recipe.max_seconds / CONTROL_DT))
    # Too long: drop carry segments from the end, keeping the closing phases.
    while len(ref.t) > max_steps and len(path) > 1:
        path = path[:-1]
        segs = [s for s, _ in pre] + path + [s for s, _ in post]
        phase_of = [p for _, p in pre] + ["carry"] * len(path) + [p for _, p in post]
        ref = plan(segs, start=(0.0, 0.0, yaw0), dt=CONTROL_DT)
    phase = np.array([PHASE_ID[phase_of[k]] for k in ref.segment], dtype=np.int16)
    stands: list[StandSpec] = []
    rests: list[tuple[np.ndarray, np.ndarray]] = []
    if t.mode == "pick-and-place":
        heights = []
        for rng_range in (t.pick_height, t.place_height):
            h = (hands[2] - t.lift_height if rng_range is None
                 else float(rng.uniform(*rng_range)))
            if hands[2] - h < LIFT_CLEARANCE:
                raise DemoError(
                    f"a rack grasp height of {h:.3f} m leaves {hands[2] - h:.3f} m to lift to the "
                    f"carry height {hands[2]:.3f} m; the load must rise {LIFT_CLEARANCE:.2f} m "
                    "to clear the rack's rails: lower task.pick_height/place_height or raise "
                    "carry.hands")
            if h < MIN_RACK_HEIGHT:
                raise DemoError(
                    f"a rack grasp height of {h:.3f} m is below {MIN_RACK_HEIGHT} m, the lowest "
                    "the G1 reaches without crouching (its locomotion policy has no height "
                    "command): set task.pick_height/place_height, or carry.hands higher")
            heights.append(h)
        lateral = float(rng.uniform(*t.place_lateral))
        dyaw = float(np.radians(rng.uniform(*t.place_yaw_deg)))
        # The place rack's pose: the planned arrival moved by the recipe's offsets.
        goal = int(np.nonzero(phase == PHASE_ID["approach_place"])[0][-1])
        g = ref.pose[goal]
        moved = np.array([g[0] - np.sin(g[2]) * lateral, g[1] + np.cos(g[2]) * lateral,
                          g[2] + dyaw])
        ref.pose[goal:] = reanchor(ref.pose[goal:], g, moved)
        for name, ph, h in (("stand_pick", "align", heights[0]),
                            ("stand_place", "align_place", heights[1])):
            k = int(np.nonzero(phase == PHASE_ID[ph])[0][0])
            hp, hq = _heading_pose(*ref.pose[k])
            rp, rq = _compose(hp, hq, carry_pos + np.array([0.0, 0.0, h - hands[2]]),
                              carry_quat)
            stands.append(stand_for(name, build, rp, rq))
            rests.append((rp, rq))
        task = (f"pick up the {build.name.replace('_', ' ')} from a stand, turn round, "
                f"{describe(path)}, set it down on a second stand")
    else:
        task = f"carry the {build.name.replace('_', ' ')}: {describe(path)}"
    ep = EpisodePlan(
        index=attempt, seed=seed, mode=t.mode, object_params=params, nominal_mass=mass,
        carry_pos=carry_pos, carry_quat=carry_quat, floor_friction=friction,
        start=(0.0, 0.0, yaw0), segments=path, reference=ref, phase=phase, stands=stands,
        rest_poses=rests, task=task, hands=hands,
    )
    return ep, build


@dataclass(frozen=True)
class EarlyStop:
    """Why an attempt was ended before its schedule was done: a check of the task
    script (``name value exceeds bound``, as a gate reads) in phase ``phase``."""

    name: str
    value: float
    bound: float
    phase: str
    t: float  # s into the episode

    def reason(self) -> str:
        return f"{self.name} {self.value:.4g} exceeds {self.bound:.4g}"


@dataclass
class EpisodeResult:
    plan: EpisodePlan
    frames: dict[str, np.ndarray]
    figures: dict[str, float]
    wall_s: float
    sim_s: float
    physics_steps: int
    physics_wall_s: float = 0.0  # of wall_s, in mj_step
    completed: bool = True  # the schedule ran to its end with a finite state
    early_stop: EarlyStop | None = None
    phase_times: list[dict] = field(default_factory=list)


def phase_times(phase: np.ndarray) -> list[dict]:
    """The runs of ``phase`` (one id per control step) as
    ``{"phase", "start_s", "end_s"}``, in order; an end is the next run's start."""
    phase = np.asarray(phase)
    if not len(phase):
        return []
    cuts = np.flatnonzero(np.diff(phase)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(phase)]])
    return [{"phase": PHASES[int(phase[a])], "start_s": round(float(a * CONTROL_DT), 4),
             "end_s": round(float(b * CONTROL_DT), 4)} for a, b in zip(starts, ends, strict=True)]


class Schedule:
    """The episode's reference, one row per control step (desired velocity, pose,
    phase id), edited while the episode runs: approaches are planned again from
    the measured pose, alignments grow a row at a time."""

    def __init__(self, velocity: np.ndarray, pose: np.ndarray, phase: np.ndarray) -> None:
        self.velocity = np.array(velocity, float)
        self.pose = np.array(pose, float)
        self.phase = np.array(phase, dtype=np.int16)

    @property
    def phase(self) -> np.ndarray:
        return self._phase

    @phase.setter
    def phase(self, value: np.ndarray) -> None:
        self._phase = value
        # Each row's phase run, found once per edit rather than searched for
        # at every step (the schedule is thousands of rows long).
        cuts = np.flatnonzero(np.diff(value)) + 1
        lengths = np.diff(np.concatenate(([0], cuts, [len(value)])))
        self._starts = np.repeat(np.concatenate(([0], cuts)), lengths).tolist()
        self._ends = np.repeat(np.concatenate((cuts, [len(value)])), lengths).tolist()

    def __len__(self) -> int:
        return len(self._phase)

    def run_end(self, k: int) -> int:
        """One past the last row of the phase run holding row ``k``."""
        return self._ends[k]

    def run_start(self, k: int) -> int:
        return self._starts[k]

    def progress(self, k: int) -> float:
        """The fraction of row ``k``'s phase run done by the end of the row."""
        a, b = self.run_start(k), self.run_end(k)
        return (k - a + 1) / max(b - a, 1)

    def splice(self, start: int, end: int, ref: Reference) -> None:
        """Replace rows [start, end) by ``ref``'s rows, in the phase of row ``start``."""
        ph = np.full(len(ref.t), self.phase[start], dtype=np.int16)
        self.velocity = np.concatenate([self.velocity[:start], ref.velocity, self.velocity[end:]])
        self.pose = np.concatenate([self.pose[:start], ref.pose, self.pose[end:]])
        self.phase = np.concatenate([self.phase[:start], ph, self.phase[end:]])

    def extend(self, k: int, n: int = 1) -> None:
        """Repeat row ``k`` ``n`` more times right after it."""
        idx = np.concatenate([np.arange(k + 1), np.full(n, k), np.arange(k + 1, len(self))])
        self.velocity, self.pose, self.phase = self.velocity[idx], self.pose[idx], self.phase[idx]

    def next_approach(self, k: int) -> int:
        """The first row after ``k`` of an approach phase, else the end."""
        ids = [PHASE_ID[p] for p in APPROACH_PHASES]
        later = np.flatnonzero(np.isin(self.phase[k + 1:], ids))
        return k + 1 + int(later[0]) if len(later) else len(self)


#: Where every episode's scene is compiled with its object (world m).
_COMPILE_POS = (0.0, 0.0, 1.0)


def _T(p, q) -> np.ndarray:
    return pose_matrix(p, q)


ARM_IDX = list(g1.ARM_JOINTS)


@dataclass
class PhaseState:
    """What the hand script carries from one control step to the next.

    Targets are palm-site poses per side (4x4, world); object poses are
    (position, quaternion wxyz), world."""

    hands_closed: bool
    # Palm poses in the object frame from the moment the hands closed; empty
    # until then, when the build's nominal grasp frames stand in.
    grasp_rel: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    last_targets: dict[str, np.ndarray] | None = None
    reach_from: dict[str, np.ndarray] | None = None  # the targets as the reach began
    grasp: dict[str, np.ndarray] | None = None  # the grasp sites as the reach began
    close_at: tuple[np.ndarray, np.ndarray] | None = None  # the object as the hands closed
    lift_from: tuple[np.ndarray, np.ndarray] | None = None  # the object as the lift began
    place_from: tuple[np.ndarray, np.ndarray] | None = None  # the carry pose as the place began
    free_from: dict[str, np.ndarray] | None = None  # the targets as the retreat began
    aligner: Aligner | None = None  # the alignment under way
    shift_k0: int | None = None  # the step the hands began to move the load over the rack
    shift_from: tuple[np.ndarray, np.ndarray] | None = None  # the object as they began
    preplace_error: float | None = None  # m, grasp midpoint from the pre-place pose
    align_s: list[float] = field(default_factory=list)  # s each alignment took
    grasp_offset: float | None = None  # m, worst palm from its grasp frame as they closed


@dataclass
class _EpisodeSim:
    """One episode's simulation: the scene, its data and its controllers."""

    ep: EpisodePlan
    build: object
    scene: Scene
    data: mujoco.MjData
    tracker: CommandTracker
    ik: BimanualIK
    contacts: Contacts
    stand_place: tuple[np.ndarray, np.ndarray] | None
    sched: Schedule
    k: int = 0  # the control step being taken


class EpisodeRunner:
    """Runs planned episodes; reusable across episodes of one recipe in one process."""

    def __init__(self, recipe: Recipe, *, policy: LocoPolicyConfig | None = None) -> None:
        self.recipe = recipe
        self.policy_cfg = policy or builtin_policy("ppo")
        self.rig_config = RigConfig(kp=self.policy_cfg.kp, kd=self.policy_cfg.kd)
        self.ik_config = IKConfig()
        # One ONNX session per process: creating it costs most of a second.
        self.loco = LocomotionPolicy(self.policy_cfg, num_envs=1, arm_mask=True)
        self.effort_limit = g1.actuator_constants().effort_limit.copy()
        # (object build and racks, the scene, its pristine weld data): see _scene_for.
        self._scene: tuple[tuple, Scene, np.ndarray] | None = None

    def run(self, ep: EpisodePlan, build) -> EpisodeResult:
        t_wall = time.perf_counter()
        sim = self._start(ep, build)
        rig, d = sim.scene.rig, sim.data
        sched = sim.sched
        align_cfg = AlignConfig()
        # Room for both alignments to run to their time-outs.
        spare = 2 * (int(align_cfg.timeout_s / CONTROL_DT) + _SHIFT_STEPS + 2)
        rec = EpisodeRecorder(len(sched) + spare)
        state = PhaseState(hands_closed=ep.mode == "start-grasped")
        physics_steps = 0
        physics_wall = 0.0
        ik_err_max = 0.0
        stop: EarlyStop | None = None
        completed = True
        k = 0
        while k < len(sched):
            if k >= rec.n:  # pragma: no cover - the spare rows bound every alignment
                raise DemoError(f"episode {ep.index} outgrew its {rec.n} recorded steps")
            sim.k = k
            ph = int(sched.phase[k])
            name = PHASES[ph]
            root = rig.root_pose(d)
            hp, hq = _heading_pose(root[0], root[1], float(yaw_of(root[3:7])))
            if name in APPROACH_PHASES and (k == 0 or sched.phase[k - 1] != ph):
                self._replan_approach(sim, k, root)
            command = None
            if name in ALIGN_PHASES:
                command, stop = self._align(sim, state, name, k, root, align_cfg)
            self._hands(sim, state, name)
            if stop is None and name == "close" and state.grasp_offset is not None:
                stop = self._grasp_check(sim, state)
            targets = self._targets(sim, state, name, sched.progress(k), hp, hq)
            state.last_targets = targets
            joint_targets, ik_err = self._control(sim, k, root, targets, command=command)
            if ik_err is not None:
                if name in _HELD_PHASES or ep.mode == "start-grasped":
                    ik_err_max = max(ik_err_max, ik_err)
                rec.ik_error[k] = ik_err
            else:
                rec.ik_error[k] = rec.ik_error[k - 1] if k else 0.0
            self._record(sim, rec, k, ph, state, targets, joint_targets, command=command)
            t_phys = time.perf_counter()
            physics_steps += self._step(sim, joint_targets)
            physics_wall += time.perf_counter() - t_phys
            rec.torque[k] = rig.joint_torques(d)
            if not np.isfinite(d.qpos).all():
                completed = False
                rec.truncate(k + 1)
                break
            if stop is None:
                stop = self._progress_checks(sim, state, name, k)
            if stop is not None:
                completed = False
                rec.truncate(k + 1)
                break
            k += 1
        else:
            rec.truncate(len(sched))
        frames = rec.finish(sim.scene, build, mass=ep.nominal_mass)
        figures = {"ik_error_max_carry": float(ik_err_max)}
        if state.preplace_error is not None:
            figures["preplace_error"] = float(state.preplace_error)
        for i, t in enumerate(state.align_s):
            figures[f"{ALIGN_PHASES[i]}_s"] = float(t)
        wall = time.perf_counter() - t_wall
        return EpisodeResult(ep, frames, figures, wall, len(frames["timestamp"]) * CONTROL_DT,
                             physics_steps, physics_wall, completed=completed, early_stop=stop,
                             phase_times=phase_times(frames["phase"]))

    # -- closed-loop approach and alignment -------------------------------------
    def _replan_approach(self, sim: _EpisodeSim, k: int, root: np.ndarray) -> None:
        """Plan the approach again, from the measured pose to its planned end."""
        sched = sim.sched
        end = sched.run_end(k)
        start = (float(root[0]), float(root[1]), float(yaw_of(root[3:7])))
        goal = tuple(float(x) for x in sched.pose[end - 1])
        ref = approach(start, goal, speed=self.recipe.task.approach_speed, dt=CONTROL_DT)
        sched.splice(k, end, ref)
        sim.tracker.reset()

    def _align(self, sim: _EpisodeSim, state: PhaseState, name: str, k: int, root: np.ndarray,
               cfg: AlignConfig) -> tuple[np.ndarray, EarlyStop | None]:
        """This step's velocity command in an alignment, growing the phase while
        it has not converged; an ``EarlyStop`` when it cannot."""
        sched, ep = sim.sched, sim.ep
        if state.aligner is None:
            state.aligner = Aligner(cfg, dt=CONTROL_DT)
            state.shift_k0 = None
        last = k == sched.run_end(k) - 1
        if state.shift_k0 is not None:  # the hands are putting the load over the rack
            if last:
                err = float(np.linalg.norm(self._grasp_mid(sim) - self._preplace_mid(sim)))
                state.preplace_error = err
                self._aligned(sim, state, k, root)
                bound = self.recipe.gates.max_preplace_error
                if err > bound:
                    return np.zeros(3), EarlyStop("preplace_error", err, bound, name,
                                                  k * CONTROL_DT)
            return np.zeros(3), None
        yaw = float(yaw_of(root[3:7]))
        if name == "align":
            # Where the hands will be, against the grasps on the rack.
            hands = _compose(*_heading_pose(root[0], root[1], yaw), ep.hands, np.array(
                [1.0, 0, 0, 0]))[0]
            err_w = self._object_grasp_mid(sim)[:2] - hands[:2]
        else:
            err_w = self._preplace_mid(sim)[:2] - self._grasp_mid(sim)[:2]
        yaw_err = float(wrap_angle(sched.pose[k][2] - yaw))
        gait = None if self.loco.standing[0] else float(self.loco.phase[0, 0])
        cmd, status = state.aligner.step(heading_error(err_w, yaw), yaw_err, gait_phase=gait)
        if status == "timeout":
            return cmd, EarlyStop("align_error", float(np.linalg.norm(err_w)), cfg.accept_tol,
                                  name, k * CONTROL_DT)
        if status != "done":
            if last:
                sched.extend(k)
            return cmd, None
        state.align_s.append(state.aligner.elapsed)
        if name == "align_place":
            state.shift_k0 = k + 1
            state.shift_from = self._object_pose(sim)
            sched.extend(k, _SHIFT_STEPS)
        else:
            self._aligned(sim, state, k, root)
        return cmd, None

    def _aligned(self, sim: _EpisodeSim, state: PhaseState, k: int, root: np.ndarray) -> None:
        """The rest of the script, up to the next approach, from where the robot stands."""
        sched = sim.sched
        end = sched.next_approach(k)
        measured = np.array([root[0], root[1], float(yaw_of(root[3:7]))])
        sched.pose[k + 1:end] = reanchor(sched.pose[k + 1:end], sched.pose[k].copy(), measured)
        sim.tracker.reset()
        state.aligner = None

    def _object_grasp_mid(self, sim: _EpisodeSim) -> np.ndarray:
        ids = sim.scene.grasp_site_ids
        return (sim.data.site_xpos[ids[0]] + sim.data.site_xpos[ids[1]]) / 2

    def _grasp_mid(self, sim: _EpisodeSim) -> np.ndarray:
        """The held object's grasp midpoint (world): the grasp sites ride on it."""
        return self._object_grasp_mid(sim)

    def _preplace_mid(self, sim: _EpisodeSim) -> np.ndarray:
        """The grasp midpoint with the object at its pre-place pose."""
        p, q = self._preplace_pose(sim)
        b = sim.build
        mid = (b.grasp_frames["left"][0] + b.grasp_frames["right"][0]) / 2
        return p + quat_rotate(q, mid)

    @staticmethod
    def _preplace_pose(sim: _EpisodeSim) -> tuple[np.ndarray, np.ndarray]:
        """The place rack's rest pose raised to the carry height."""
        rp, rq = sim.stand_place
        return np.array([rp[0], rp[1], sim.ep.carry_pos[2]]), rq

    def _grasp_check(self, sim: _EpisodeSim, state: PhaseState) -> EarlyStop | None:
        bound = self.recipe.gates.max_grasp_offset
        off = state.grasp_offset
        state.grasp_offset = None
        if off > bound:
            return EarlyStop("grasp_offset", off, bound, "close", sim.data.time)
        return None

    def _progress_checks(self, sim: _EpisodeSim, state: PhaseState, name: str,
                         k: int) -> EarlyStop | None:
        """Checks at the end of a phase, and a fall at any step."""
        g, d = self.recipe.gates, sim.data
        z = float(d.qpos[sim.scene.rig.root_qpos_adr + 2])
        if z < g.min_pelvis_height:
            return EarlyStop("pelvis_drop", g.min_pelvis_height - z, 0.0, name, k * CONTROL_DT)
        if name == "lift" and k == sim.sched.run_end(k) - 1 and state.lift_from is not None:
            planned = float(sim.ep.carry_pos[2] - state.lift_from[0][2])
            rose = float(self._object_pose(sim)[0][2] - state.lift_from[0][2])
            short = 1.0 - rose / planned if planned > 1e-6 else 0.0
            if short > 1.0 - g.min_lift_fraction:
                return EarlyStop("lift_shortfall", short, 1.0 - g.min_lift_fraction, name,
                                 k * CONTROL_DT)
            weld = weld_errors(sim.scene, d)[0]
            if weld > g.max_weld_error:
                return EarlyStop("lift_weld_error", weld, g.max_weld_error, name,
                                 k * CONTROL_DT)
        return None

    # -- the episode's start ----------------------------------------------------
    def _start(self, ep: EpisodePlan, build) -> _EpisodeSim:
        """The scene at the episode's first step, with fresh controllers."""
        if ep.mode == "pick-and-place":
            obj_pos, obj_quat = ep.rest_poses[0]
        else:
            hp, hq = _heading_pose(*ep.reference.pose[0])
            obj_pos, obj_quat = _compose(hp, hq, ep.carry_pos, ep.carry_quat)
        scene = self._scene_for(ep, build)
        rig = scene.rig
        m = rig.model
        d = mujoco.MjData(m)
        x0, y0, yaw0 = ep.start
        rig.reset(d, pos=(x0, y0, g1.DEFAULT_ROOT_HEIGHT), yaw=yaw0)
        oq = scene.object_qpos_adr
        d.qpos[oq:oq + 3] = obj_pos
        d.qpos[oq + 3:oq + 7] = obj_quat
        mujoco.mj_forward(m, d)
        self.loco.reset()
        sim = _EpisodeSim(
            ep=ep, build=build, scene=scene, data=d,
            tracker=CommandTracker(1, dt=CONTROL_DT),
            ik=BimanualIK(rig, self.ik_config, dt=CONTROL_DT),
            contacts=Contacts(scene),
            stand_place=ep.rest_poses[1] if len(ep.rest_poses) > 1 else None,
            sched=Schedule(ep.reference.velocity, ep.reference.pose, ep.phase),
        )
        if ep.mode == "start-grasped":
            self._grasp_at_start(sim, obj_pos, obj_quat)
        sim.ik.set_posture(d.qpos.copy())
        return sim

    def _scene_for(self, ep: EpisodePlan, build) -> Scene:
        """The episode's scene. Compiling one costs about 0.1 s, so the last
        episode's is used again when it has the same object build and racks:
        its floor friction is set anew and its hand welds' data restored.

        The object is compiled at one pose for every episode (its start pose
        is the episode's qpos): the compiler derives constants from the model
        pose (the constraint solver's inverse weights among them), so a scene
        compiled at each episode's own pose would step an episode differently
        in a fresh worker than after another episode, and a dataset would
        depend on which worker ran what."""
        key = (build.build_hash, json.dumps([st.to_dict() for st in ep.stands]))
        if self._scene is not None and self._scene[0] == key:
            _, scene, eq_data = self._scene
            scene.rig.model.eq_data[:] = eq_data
            scene.rig.set_floor_friction(ep.floor_friction)
            return scene
        scene = build_scene(build, config=self.rig_config, object_pos=_COMPILE_POS,
                            object_quat=(1.0, 0.0, 0.0, 0.0), stands=ep.stands,
                            floor_friction=ep.floor_friction, mass=MASSLESS_KG)
        self._scene = (key, scene, scene.rig.model.eq_data.copy())
        return scene

    def _grasp_at_start(self, sim: _EpisodeSim, obj_pos: np.ndarray,
                        obj_quat: np.ndarray) -> None:
        """Put the arms on the carry pose before the first step, then close."""
        scene, d, ik, build = sim.scene, sim.data, sim.ik, sim.build
        rig = scene.rig
        m = rig.model
        targets = self._object_palm_targets(build, obj_pos, obj_quat, None)
        for _ in range(60):
            ik.solve(d.qpos, targets)
        q = d.qpos.copy()
        q[rig.qpos_adr[ARM_IDX]] = ik.arm_q
        d.qpos[:] = q
        d.ctrl[rig.ctrl_idx[ARM_IDX]] = ik.arm_q
        mujoco.mj_forward(m, d)
        # The object goes where the hands really are (each palm on its
        # grasp frame, averaged), and the carry targets stay the nominal
        # grasp frames: a carry pose the arms cannot reach stays an IK error.
        ests = []
        for i, s in enumerate(SIDES):
            pp, pq = site_pose(d, rig.palm_site_ids[i])
            gp, gq = build.grasp_frames[s]
            gq_inv = gq * np.array([1, -1, -1, -1])
            oq_est = quat_mul(pq, gq_inv)
            ests.append((pp - quat_rotate(oq_est, gp), oq_est))
        oq = scene.object_qpos_adr
        d.qpos[oq:oq + 3] = (ests[0][0] + ests[1][0]) / 2
        d.qpos[oq + 3:oq + 7] = quat_slerp(ests[0][1], ests[1][1], 0.5)
        mujoco.mj_forward(m, d)
        close_hands(scene, d)

    # -- the hand script --------------------------------------------------------
    def _hands(self, sim: _EpisodeSim, state: PhaseState, name: str) -> None:
        """Close the hands (grasp welds on) in the close phase, open them in the release."""
        if name == "close" and not state.hands_closed:
            close_hands(sim.scene, sim.data)
            state.grasp_rel = self._palm_in_object(sim.scene, sim.data)
            state.grasp_offset = max(
                float(np.linalg.norm(state.grasp_rel[s][0] - sim.build.grasp_frames[s][0]))
                for s in SIDES)
            state.hands_closed = True
        if name == "release" and state.hands_closed:
            open_hands(sim.scene, sim.data)
            state.hands_closed = False

    def _targets(self, sim: _EpisodeSim, state: PhaseState, name: str, tau: float,
                 hp: np.ndarray, hq: np.ndarray) -> dict[str, np.ndarray]:
        """The palm targets of phase ``name`` at progress ``tau`` through it."""
        mode = sim.ep.mode
        if name == "settle" and mode == "pick-and-place":
            return self._free_targets(hp, hq)
        if name in ("approach", "align"):
            # Walking up, the hands rise from the free pose to a ready pose
            # behind and above the grasps, clear of the rack's rails.
            w = _smooth(2 * tau) if name == "approach" else 1.0
            return _blend(self._free_targets(hp, hq), self._ready_targets(sim, hp, hq), w)
        if name == "reach":
            return self._reach_targets(sim, state, tau, hp, hq)
        if name == "close":
            # Hold the chain as it closed: the targets become the palms'
            # poses on the object, so the two arms do not fight the weld.
            if state.close_at is None:
                state.close_at = self._object_pose(sim)
            return self._object_palm_targets(sim.build, *state.close_at, state.grasp_rel)
        if name in _HELD_PHASES or (name in ("settle", "end") and mode == "start-grasped"):
            return self._carry_targets(sim, state, name, tau, hp, hq)
        if name == "release":
            return state.last_targets
        return self._retreat_targets(state, name, tau, hp, hq)

    def _reach_targets(self, sim: _EpisodeSim, state: PhaseState, tau: float,
                       hp: np.ndarray, hq: np.ndarray) -> dict[str, np.ndarray]:
        """From the free hands to a pre-grasp pose behind the grasp, then onto it."""
        if state.reach_from is None:
            state.reach_from = state.last_targets or self._free_targets(hp, hq)
        if state.grasp is None:
            # Frozen at the start of the reach: the hands go where the
            # object was, and a knocked object shows up as IK error.
            state.grasp = {s: _T(*site_pose(sim.data, sim.scene.grasp_site_ids[i]))
                           for i, s in enumerate(SIDES)}
        grasp = state.grasp
        back = quat_rotate(hq, np.array([-self.recipe.task.pregrasp_offset, 0, 0]))
        pre = {s: grasp[s].copy() for s in SIDES}
        for s in SIDES:
            pre[s][:3, 3] += back
        if tau < 0.6:
            return _blend(state.reach_from, pre, _smooth(tau / 0.6))
        return _blend(pre, grasp, _smooth((tau - 0.6) / 0.4))

    def _ready_targets(self, sim: _EpisodeSim, hp: np.ndarray,
                       hq: np.ndarray) -> dict[str, np.ndarray]:
        """The palms on the grasps of the object as it rests on the pick rack,
        seen from where the robot stands now, pulled back and raised."""
        ep = sim.ep
        rest = np.array([ep.carry_pos[0], ep.carry_pos[1], ep.rest_poses[0][0][2]])
        targets = self._object_palm_targets(sim.build, *_compose(hp, hq, rest, ep.carry_quat),
                                            None)
        shift = quat_rotate(hq, np.array([-(self.recipe.task.pregrasp_offset + _READY_BACK),
                                          0.0, _READY_UP]))
        for s_ in SIDES:
            targets[s_][:3, 3] += shift
        return targets

    def _carry_targets(self, sim: _EpisodeSim, state: PhaseState, name: str, tau: float,
                       hp: np.ndarray, hq: np.ndarray) -> dict[str, np.ndarray]:
        """The held object on the carry pose; lifted to it, or set down from it."""
        ep = sim.ep
        cp, cq = _compose(hp, hq, ep.carry_pos, ep.carry_quat)
        if name == "lift":
            if state.lift_from is None:
                state.lift_from = self._object_pose(sim)
            p0, q0 = state.lift_from
            s_ = _smooth(tau)
            op, oqq = p0 + s_ * (cp - p0), quat_slerp(q0, cq, s_)
        elif name == "align_place" and state.shift_k0 is not None:
            # The hands carry the load the last centimetres over the rack.
            p0, q0 = state.shift_from
            p1, q1 = self._preplace_pose(sim)
            s_ = _smooth((sim.k - state.shift_k0 + 1) / _SHIFT_STEPS)
            op, oqq = p0 + s_ * (p1 - p0), quat_slerp(q0, q1, s_)
        elif name == "place":
            if state.place_from is None:
                state.place_from = self._preplace_pose(sim)
            p0, q0 = state.place_from
            p1, q1 = sim.stand_place
            s_ = _smooth(tau / 0.7)
            op, oqq = p0 + s_ * (p1 - p0), quat_slerp(q0, q1, s_)
        else:
            op, oqq = cp, cq
        return self._object_palm_targets(sim.build, op, oqq, state.grasp_rel)

    def _retreat_targets(self, state: PhaseState, name: str, tau: float,
                         hp: np.ndarray, hq: np.ndarray) -> dict[str, np.ndarray]:
        """After a release: pull the hands back off the object, then to the free pose."""
        if state.free_from is None:
            state.free_from = state.last_targets
        free_from = state.free_from
        back = quat_rotate(hq, np.array([-self.recipe.task.pregrasp_offset, 0, 0]))
        pulled = {s: free_from[s].copy() for s in SIDES}
        for s in SIDES:
            pulled[s][:3, 3] += back
        if name == "retreat" and tau < 0.3:
            return _blend(free_from, pulled, _smooth(tau / 0.3))
        w = _smooth((tau - 0.3) / 0.7) if name == "retreat" else 1.0
        return _blend(pulled, self._free_targets(hp, hq), w)

    @staticmethod
    def _object_pose(sim: _EpisodeSim) -> tuple[np.ndarray, np.ndarray]:
        ob = sim.scene.object_body
        return sim.data.xpos[ob].copy(), sim.data.xquat[ob].copy()

    # -- controllers, recording, physics ----------------------------------------
    def _control(self, sim: _EpisodeSim, k: int, root: np.ndarray,
                 targets: dict[str, np.ndarray], *, command: np.ndarray | None = None
                 ) -> tuple[np.ndarray, float | None]:
        """Joint targets for step ``k`` (legs and waist from the policy, arms from
        IK) and the palm IK error when IK ran this step. ``command`` replaces
        the tracked reference's velocity command (an alignment's steps)."""
        rig, d, ref, loco = sim.scene.rig, sim.data, sim.sched, self.loco
        state = RobotState(
            joint_pos=rig.joint_pos(d)[None], joint_vel=rig.joint_vel(d)[None],
            root_quat=root[None, 3:7], root_ang_vel=rig.root_ang_vel_body(d)[None],
            root_lin_vel=rig.root_lin_vel_world(d)[None],
        )
        # The policy answers a command change about a quarter second late;
        # feeding the reference velocity that far ahead stops it on the mark.
        if command is None:
            ahead = ref.velocity[min(k + _LOOKAHEAD, len(ref) - 1)]
            command = sim.tracker.command(ahead[None], state.root_quat, state.root_lin_vel,
                                          root_pos=root[None, :3], ref_pose=ref.pose[k][None])
        loco.set_command(command)
        joint_targets = loco.act(state)[0]
        ik_err = None
        if k % self.recipe.ik_every == 0:
            arm_q = sim.ik.solve(d.qpos, targets)
            ik_err, _ = sim.ik.errors(targets)
        else:
            arm_q = sim.ik.arm_q
        joint_targets[ARM_IDX] = arm_q
        return joint_targets, ik_err

    def _record(self, sim: _EpisodeSim, rec: EpisodeRecorder, k: int, ph: int,
                state: PhaseState, targets: dict[str, np.ndarray],
                joint_targets: np.ndarray, *, command: np.ndarray | None = None) -> None:
        """Record the observation at step ``k`` with the action taken."""
        scene, d, ref = sim.scene, sim.data, sim.sched
        m = scene.rig.model
        # mj_step leaves body poses from before its last integration; bring
        # them (and the CoM quantities) up to the recorded qpos/qvel.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        rec.observe(k, scene, d, sim.contacts)
        rec.action[k] = joint_targets
        rec.command[k] = ref.velocity[k] if command is None else command
        rec.policy_command[k] = self.loco.command[0]
        rec.hands_closed[k] = state.hands_closed
        rec.phase[k] = ph
        rec.ref_pose[k] = ref.pose[k]
        for i, s in enumerate(SIDES):
            rec.targets[k, 7 * i:7 * i + 3] = targets[s][:3, 3]
            rec.targets[k, 7 * i + 3:7 * i + 7] = mat_to_quat(targets[s][:3, :3])

    @staticmethod
    def _step(sim: _EpisodeSim, joint_targets: np.ndarray) -> int:
        """One control step of physics, gravity compensated on the arms; the
        number of physics steps taken."""
        rig, d = sim.scene.rig, sim.data
        m = rig.model
        arm = rig.arm_dofs
        rig.set_targets(d, joint_targets)
        # Nothing but this feed-forward writes the applied forces.
        d.qfrc_applied[:] = 0.0
        for _ in range(DECIMATION):
            d.qfrc_applied[arm] = d.qfrc_bias[arm]
            mujoco.mj_step(m, d)
        return DECIMATION

    # -- targets ----------------------------------------------------------------
    @staticmethod
    def _free_targets(hp, hq) -> dict[str, np.ndarray]:
        return {s: _T(*_compose(hp, hq, _FREE_PALM[s], _FREE_QUAT[s] / np.linalg.norm(
            _FREE_QUAT[s]))) for s in SIDES}

    @staticmethod
    def _object_palm_targets(build, op, oq, grasp_rel) -> dict[str, np.ndarray]:
        out = {}
        for s in SIDES:
            gp, gq = grasp_rel[s] if grasp_rel else build.grasp_frames[s]
            out[s] = _T(*_compose(op, oq, gp, gq))
        return out

    @staticmethod
    def _palm_in_object(scene: Scene, d: mujoco.MjData) -> dict[str, tuple]:
        po, qo = d.xpos[scene.object_body].copy(), d.xquat[scene.object_body].copy()
        qinv = qo * np.array([1, -1, -1, -1])
        out = {}
        for i, s in enumerate(SIDES):
            pp, pq = site_pose(d, scene.rig.palm_site_ids[i])
            out[s] = (quat_rotate(qinv, pp - po), quat_mul(qinv, pq))
        return out


def _blend(a: dict, b: dict, w: float) -> dict[str, np.ndarray]:
    out = {}
    for s in SIDES:
        T = np.eye(4)
        T[:3, 3] = a[s][:3, 3] + w * (b[s][:3, 3] - a[s][:3, 3])
        qa, qb = mat_to_quat(a[s][:3, :3]), mat_to_quat(b[s][:3, :3])
        T[:3, :3] = pose_matrix(np.zeros(3), quat_slerp(qa, qb, w))[:3, :3]
        out[s] = T
    return out
