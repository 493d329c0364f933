"""Batched Stage-2 environment: the G1 tracking reference motions (BeyondMimic MDP).

N copies of the rig's scene (``datagen.sim.rig``, the same model, gains and
collision settings that made the demonstrations) step on a ``SimBackend``
(native MuJoCo on CPU threads, or MuJoCo Warp). Observation
(``datagen.sim.tracking_policy``, the one the exported ONNX carries), rewards and
terminations are computed batched from the gathered state with the pure
functions of ``learning.terms``. Weights, σ, thresholds, noise and
randomization ranges are BeyondMimic's as mjlab 1.6 ships them
(``mjlab/tasks/tracking``), except where a comment says why not.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from datagen.sim import g1
from datagen.sim.policy_config import builtin_policy
from datagen.sim.rig import CONTROL_DT, DECIMATION, RigBuilder, RigConfig
from datagen.sim.rotations import euler_xyz_to_quat, quat_geodesic, quat_mul, quat_rotate_inverse
from datagen.sim.tracking_policy import (
    TRACKER_OBS_LAYOUT,
    TrackerInputs,
    action_scale,
    concat_terms,
    observation_terms,
)
from learning import terms
from learning.backends import make_backend
from learning.errors import LearningError
from learning.motion import AdaptiveSampler, Motion, MotionFrames, vec_env_counters

log = logging.getLogger(__name__)

# BeyondMimic's tracked bodies for the G1 (mjlab's tracking config); the anchor
# (torso) is one of them.
TRACKED_BODIES: tuple[str, ...] = (
    "pelvis", "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link",
    "right_hip_roll_link", "right_knee_link", "right_ankle_roll_link", "torso_link",
    "left_shoulder_roll_link", "left_elbow_link", "left_wrist_yaw_link",
    "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)
ANCHOR_INDEX = TRACKED_BODIES.index(g1.ANCHOR_BODY)
END_EFFECTORS = ("left_ankle_roll_link", "right_ankle_roll_link",
                 "left_wrist_yaw_link", "right_wrist_yaw_link")
EE_INDEX = np.array([TRACKED_BODIES.index(b) for b in END_EFFECTORS])
# Bodies allowed to touch things: the feet (ankle roll links hold the soles) and hands.
ALLOWED_CONTACT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link",
                          "left_wrist_yaw_link", "right_wrist_yaw_link")


class TrackEnvError(LearningError):
    """The tracking environment cannot be built as asked."""


@dataclass(frozen=True)
class TrackRewardConfig:
    """BeyondMimic's reward: weight and σ per term (mjlab 1.6 numbers)."""

    anchor_pos: tuple[float, float] = (0.5, 0.3)
    anchor_ori: tuple[float, float] = (0.5, 0.4)
    body_pos: tuple[float, float] = (1.0, 0.3)
    body_ori: tuple[float, float] = (1.0, 0.4)
    body_lin_vel: tuple[float, float] = (1.0, 1.0)
    body_ang_vel: tuple[float, float] = (1.0, 3.14)
    # mjlab uses −0.1 with 4096 envs; measured here (DESIGN.md) −0.1 with 29
    # actions outweighed the whole tracking reward early on and taught the
    # policy to end episodes, −0.01 learned.
    action_rate: float = -0.01
    joint_limit: float = -10.0
    undesired_contacts: float = -0.1

    def __post_init__(self) -> None:
        for name in ("anchor_pos", "anchor_ori", "body_pos", "body_ori", "body_lin_vel",
                     "body_ang_vel"):
            w, s = getattr(self, name)
            if w < 0 or s <= 0:
                raise TrackEnvError(f"reward term {name}: weight must be ≥ 0 and σ > 0, "
                                    f"got {(w, s)}")


@dataclass(frozen=True)
class TrackTerminationConfig:
    anchor_height: float = 0.25  # m, |z − ẑ| of the torso
    anchor_tilt: float = 0.8  # |g_z − ĝ_z| of the torso's projected gravity
    end_effector_height: float = 0.25  # m, ankles and wrists, anchor-relative


