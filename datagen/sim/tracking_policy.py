"""The Stage-2 motion-tracking base policy: its observation and its ONNX runner.

The observation is defined here, in ``datagen``, because two places must
build it identically: the training environment (``learning.track_env``) and
haul's own rig replaying an exported policy (``haul rig track``). The layout
(term names and sizes, in order) is written into every exported ONNX's
metadata and checked when the policy is loaded, so a policy trained on
another layout is refused rather than fed the wrong numbers.

Terms (BeyondMimic's actor observation plus projected gravity, which the
issue lists as "root orientation"):

- ``ref_joint_pos``/``ref_joint_vel``: the reference's joints (q̂ − default, q̂̇);
- ``ref_anchor_pos``/``ref_anchor_rot6d``: the reference torso pose expressed in
  the robot's torso frame (position, and the first two columns of the relative
  rotation);
- ``projected_gravity``, ``base_lin_vel``, ``base_ang_vel``: the pelvis frame;
- ``joint_pos`` (q − default), ``joint_vel``, ``last_action``.

Joint target = default + action_scale ⊙ action, with mjlab's per-joint scale
0.25 · effort limit / stiffness.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.sim import g1
from datagen.sim.errors import SimError
from datagen.sim.rotations import quat_conj, quat_mul, quat_rotate_inverse, rot6d

log = logging.getLogger(__name__)

TRACKER_OBS_LAYOUT: tuple[tuple[str, int], ...] = (
    ("ref_joint_pos", 29),
    ("ref_joint_vel", 29),
    ("ref_anchor_pos", 3),
    ("ref_anchor_rot6d", 6),
    ("projected_gravity", 3),
    ("base_lin_vel", 3),
    ("base_ang_vel", 3),
    ("joint_pos", 29),
    ("joint_vel", 29),
    ("last_action", 29),
)
TRACKER_OBS_DIM = sum(n for _, n in TRACKER_OBS_LAYOUT)
POLICY_KIND = "haul-tracker"


class TrackingPolicyError(SimError):
    """An ONNX file is not a tracker haul can run."""


def action_scale() -> np.ndarray:
    """mjlab's G1 action scale per joint: 0.25 · effort limit / stiffness."""
    c = g1.actuator_constants()
    return 0.25 * c.effort_limit / c.stiffness


@dataclass
class TrackerInputs:
    """Batched robot state and reference frame for the tracker observation."""

    root_quat: np.ndarray  # (N, 4) pelvis, world
    root_lin_vel: np.ndarray  # (N, 3) pelvis, world
    root_ang_vel: np.ndarray  # (N, 3) pelvis, body frame (a free joint's qvel[3:6])
    joint_pos: np.ndarray  # (N, 29)
    joint_vel: np.ndarray  # (N, 29)
    anchor_pos: np.ndarray  # (N, 3) torso, world
    anchor_quat: np.ndarray  # (N, 4)
    ref_joint_pos: np.ndarray  # (N, 29)
    ref_joint_vel: np.ndarray  # (N, 29)
    ref_anchor_pos: np.ndarray  # (N, 3)
    ref_anchor_quat: np.ndarray  # (N, 4)


def observation_terms(x: TrackerInputs, last_action: np.ndarray) -> dict[str, np.ndarray]:
    """Each term of TRACKER_OBS_LAYOUT, by name (noise-free)."""
    rel_pos = quat_rotate_inverse(x.anchor_quat, x.ref_anchor_pos - x.anchor_pos)
    rel_quat = quat_mul(quat_conj(x.anchor_quat), x.ref_anchor_quat)
    q = x.root_quat
    return {
        "ref_joint_pos": x.ref_joint_pos - g1.DEFAULT_JOINT_POS,
        "ref_joint_vel": x.ref_joint_vel,
        "ref_anchor_pos": rel_pos,
        "ref_anchor_rot6d": rot6d(rel_quat),
        "projected_gravity": quat_rotate_inverse(q, np.array([0.0, 0.0, -1.0])),
        "base_lin_vel": quat_rotate_inverse(q, x.root_lin_vel),
        "base_ang_vel": x.root_ang_vel,
        "joint_pos": x.joint_pos - g1.DEFAULT_JOINT_POS,
        "joint_vel": x.joint_vel,
        "last_action": last_action,
    }


