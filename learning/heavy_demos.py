"""Heavy-payload demonstrations: a carrying policy carries the object at its real
mass along a Stage-1 reference, and what the simulation did is recorded.

Stage 1 plans the episode and makes its massless reference
(``datagen.demos.episode``); a Stage-3 checkpoint (``CarryingPolicy``) then
carries the object at the episode's mass in Stage 3's env (``CarryEnv``: one
world, no randomization, the checkpoint's recorded action scales and limits),
from the reference's first frame. The frames hold Stage 1's columns, with the
joint targets actually applied (base + residual) as the action, plus each
hand's wrench on the object and the reference followed
(``datagen.dataset.writer.HEAVY_FEATURES``). ``haul generate --policy`` and
``haul carry`` both run their episodes through here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import pickle
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from datagen.dataset.validate import GRASP_ANGLE_TOL_HEAVY, GRASP_POS_TOL, grasp_drifts
from datagen.dataset.writer import FEATURES
from datagen.demos.episode import EpisodeResult, EpisodeRunner
from datagen.demos.gates import GateResult, joint_divergence
from datagen.demos.recipe import Recipe
from datagen.sim import g1
from datagen.sim.recorder import Contacts, EpisodeRecorder
from datagen.sim.rig import CONTROL_DT, DECIMATION
from datagen.sim.rotations import quat_mul, quat_rotate, yaw_of, yaw_quat
from learning.errors import LearningError
from learning.motion import COLUMNS, OPTIONAL_COLUMNS, Motion

log = logging.getLogger(__name__)
GRAVITY = np.array([0.0, 0.0, -9.81])
# A mass more than this share beyond the heaviest the checkpoint trained at is
# refused: residual_loco_5000 (trained to 5 kg) still carries 6 kg in a quarter
# of its trials and loses 7 kg within 0.3 s (learning/README.md).
MASS_MARGIN = 0.5
# Newton–Euler gate: the object's momentum change over each control step must
# match the recorded wrist wrenches and gravity within these bounds. The
# wrenches are exact step averages, so what remains is the finite-difference
# error of the rotating lever arms and any force the wrist wrench does not
# carry (the object touching the robot or the floor).
MAX_FORCE_RESIDUAL = 2.0  # N
MAX_TORQUE_RESIDUAL = 0.5  # N·m
# Stage 1's weld gates bound how far a 0.01 g object settles between the two
# hands' poses. Carried at its mass the object loads the compliant welds
# (50 ms time constant) and the grip is judged by its strength instead: a hand
# whose wrench exceeds it lets go, and the episode ends as a drop. Measured:
# p95 weld angle 0.33 rad at 2.0 kg, 0.40 rad at 4.8 kg on completed carries;
# the object's drift in the palms is gated with `haul dataset validate`'s heavy
# bounds instead (max_grasp_slip, max_grasp_turn).
# And Stage 1's joint-divergence gate is calibrated on the robot's own load: a
# joint sits load/kp from its PD target (the waist pitch 0.4-0.5 rad holding the
# arms), and an object of a few kilograms held 0.35 m ahead adds 15-20 N·m, 0.5-0.7
# rad more at the waist's kp of 28.5 N·m/rad. Heavy episodes are gated on the
# divergence the grip's load does not explain (``CarryRun.load_offset`` taken out),
# with the recipe's bound; the motors' envelope stays gated by max_torque_saturation.
WAIVED_GATES = ("p95_weld_error", "p95_weld_angle", "max_joint_divergence")


@dataclass(frozen=True)
class CarryEnd(GateResult):
    """The carry's own gate: the seconds carried (value) of the reference's
    (bound), and how the carry ended (its rejection reason)."""

    end: str = "completed"

    def reason(self) -> str:
        return f"{self.end} after {self.value:.1f} s of a {self.bound:.1f}-s reference"


class HeavyDemoError(LearningError):
    """A checkpoint, object or mass cannot make heavy-payload demonstrations."""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class CarryingPolicy:
    """A Stage-3 carrying checkpoint and what it was trained for: the object
    build (by hash) and the mass range of its curriculum."""

    checkpoint: str  # resolved path of the model_<N>.pt
    sha256: str
    kind: str
    iterations: int
    base: str
    object_build: str  # the trained object's build hash (the first, for several)
    mass_range: tuple[float, float]  # kg, the curriculum's range
    object_builds: tuple[str, ...] = ()  # every trained object's build hash
    object_names: tuple[str, ...] = ()  # their names, in the same order
    object_conditioned: bool = False  # the actor observes the object descriptor

    def record(self) -> dict:
        """What a dataset records of the policy that carried its episodes."""
        path = Path(self.checkpoint)
        # Relative to the working folder when inside it: datasets travel.
        shown = path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
        return {"checkpoint": str(shown), "sha256": self.sha256, "kind": self.kind,
                "iterations": self.iterations, "base": self.base,
                "object_build": self.object_build,
                "trained_mass_kg": list(self.mass_range)}

    def check_object(self, build) -> None:
        """Accept a trained object build; an object-conditioned policy also
        carries others zero-shot (warned), a single-object one refuses them."""
        trained = self.object_builds or (self.object_build,)
        if build.build_hash in trained:
            return
        names = ", ".join(self.object_names) or "its training object"
        if self.object_conditioned:
            log.warning("%s build %s is none of the objects %s was trained on (%s): it is "
                        "carried zero-shot, from its object descriptor", build.name,
                        build.build_hash[:16], self.checkpoint, names)
            return
        raise HeavyDemoError(
            f"{self.checkpoint} was trained to carry {names} (build "
            f"{', '.join(h[:16] for h in trained)}), not {build.name} build "
            f"{build.build_hash[:16]}, and it does not observe the object (no object "
            "descriptor), so carry a trained build, use an object-conditioned policy "
            f"(haul train residual --object-obs), or train one on {build.name}")

    def check_mass(self, mass: float) -> None:
        """Refuse a mass far beyond the trained range; warn outside it."""
        lo, hi = self.mass_range
        if not (math.isfinite(mass) and mass > 0):
            raise HeavyDemoError(f"mass must be a positive number of kg, got {mass}")
        if mass > hi * (1 + MASS_MARGIN):
            raise HeavyDemoError(f"{mass:g} kg is beyond what {self.checkpoint} was trained "
                                 f"for ({lo:g}-{hi:g} kg; at most {hi * (1 + MASS_MARGIN):g} kg "
                                 "is attempted)")
        if not lo <= mass <= hi:
            log.warning("%g kg is outside the %g-%g kg range %s was trained on", mass, lo, hi,
                        self.checkpoint)

    def runner(self, recipe: Recipe) -> HeavyRunner:
        return HeavyRunner(recipe, self)


def load_carrying_policy(checkpoint: str | Path) -> CarryingPolicy:
    """The carrying policy in ``checkpoint`` (a Stage-3 run's model_<N>.pt);
    anything else is refused in one sentence."""
    from learning.run_record import CARRY_KINDS, RunRecord, RunRecordError

    path = Path(checkpoint)
    hint = "give a carrying policy's model_<N>.pt, e.g. " \
           "learning/checkpoints/residual_loco_5000/model_5000.pt"
    if not path.is_file():
        raise HeavyDemoError(f"{path} is not a file; {hint}")
    if path.suffix == ".onnx":
        raise HeavyDemoError(f"{path} is an ONNX export (a Stage-2 tracker), not a carrying "
                             f"policy; {hint}")
    try:
        rec = RunRecord.of_checkpoint(path)
    except (RunRecordError, OSError, RuntimeError, ValueError, KeyError, EOFError,
            pickle.UnpicklingError) as exc:
        first = (str(exc).splitlines() or [""])[0][:120]
        raise HeavyDemoError(f"{path} is not a haul training checkpoint ({first}); "
                             f"{hint}") from None
    if rec.kind not in CARRY_KINDS:
        raise HeavyDemoError(f"{path} is a {rec.kind!r} run's checkpoint, not a carrying policy "
                             f"(a {', '.join(CARRY_KINDS)} run); {hint}")
    if not rec.object_build:
        raise HeavyDemoError(f"{path}'s run record names no object build, so the object it "
                             "was trained to carry is unknown")
    cur = rec.env_config.get("curriculum") or {}
    mass_range = (float(cur.get("min_mass", 0.05)), float(cur.get("target_mass", 5.0)))
    objects = rec.extra.get("objects") or [{"name": "", "object_build": rec.object_build}]
    return CarryingPolicy(checkpoint=str(path.resolve()), sha256=file_sha256(path),
                          kind=rec.kind, iterations=int(rec.iterations),
                          base=str(rec.env_config.get("base", "loco")),
                          object_build=Path(rec.object_build).name, mass_range=mass_range,
                          object_builds=tuple(Path(o["object_build"]).name for o in objects),
                          object_names=tuple(o["name"] for o in objects if o["name"]),
                          object_conditioned=bool(rec.env_config.get("object_obs", False)))


def motion_from_frames(frames: dict[str, np.ndarray], *, name: str, pad: int = 0) -> Motion:
    """A Stage-1 episode's frames as a reference motion (as ``load_motions``
    reads a dataset's), its last frame repeated ``pad`` more times."""
    key = {feature: k for feature, (k, _, _) in FEATURES.items()}
    columns = {**COLUMNS, **{n: col for n, (col, _) in OPTIONAL_COLUMNS.items()}}
    arrays = {}
    for n, feature in columns.items():
        a = np.asarray(frames[key[feature]], dtype=np.float64)
        a = a.reshape(len(a), -1) if n != "hands_closed" else a.reshape(-1)
        arrays[n] = np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) if pad else a
    return Motion(0, None, name, arrays)