# Observation noise (uniform half-widths) on the actor, per term.
DEFAULT_NOISE: dict[str, float] = {
    "ref_anchor_pos": 0.25, "ref_anchor_rot6d": 0.05, "base_lin_vel": 0.5,
    "base_ang_vel": 0.2, "projected_gravity": 0.05, "joint_pos": 0.01, "joint_vel": 0.5,
}
# Push and reset velocity ranges (mjlab's VELOCITY_RANGE): x, y, z, roll, pitch, yaw.
VELOCITY_RANGE = (0.5, 0.5, 0.2, 0.52, 0.52, 0.78)


@dataclass(frozen=True)
class RandomizationConfig:
    foot_friction: tuple[float, float] = (0.3, 1.2)
    # Restitution: the damping ratio of the sole contacts (MuJoCo has no
    # restitution coefficient; below 1 a contact rebounds). 1 is the rig's.
    foot_dampratio: tuple[float, float] = (0.5, 1.0)
    joint_offset: float = 0.01  # rad, encoder bias per joint, fixed per episode
    torso_com: tuple[float, float, float] = (0.025, 0.05, 0.05)  # m, half-ranges x, y, z
    push_interval_s: tuple[float, float] = (1.0, 3.0)
    push_velocity: tuple[float, ...] = VELOCITY_RANGE
    reset_pose: tuple[float, ...] = (0.05, 0.05, 0.01, 0.1, 0.1, 0.2)  # x y z roll pitch yaw
    reset_velocity: tuple[float, ...] = VELOCITY_RANGE
    reset_joint: float = 0.1  # rad


@dataclass(frozen=True)
class TrackEnvConfig:
    num_envs: int = 64
    episode_s: float = 10.0
    backend: str = "cpu"
    threads: int = 2
    seed: int = 0
    randomize: bool = True
    noise: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_NOISE))
    reward: TrackRewardConfig = field(default_factory=TrackRewardConfig)
    termination: TrackTerminationConfig = field(default_factory=TrackTerminationConfig)
    dr: RandomizationConfig = field(default_factory=RandomizationConfig)
    action_clip: float = 10.0

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise TrackEnvError(f"num_envs must be at least 1, got {self.num_envs}")
        if self.episode_s <= 0:
            raise TrackEnvError(f"episode_s must be positive, got {self.episode_s}")
        names = {n for n, _ in TRACKER_OBS_LAYOUT}
        bad = sorted(set(self.noise) - names)
        if bad:
            raise TrackEnvError(f"noise on unknown observation terms {bad}; valid terms: "
                                f"{', '.join(sorted(names))}")


def track_config(**overrides) -> TrackEnvConfig:
    """A TrackEnvConfig with nested overrides given as dicts."""
    base = TrackEnvConfig()
    for key in ("reward", "termination", "dr"):
        if isinstance(overrides.get(key), dict):
            overrides[key] = dataclasses.replace(getattr(base, key), **overrides[key])
    return dataclasses.replace(base, **overrides)


def tracker_rig_config() -> RigConfig:
    """The rig as the demonstrations were made: the locomotion policy's PD gains."""
    pol = builtin_policy("ppo")
    return RigConfig(kp=pol.kp, kd=pol.kd)