def concat_terms(terms: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([terms[name] for name, _ in TRACKER_OBS_LAYOUT], axis=-1)


def tracker_observation(x: TrackerInputs, last_action: np.ndarray) -> np.ndarray:
    return concat_terms(observation_terms(x, last_action))


def policy_metadata(*, kp: np.ndarray, kd: np.ndarray, extra: dict | None = None
                    ) -> dict[str, str]:
    """The ONNX metadata haul writes on export (all values strings)."""
    meta = {
        "haul_policy": POLICY_KIND,
        "joint_names": ",".join(g1.JOINT_NAMES),
        "kp": ",".join(f"{v:.6g}" for v in kp),
        "kd": ",".join(f"{v:.6g}" for v in kd),
        "default_joint_pos": ",".join(f"{v:.6g}" for v in g1.DEFAULT_JOINT_POS),
        "action_scale": ",".join(f"{v:.6g}" for v in action_scale()),
        "observation_layout": json.dumps(TRACKER_OBS_LAYOUT),
        "anchor_body": g1.ANCHOR_BODY,
        "control_dt": "0.02",
    }
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    return meta


def _floats(meta: dict[str, str], key: str, n: int, path: Path) -> np.ndarray:
    try:
        vals = np.array([float(v) for v in meta[key].split(",")])
    except (KeyError, ValueError) as exc:
        raise TrackingPolicyError(f"{path}: metadata {key!r} is missing or not numbers") from exc
    if vals.shape != (n,):
        raise TrackingPolicyError(f"{path}: metadata {key!r} has {len(vals)} values, expected {n}")
    return vals


class TrackingPolicy:
    """An exported haul tracker, batched over N envs with onnxruntime."""

    def __init__(self, path: str | Path, *, num_envs: int = 1) -> None:
        import onnx

        from datagen.sim.locomotion import batched_session

        path = Path(path)
        if not path.is_file():
            raise TrackingPolicyError(f"no tracker ONNX at {path}")
        try:
            meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False)
                    .metadata_props}
        except Exception as exc:  # onnx raises several types for garbage files
            raise TrackingPolicyError(f"{path} is not a readable ONNX file: {exc}") from None
        if meta.get("haul_policy") != POLICY_KIND:
            raise TrackingPolicyError(
                f"{path} is not a haul tracker (metadata haul_policy={meta.get('haul_policy')!r}, "
                f"expected {POLICY_KIND!r}); export one with haul train base")
        names = tuple(meta.get("joint_names", "").split(","))
        if names != g1.JOINT_NAMES:
            raise TrackingPolicyError(f"{path}: joint order differs from haul's G1 joint order")
        layout = tuple(tuple(t) for t in json.loads(meta.get("observation_layout", "[]")))
        if layout != TRACKER_OBS_LAYOUT:
            raise TrackingPolicyError(
                f"{path}: observation layout {layout} differs from this haul's "
                f"{TRACKER_OBS_LAYOUT}")
        self.path = path
        self.meta = meta
        n = g1.NUM_JOINTS
        self.kp = _floats(meta, "kp", n, path)
        self.kd = _floats(meta, "kd", n, path)
        self.default = _floats(meta, "default_joint_pos", n, path)
        self.scale = _floats(meta, "action_scale", n, path)
        self.session = batched_session(path, "obs", "actions")
        self.num_envs = num_envs
        self.last_action = np.zeros((num_envs, n))

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        if env_ids is None:
            self.last_action[:] = 0.0
        else:
            self.last_action[env_ids] = 0.0

    def infer(self, obs: np.ndarray) -> np.ndarray:
        out = self.session.run(None, {"obs": obs.astype(np.float32)})[0]
        return out.astype(np.float64)

    def act(self, inputs: TrackerInputs) -> np.ndarray:
        """Joint position targets (N, 29) for the current state and reference."""
        a = self.infer(tracker_observation(inputs, self.last_action))
        self.last_action = a
        return self.default + self.scale * a