def robot_relative_targets(targets: np.ndarray, ref_root: np.ndarray,
                           root: np.ndarray) -> np.ndarray:
    """Palm targets (T, 14) of a reference, moved from the reference's heading
    frame into the robot's: where the arms should hold the palms relative to
    the body, however far the robot is from the reference's path."""
    dyaw = yaw_of(root[:, 3:7]) - yaw_of(ref_root[:, 3:7])
    q = yaw_quat(dyaw)
    out = targets.copy()
    for h in range(2):
        p = targets[:, 7 * h:7 * h + 3] - np.c_[ref_root[:, :2], np.zeros(len(root))]
        out[:, 7 * h:7 * h + 3] = quat_rotate(q, p) + np.c_[root[:, :2], np.zeros(len(root))]
        out[:, 7 * h + 3:7 * h + 7] = quat_mul(q, targets[:, 7 * h + 3:7 * h + 7])
    return out


def wrench_residual(frames: dict[str, np.ndarray], build, *, mass: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Newton–Euler residuals (T-1, 3) of force (N) and torque about the CoM
    (N·m) per control step: the object's momentum change, from its recorded
    CoM velocity and angular velocity, against gravity and the recorded wrist
    wrenches (each the mean over the step that follows its frame, torque about
    that hand's grasp point). NaN where a hand opened or closed in the step."""
    pose, vel = frames["object_pose"], frames["object_vel"]
    q = pose[:, 3:7]
    com = pose[:, :3] + quat_rotate(q, np.broadcast_to(build.com, (len(q), 3)))
    v_com = vel[:, :3] + np.cross(vel[:, 3:], com - pose[:, :3])
    inertia = build.inertia * (mass / build.mass)  # object frame, about the CoM
    R = np.stack([_quat_mat(x) for x in q])
    momentum = np.einsum("tij,jk,tlk,tl->ti", R, inertia, R, vel[:, 3:])
    w = frames["wrist_wrench"].reshape(len(q), 2, 6)
    grips = np.stack([pose[:, :3] + quat_rotate(q, np.broadcast_to(build.grasp_frames[s][0],
                                                                   (len(q), 3)))
                      for s in ("left", "right")], axis=1)
    # Lever arms at the middle of each step, as the step's mean wrench acts over it.
    mid_grip = 0.5 * (grips[1:] + grips[:-1])
    mid_com = 0.5 * (com[1:] + com[:-1])
    f = w[:-1, :, :3]
    torque = (w[:-1, :, 3:] + np.cross(mid_grip - mid_com[:, None], f)).sum(axis=1)
    force_res = mass * np.diff(v_com, axis=0) / CONTROL_DT - mass * GRAVITY - f.sum(axis=1)
    torque_res = np.diff(momentum, axis=0) / CONTROL_DT - torque
    held = np.asarray(frames["hands_closed"], bool).reshape(-1)
    steady = held[1:] == held[:-1]
    force_res[~steady] = np.nan
    torque_res[~steady] = np.nan
    return force_res, torque_res


def _quat_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=float))
    return m.reshape(3, 3)