class TrackEnv:
    """rsl-rl VecEnv (``get_observations``, ``step``) over N tracking worlds."""

    def __init__(self, motions: list[Motion], cfg: TrackEnvConfig, *,
                 device: str = "cpu", evaluate: bool = False) -> None:
        if not motions:
            raise TrackEnvError("no reference motions")
        self.cfg = cfg
        self.evaluate = evaluate
        vec_env_counters(self, cfg.num_envs, cfg.episode_s, cfg.seed, device)
        n = cfg.num_envs
        for mo in motions:
            if "body_pos" not in mo.arrays:
                mo.add_body_kinematics(TRACKED_BODIES)
        self.motions = motions
        self.rig = rig = RigBuilder(tracker_rig_config()).compile()
        m = rig.model
        self.body_ids = np.array([m.body(b).id for b in TRACKED_BODIES])
        allowed = {m.body(b).id for b in ALLOWED_CONTACT_BODIES}
        self.contact_ids = np.array([b for b in rig.robot_body_ids if b not in allowed])
        self.sim = make_backend(cfg.backend, m, n, bodies=self.body_ids,
                                contact_bodies=self.contact_ids, threads=cfg.threads,
                                root_body=rig.pelvis_id)
        foot_bodies = set(rig.foot_ids.tolist())
        self.foot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in foot_bodies
                                    and m.geom_contype[g] != 0])
        self._foot_friction0 = m.geom_friction[self.foot_geoms].copy()
        self._foot_solref0 = m.geom_solref[self.foot_geoms].copy()
        self._torso_ipos0 = m.body_ipos[rig.torso_id].copy()
        self.scale = action_scale()
        lim = rig.joint_limits
        self.q_lo, self.q_hi = lim[:, 0], lim[:, 1]
        self.sampler = AdaptiveSampler(motions, horizon_s=0.0, rng=self.rng)
        self.frames = MotionFrames(motions)
        self.motion_idx = np.zeros(n, dtype=int)
        self.cell_idx = np.zeros(n, dtype=int)
        self.t0 = np.zeros(n, dtype=int)
        self.last_action = np.zeros((n, g1.NUM_JOINTS))
        self.joint_bias = np.zeros((n, g1.NUM_JOINTS))
        self.friction = np.ones(n)
        self.com_offset = np.zeros((n, 3))
        self.next_push = np.zeros(n, dtype=int)
        self._ended: list[dict] = []
        self.reset_all()

    # -- reference -------------------------------------------------------------------
    def ref(self, ids: np.ndarray | None = None, offset: int = 0) -> dict[str, np.ndarray]:
        """The reference frame each env is at (``t0`` + elapsed steps + offset)."""
        ids = np.arange(self.num_envs) if ids is None else ids
        t = self.t0[ids] + self.episode_length_buf.numpy()[ids] + offset
        mi = self.motion_idx[ids]
        return self.frames.at(mi, t)

    def _ref_done(self) -> np.ndarray:
        return self.frames.ended(self.motion_idx, self.t0 + self.episode_length_buf.numpy())

    # -- reset -------------------------------------------------------------------------
    def reset_all(self) -> None:
        self.reset(np.arange(self.num_envs))
        self.obs = self._observe()

    def reset(self, ids: np.ndarray, *, motion_ids: np.ndarray | None = None,
              starts: np.ndarray | None = None) -> None:
        if len(ids) == 0:
            return
        k = len(ids)
        mi, st, cells = self.sampler.sample(k)
        if motion_ids is not None:
            mi = np.asarray(motion_ids)
        if starts is not None:
            st = np.asarray(starts)
        self.motion_idx[ids], self.t0[ids], self.cell_idx[ids] = mi, st, cells
        self.episode_length_buf[torch.as_tensor(ids)] = 0
        self.last_action[ids] = 0.0
        ref = self.ref(ids)
        rig, m = self.rig, self.rig.model
        dr = self.cfg.dr
        rand = self.cfg.randomize and not self.evaluate
        root = ref["root_pose"].copy()
        root_vel = ref["root_vel"].copy()  # world linear, body-frame angular (as qvel)
        q = ref["joint_pos"].copy()
        if rand:
            u = self.rng.uniform(-1, 1, (k, 6))
            root[:, :3] += u[:, :3] * np.array(dr.reset_pose[:3])
            root[:, 3:] = quat_mul(euler_xyz_to_quat(u[:, 3:] * np.array(dr.reset_pose[3:])),
                                    root[:, 3:])
            root_vel += self.rng.uniform(-1, 1, (k, 6)) * np.array(dr.reset_velocity)
            q = np.clip(q + self.rng.uniform(-dr.reset_joint, dr.reset_joint, q.shape),
                        self.q_lo, self.q_hi)
            mu = self.rng.uniform(*dr.foot_friction, k)
            damp = self.rng.uniform(*dr.foot_dampratio, k)
            com = self.rng.uniform(-1, 1, (k, 3)) * np.array(dr.torso_com)
            self.joint_bias[ids] = self.rng.uniform(-dr.joint_offset, dr.joint_offset, q.shape)
            self.next_push[ids] = self._push_delay(k)
        else:
            mu = np.full(k, self._foot_friction0[0, 0])
            damp = np.full(k, self._foot_solref0[0, 1])
            com = np.zeros((k, 3))
            self.joint_bias[ids] = 0.0
            self.next_push[ids] = np.iinfo(np.int64).max // 4
        self.friction[ids] = mu
        self.com_offset[ids] = com
        fr = np.repeat(self._foot_friction0[None], k, axis=0)
        fr[:, :, 0] = mu[:, None]
        sr = np.repeat(self._foot_solref0[None], k, axis=0)
        sr[:, :, 1] = damp[:, None]
        self.sim.set_model_field(ids, "geom_friction", self.foot_geoms, fr)
        self.sim.set_model_field(ids, "geom_solref", self.foot_geoms, sr)
        self.sim.set_model_field(ids, "body_ipos", rig.torso_id, self._torso_ipos0 + com)
        qpos = np.zeros((k, m.nq))
        qvel = np.zeros((k, m.nv))
        a, v = rig.root_qpos_adr, rig.root_qvel_adr
        qpos[:, a:a + 7] = root
        qpos[:, rig.qpos_adr] = q
        qvel[:, v:v + 3] = root_vel[:, :3]
        qvel[:, v + 3:v + 6] = root_vel[:, 3:]
        qvel[:, rig.qvel_adr] = ref["joint_vel"]
        ctrl = np.zeros((k, m.nu))
        ctrl[:, rig.ctrl_idx] = q
        self.sim.reset(ids, qpos, qvel, ctrl)

    def _push_delay(self, k: int) -> np.ndarray:
        lo, hi = self.cfg.dr.push_interval_s
        return (self.rng.uniform(lo, hi, k) / CONTROL_DT).astype(int)

    # -- state -------------------------------------------------------------------------
    def robot_state(self) -> dict[str, np.ndarray]:
        s = self.sim.state()
        rig = self.rig
        a, v = rig.root_qpos_adr, rig.root_qvel_adr
        return {
            "root_pose": s.qpos[:, a:a + 7], "root_lin_vel": s.qvel[:, v:v + 3],
            "root_ang_vel_b": s.qvel[:, v + 3:v + 6],
            "joint_pos": s.qpos[:, rig.qpos_adr], "joint_vel": s.qvel[:, rig.qvel_adr],
            "body_pos": s.xpos, "body_quat": s.xquat, "body_lin_vel": s.body_lin_vel,
            "body_ang_vel": s.body_ang_vel, "contact": s.contact,
        }

    def tracker_inputs(self, st: dict, ref: dict) -> TrackerInputs:
        return TrackerInputs(
            root_quat=st["root_pose"][:, 3:7], root_lin_vel=st["root_lin_vel"],
            root_ang_vel=st["root_ang_vel_b"],
            joint_pos=st["joint_pos"] + self.joint_bias, joint_vel=st["joint_vel"],
            anchor_pos=st["body_pos"][:, ANCHOR_INDEX], anchor_quat=st["body_quat"][:, ANCHOR_INDEX],
            ref_joint_pos=ref["joint_pos"], ref_joint_vel=ref["joint_vel"],
            ref_anchor_pos=ref["body_pos"][:, ANCHOR_INDEX],
            ref_anchor_quat=ref["body_quat"][:, ANCHOR_INDEX])

    def _observe(self) -> TensorDict:
        st, ref = self.robot_state(), self.ref()
        self.state, self.ref_now = st, ref
        clean = observation_terms(self.tracker_inputs(st, ref), self.last_action)
        noisy = dict(clean)
        if self.cfg.randomize and not self.evaluate:
            for name, w in self.cfg.noise.items():
                noisy[name] = clean[name] + self.rng.uniform(-w, w, clean[name].shape)
        actor = concat_terms(noisy)
        ap, aq = st["body_pos"][:, ANCHOR_INDEX], st["body_quat"][:, ANCHOR_INDEX]
        B = len(TRACKED_BODIES)
        aq_b = np.repeat(aq[:, None], B, axis=1)
        body_b = quat_rotate_inverse(aq_b, st["body_pos"] - ap[:, None])
        ref_pos, _ = self._aligned_ref(st, ref)
        ref_b = quat_rotate_inverse(aq_b, ref_pos - ap[:, None])
        critic = np.concatenate([concat_terms(clean), body_b.reshape(-1, 3 * B),
                                 ref_b.reshape(-1, 3 * B), self.friction[:, None],
                                 self.com_offset], axis=1)
        return TensorDict({"actor": torch.as_tensor(actor, dtype=torch.float32),
                           "critic": torch.as_tensor(critic, dtype=torch.float32)},
                          batch_size=[self.num_envs])

    def get_observations(self) -> TensorDict:
        return self.obs

    def _aligned_ref(self, st: dict, ref: dict) -> tuple[np.ndarray, np.ndarray]:
        return terms.align_reference_bodies(
            st["body_pos"][:, ANCHOR_INDEX], st["body_quat"][:, ANCHOR_INDEX],
            ref["body_pos"][:, ANCHOR_INDEX], ref["body_quat"][:, ANCHOR_INDEX],
            ref["body_pos"], ref["body_quat"])

    # -- reward and termination ----------------------------------------------------------
    def reward_terms(self, st: dict, ref: dict, action: np.ndarray, prev: np.ndarray
                     ) -> dict[str, np.ndarray]:
        """Each weighted reward term per env (their sum is the reward)."""
        rc = self.cfg.reward
        A = ANCHOR_INDEX
        rel_pos, rel_quat = self._aligned_ref(st, ref)
        err = {
            "anchor_pos": np.sum(np.square(st["body_pos"][:, A] - ref["body_pos"][:, A]), -1),
            "anchor_ori": np.square(quat_geodesic(st["body_quat"][:, A],
                                                        ref["body_quat"][:, A])),
            "body_pos": terms.mean_sq_distance(st["body_pos"], rel_pos),
            "body_ori": terms.mean_sq_angle(st["body_quat"], rel_quat),
            "body_lin_vel": terms.mean_sq_distance(st["body_lin_vel"], ref["body_lin_vel"]),
            "body_ang_vel": terms.mean_sq_distance(st["body_ang_vel"], ref["body_ang_vel"]),
        }
        out = {}
        for name, e in err.items():
            w, s = getattr(rc, name)
            out[name] = w * terms.exp_sq(e, s)
        out["action_rate"] = rc.action_rate * terms.action_rate(action, prev)
        out["joint_limit"] = rc.joint_limit * terms.joint_limit_violation(
            st["joint_pos"], self.q_lo, self.q_hi)
        out["undesired_contacts"] = rc.undesired_contacts * terms.undesired_contacts(
            st["contact"])
        return out

    def terminations(self, st: dict, ref: dict) -> dict[str, np.ndarray]:
        tc = self.cfg.termination
        A = ANCHOR_INDEX
        rel_pos, _ = self._aligned_ref(st, ref)
        return {
            "anchor_height": np.abs(st["body_pos"][:, A, 2] - ref["body_pos"][:, A, 2])
            > tc.anchor_height,
            "anchor_tilt": terms.tilt_deviation(st["body_quat"][:, A], ref["body_quat"][:, A])
            > tc.anchor_tilt,
            "end_effector_height": np.any(
                np.abs(st["body_pos"][:, EE_INDEX, 2] - rel_pos[:, EE_INDEX, 2])
                > tc.end_effector_height, axis=1),
        }

    # -- stepping ----------------------------------------------------------------------
    def targets_for(self, action: np.ndarray) -> np.ndarray:
        return g1.DEFAULT_JOINT_POS + self.scale * action

    def step(self, actions: torch.Tensor):
        a = np.clip(actions.detach().cpu().numpy().astype(np.float64),
                    -self.cfg.action_clip, self.cfg.action_clip)
        prev = self.last_action
        ctrl = np.zeros((self.num_envs, self.rig.model.nu))
        ctrl[:, self.rig.ctrl_idx] = self.targets_for(a)
        self.sim.step(ctrl, DECIMATION)
        self.last_action = a
        self.episode_length_buf += 1
        self._push()
        st, ref = self.robot_state(), self.ref()
        parts = self.reward_terms(st, ref, a, prev)
        # Per-step rewards are weight × term × dt, as mjlab (and BeyondMimic)
        # scale them; unscaled, returns of ~500 left the critic's value loss
        # above 1000 and PPO drifted the cloned actor into falling (measured).
        reward = CONTROL_DT * sum(parts.values())
        term = self.terminations(st, ref)
        terminated = np.any(np.stack(list(term.values())), axis=0)
        elapsed = self.episode_length_buf.numpy()
        timeout = ((elapsed >= self.max_episode_length) | self._ref_done()) & ~terminated
        done = terminated | timeout
        A = ANCHOR_INDEX
        self.last_metrics = {
            "anchor_pos_error": np.linalg.norm(st["body_pos"][:, A] - ref["body_pos"][:, A], axis=1),
            "joint_pos_error": np.linalg.norm(st["joint_pos"] - ref["joint_pos"], axis=1),
            "terminated": terminated.copy(), **{f"term_{k}": v for k, v in term.items()},
        }
        ids = np.nonzero(done)[0]
        if len(ids):
            self.sampler.update(self.cell_idx[ids], terminated[ids])
            for e in ids:
                self._ended.append({"length_s": float(elapsed[e]) * CONTROL_DT,
                                    "fell": bool(terminated[e])})
            self._ended = self._ended[-500:]
            self.reset(ids)
        self.obs = self._observe()
        log_info = {f"/track/{k}": float(np.mean(v)) for k, v in parts.items()}
        log_info["/track/anchor_pos_error"] = float(np.mean(self.last_metrics["anchor_pos_error"]))
        log_info["/track/joint_pos_error"] = float(np.mean(self.last_metrics["joint_pos_error"]))
        if self._ended:
            recent = self._ended[-200:]
            log_info["/track/episode_length_s"] = float(np.mean([x["length_s"] for x in recent]))
            log_info["/track/fall_rate"] = float(np.mean([x["fell"] for x in recent]))
        extras = {"time_outs": torch.as_tensor(timeout), "log": log_info}
        return (self.obs, torch.as_tensor(reward, dtype=torch.float32),
                torch.as_tensor(done), extras)

    def recent_episodes(self, n: int = 200) -> list[dict]:
        """The last ``n`` ended episodes: their length (``length_s``) and whether
        they ended in a fall (``fell``)."""
        return self._ended[-n:]

    def _push(self) -> None:
        if not (self.cfg.randomize and not self.evaluate):
            return
        elapsed = self.episode_length_buf.numpy()
        ids = np.nonzero(elapsed >= self.next_push)[0]
        if len(ids) == 0:
            return
        s = self.sim.state()
        v = self.rig.root_qvel_adr
        qvel = s.qvel[ids].copy()
        dv = self.rng.uniform(-1, 1, (len(ids), 6)) * np.array(self.cfg.dr.push_velocity)
        qvel[:, v:v + 3] += dv[:, :3]
        # The angular kick is sampled in the world frame; the free joint wants body frame.
        quat = s.qpos[ids, self.rig.root_qpos_adr + 3:self.rig.root_qpos_adr + 7]
        qvel[:, v + 3:v + 6] += quat_rotate_inverse(quat, dv[:, 3:])
        self.sim.set_qvel(ids, qvel)
        self.next_push[ids] = elapsed[ids] + self._push_delay(len(ids))

    def close(self) -> None:
        self.sim.close()