@dataclass
class CarryRun:
    """One carry of the object at ``mass`` along a reference."""

    frames: dict[str, np.ndarray]
    end: str  # learning.evaluate.END_CAUSES
    carried_s: float
    mass: float
    wall_s: float
    physics_steps: int
    reference_t: np.ndarray  # the reference's timestamps
    # (T, joints) rad: each step's PD offset the grip's load explains: a joint
    # holding an extra torque τ sits τ/kp further from its target under the soft
    # PD gains, and τ is the hands' wrenches on the object through the palms'
    # Jacobians. They span the chain from the pelvis to the palms (waist and
    # arms): the load the legs carry through the feet stays in, so the gated
    # divergence errs towards rejecting an episode, never towards accepting one.
    load_offset: np.ndarray


def carry_along(policy: CarryingPolicy, reference: dict[str, np.ndarray], build, *,
                mass: float) -> CarryRun:
    """Carry ``build`` at ``mass`` kg with ``policy`` along a Stage-1 episode's
    frames ``reference``, from its first frame, recording every control step
    until the reference ends or the carry fails (drop, fall, object lost)."""
    from learning.carry_env import CarryEnv
    from learning.evaluate import CheckpointPolicy, end_cause, trial_config
    from learning.run_record import RunRecord

    t_wall = time.perf_counter()
    policy.check_object(build)
    policy.check_mass(mass)
    meta = RunRecord.of_checkpoint(Path(policy.checkpoint))
    T = len(reference["timestamp"])
    # Two frames of padding: the env times out at its reference's last frame,
    # and the world must still be this episode's after the last recorded step.
    motion = motion_from_frames(reference, name=build.name, pad=2)
    cfg = dataclasses.replace(trial_config(meta, mass=mass, max_s=(T + 2) * CONTROL_DT),
                              threads=1)
    env = CarryEnv([motion], build, cfg, eval_mass=mass, record_wrench=True)
    import torch

    # One world's 222-number forward pass: torch's thread pool only contends
    # with the simulation (measured 28 ms a call with the default pool here).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        obs = env.reset_to(np.zeros(1, dtype=int), np.zeros(1, dtype=int))
        actor = CheckpointPolicy(Path(policy.checkpoint), env, meta)
        sc = env.scene
        rig = sc.rig
        rec = EpisodeRecorder(T)
        contacts = Contacts(sc)
        wrench = np.zeros((T, 12))
        load_offset = np.zeros((T, len(rig.qvel_adr)))
        m0 = env.sim.model_of(0)
        palms = m0.eq_obj1id[sc.weld_ids]
        n, end = T, "completed"
        for k in range(T):
            m, d = env.sim.model_of(0), env.sim.datas[0]
            _observe(rec, k, env, m, d, contacts, reference)
            jac = grip_jacobians(m, d, palms, d.site_xpos[sc.grasp_site_ids], rig.qvel_adr)
            obs, _, done, extras = env.step(actor(obs))
            if bool(done[0]):
                # The env has reset its world: this step's outcome is the end.
                lm = env.last_metrics
                end = end_cause(timed_out=bool(extras["time_outs"][0]),
                                dropped=bool(lm["dropped"][0]), fell=bool(lm["fell"][0]),
                                pos_error=float(lm["object_pos_error"][0]),
                                rot_error=float(lm["object_rot_error"][0]),
                                max_pos_error=cfg.max_object_error,
                                max_rot_error=cfg.max_object_rot_error)
                n = k
                break
            rec.action[k] = env.applied_targets[0]
            rec.torque[k] = rig.joint_torques(d)
            wrench[k] = env.wrench_mean[0].reshape(12)
            load_offset[k] = np.einsum("hij,hi->j", jac, env.wrench_mean[0]) / rig.kp
        n = max(n, 1)
        rec.truncate(n)
        frames = rec.finish(sc, build, mass=mass)
    finally:
        env.close()
        torch.set_num_threads(threads)
    frames["targets"] = robot_relative_targets(reference["targets"][:n],
                                               reference["root_pose"][:n], frames["root_pose"])
    frames["wrist_wrench"] = wrench[:n]
    for key, src in (("ref_root_pose", "root_pose"), ("ref_joint_pos", "joint_pos"),
                     ("ref_object_pose", "object_pose"), ("ref_action", "action")):
        frames[key] = np.asarray(reference[src][:n], dtype=np.float64)
    return CarryRun(frames, end, n * CONTROL_DT, mass, time.perf_counter() - t_wall,
                    n * DECIMATION, np.asarray(reference["timestamp"]), load_offset[:n])


def grip_jacobians(m: mujoco.MjModel, d: mujoco.MjData, palms: np.ndarray,
                   points: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """(hands, 6, joints): each palm body's translational and rotational
    Jacobian at its grasp point (world), over the robot's joint ``dofs``; its
    transpose maps a hand's wrench on the object to the joint torques that
    hold it (the object pushes back on the palm with the opposite wrench).
    ``d`` needs its kinematics and CoM quantities current (``_observe`` runs them)."""
    out = np.zeros((len(palms), 6, len(dofs)))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for h, (body, point) in enumerate(zip(palms, points, strict=True)):
        mujoco.mj_jac(m, d, jacp, jacr, point, int(body))
        out[h, :3], out[h, 3:] = jacp[:, dofs], jacr[:, dofs]
    return out


def _observe(rec: EpisodeRecorder, k: int, env, m: mujoco.MjModel, d: mujoco.MjData,
             contacts: Contacts, reference: dict[str, np.ndarray]) -> None:
    """Frame ``k``: the world's state now, with what the reference says of it."""
    sc = env.scene
    # The env leaves body poses one physics step behind the positions; bring
    # them and the CoM quantities up to the recorded state (the next step
    # recomputes all of it, so the simulation is unchanged).
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_comVel(m, d)
    rec.observe(k, sc, d, contacts)
    held = d.eq_active[sc.weld_ids].astype(bool)
    rec.hands_closed[k] = bool(held.all())
    # The welds' poses live in this world's model, not the scene template the
    # recorder reads; the weld errors are computed from them after the episode.
    rec.weld_rel[k] = m.eq_data[sc.weld_ids, 3:10]
    rec.command[k] = reference["command"][k]
    rec.policy_command[k] = (env.prior.loco.command[0] if env.tracker_base is None
                             else reference["policy_command"][k])
    rec.phase[k] = reference["phase"][k]
    rec.ref_pose[k] = reference["ref_pose"][k]
    # The massless plan's own IK error: no IK runs here, the arms follow the
    # reference's joint targets plus the residual.
    rec.ik_error[k] = reference["ik_error"][k]


def heavy_gates(run: CarryRun, build, *, max_divergence: float
                ) -> tuple[list[GateResult], dict]:
    """The heavy episode's own gates (the carry's end, Newton–Euler consistency,
    the joint divergence beyond the grip's load, bounded by ``max_divergence``
    rad) and the figures recorded with it."""
    force, torque = wrench_residual(run.frames, build, mass=run.mass)
    f = float(np.nanmax(np.linalg.norm(force, axis=1))) if np.isfinite(force).any() else 0.0
    t = float(np.nanmax(np.linalg.norm(torque, axis=1))) if np.isfinite(torque).any() else 0.0
    planned = len(run.reference_t) * CONTROL_DT
    gates = [CarryEnd("carried_s", run.carried_s, planned, run.end == "completed", end=run.end),
             GateResult("max_wrench_residual", f, MAX_FORCE_RESIDUAL, f <= MAX_FORCE_RESIDUAL),
             GateResult("max_torque_residual", t, MAX_TORQUE_RESIDUAL,
                        t <= MAX_TORQUE_RESIDUAL)]
    fr = run.frames
    offset = run.load_offset
    beyond = joint_divergence(fr, offset=offset)
    worst = int(np.argmax(beyond))
    gates.append(GateResult("max_joint_divergence_beyond_load", float(beyond[worst]),
                            max_divergence, bool(beyond[worst] <= max_divergence)))
    # What `haul dataset validate` checks of a heavy dataset's grasps, so that
    # every accepted episode validates.
    drifts = grasp_drifts(np.asarray(fr["object_pose"], float),
                          np.asarray(fr["hand_poses"], float),
                          np.asarray(fr["hands_closed"], bool).reshape(-1))
    slip = max((float(dp.max()) for _, _, dp, _ in drifts), default=0.0)
    turn = max((float(da.max()) for _, _, _, da in drifts), default=0.0)
    gates += [GateResult("max_grasp_slip", slip, GRASP_POS_TOL, slip <= GRASP_POS_TOL),
              GateResult("max_grasp_turn", turn, GRASP_ANGLE_TOL_HEAVY,
                         turn <= GRASP_ANGLE_TOL_HEAVY)]
    load = np.linalg.norm(fr["wrist_wrench"].reshape(-1, 2, 6)[..., :3], axis=2)
    path = np.linalg.norm(fr["root_pose"][:, :2] - fr["ref_root_pose"][:, :2], axis=1)
    figures = {"end": run.end, "carried_s": run.carried_s,
               "max_wrench_residual_n": f, "max_torque_residual_nm": t,
               "max_hand_force_n": float(load.max()),
               "max_path_error_m": float(path.max()),
               "final_path_error_m": float(path[-1]),
               "joint_divergence_beyond_load": dict(zip(g1.JOINT_NAMES,
                                                        beyond.round(4).tolist(),
                                                        strict=True)),
               "max_load_offset_rad": float(np.abs(offset).max()) if len(offset) else 0.0}
    return gates, figures


class HeavyRunner:
    """Runs planned Stage-1 episodes as heavy demonstrations; one per worker."""

    def __init__(self, recipe: Recipe, policy: CarryingPolicy) -> None:
        self.check_recipe(recipe)
        self.recipe = recipe
        self.policy = policy
        self.stage1 = EpisodeRunner(recipe)
        self.effort_limit = self.stage1.effort_limit
        self.last_run: CarryRun | None = None  # the carry of the last ``run``

    @staticmethod
    def check_recipe(recipe: Recipe) -> None:
        """Refuse a recipe whose episodes no carrying policy was trained on."""
        if recipe.task.mode != "start-grasped":
            raise HeavyDemoError(f"recipe {recipe.name!r} is a {recipe.task.mode} task; the "
                                 "carrying policies were trained on start-grasped carries, so "
                                 "heavy demonstrations need task.mode = 'start-grasped'")

    def run(self, ep, build) -> EpisodeResult:
        """The episode's massless reference, then the carry at its mass."""
        self.policy.check_object(build)
        self.policy.check_mass(ep.nominal_mass)
        ref = self.stage1.run(ep, build)
        run = carry_along(self.policy, ref.frames, build, mass=ep.nominal_mass)
        self.last_run = run
        return EpisodeResult(ep, run.frames, dict(ref.figures), ref.wall_s + run.wall_s,
                             run.carried_s, ref.physics_steps + run.physics_steps)

    def judge(self, result: EpisodeResult, build, gates: list[GateResult]
              ) -> tuple[list[GateResult], dict]:
        """The gates of the last run: its own (``heavy_gates``) and the recipe's
        ``gates`` but the WAIVED_GATES; and what its episode record adds."""
        own, figures = heavy_gates(self.last_run, build,
                                   max_divergence=self.recipe.gates.max_joint_divergence)
        figures["waived_gates"] = {g.name: g.value for g in gates if g.name in WAIVED_GATES}
        kept = [g for g in gates if g.name not in WAIVED_GATES]
        return own + kept, {"simulated_mass": self.last_run.mass, "policy": self.policy.record(),
                            "heavy": figures}
