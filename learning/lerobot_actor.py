"""A LeRobot policy as an evaluation actor: haul's observation features from the
live simulation, the policy's action as the 29 joint targets.

The features are made by the dataset writer's own functions from the carry
scene's state (``datagen.dataset.writer``: the feature table and
``environment_state``), so a policy trained on a haul dataset sees at
evaluation what it was trained on. Image features are rendered live by
``datagen.demos.render``'s cameras at the policy's image size. The policy is
loaded as lerobot 0.6 saves it (``pretrained_model/``: config, weights and
the pre/post-processor pipelines with their normalization statistics) and run
with ``select_action`` once per control step, at the dataset's 50 fps.

A LeRobot policy has no grip action: the hands hold the object with the grip
welds, which let go past the grip's strength, as for carrying policies.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from datagen.dataset.writer import FEATURES, FPS, environment_state
from datagen.sim import g1
from datagen.sim.rotations import wrap_angle, yaw_of
from learning.carry_env import CarryEnv, CarryEnvConfig, CurriculumConfig
from learning.errors import LearningError

log = logging.getLogger(__name__)

IMAGE_PREFIX = "observation.images."
# Frame keys (``CarryEnv.state`` names, plus the grip) the live features are made
# from; the other recorded features (torques, contacts, CoM, feet, hands, IK
# targets, commands) are not policy inputs haul reproduces.
STATE_KEYS = ("joint_pos", "joint_vel", "root_pose", "root_vel", "object_pose", "object_vel")
LIVE_KEYS = (*STATE_KEYS, "hands_closed", "environment_state")
LIVE_FEATURES = {name: len(names) for name, (key, names, _) in FEATURES.items()
                 if key in LIVE_KEYS}
# The follow camera's heading smoothing (``datagen.demos.render``): 0.5 s.
HEADING_TAU_S = 0.5


class LeRobotPolicyError(LearningError):
    """A folder is not a usable LeRobot policy for haul's scene."""


def policy_folder(path: Path) -> Path:
    """The ``pretrained_model`` folder of ``path``: that folder itself, a
    lerobot-train checkpoint (``checkpoints/NNNNNN``) or a lerobot-train output
    folder (its ``checkpoints/last``)."""
    path = Path(path)
    for cand in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    raise LeRobotPolicyError(
        f"{path} is not a LeRobot policy: expected config.json and model.safetensors in it, in "
        "its pretrained_model/ or in checkpoints/last/pretrained_model/ (lerobot-train's layout)")


def live_features(state: dict[str, np.ndarray], hands_closed: np.ndarray) -> dict[str, np.ndarray]:
    """The haul features a policy can read from the live scene, (n, dim) float32
    each, made from ``CarryEnv.state`` as the dataset writer makes them from
    recorded frames."""
    frames = {k: np.asarray(v, float) for k, v in state.items()}
    frames["hands_closed"] = np.asarray(hands_closed, float).reshape(-1)
    frames["environment_state"] = environment_state(frames)
    n = len(frames["root_pose"])
    return {name: np.asarray(frames[FEATURES[name][0]], np.float32).reshape(n, -1)
            for name in LIVE_FEATURES}


class HeadingSmoother:
    """The follow camera's smoothed heading, one control step at a time: the
    unwrapped yaw through a first-order filter of HEADING_TAU_S, started at the
    first yaw (as ``datagen.demos.render`` smooths a recorded episode)."""

    def __init__(self, n: int, *, fps: float = FPS) -> None:
        self.a = 1.0 - np.exp(-1.0 / (fps * HEADING_TAU_S))
        self.raw = np.zeros(n)
        self.unwrapped = np.zeros(n)
        self.value = np.zeros(n)
        self.started = np.zeros(n, dtype=bool)

    def reset(self) -> None:
        self.started[:] = False

    def update(self, root_quat: np.ndarray) -> np.ndarray:
        yaw = yaw_of(np.asarray(root_quat, float))
        new = ~self.started
        self.unwrapped = np.where(new, yaw, self.unwrapped + wrap_angle(yaw - self.raw))
        self.value = np.where(new, self.unwrapped,
                              self.value + self.a * (self.unwrapped - self.value))
        self.raw, self.started = yaw, np.ones_like(self.started)
        return self.value


class LiveCameras:
    """haul's dataset cameras rendered from the carry scene's state, as a
    policy's image features: float32 (n, 3, H, W) in [0, 1], LeRobot's layout."""

    def __init__(self, build, keys: dict[str, tuple[int, ...]], n: int, *,
                 fps: float = FPS) -> None:
        """``keys``: image feature -> (3, H, W); ``n`` worlds, rendered ``fps``
        times a second (the follow camera's smoothing depends on it)."""
        from datagen.demos.render import CAMERAS, Renderer, build_render_scene

        bad = [k for k in keys if k.removeprefix(IMAGE_PREFIX) not in CAMERAS]
        if bad:
            raise LeRobotPolicyError(f"the policy reads cameras haul does not have: "
                                     f"{', '.join(bad)}; haul renders "
                                     f"{', '.join(IMAGE_PREFIX + c for c in CAMERAS)}")
        sizes = {tuple(shape[1:]) for shape in keys.values()}
        if len(sizes) != 1 or any(shape[0] != 3 for shape in keys.values()):
            raise LeRobotPolicyError(f"the policy's cameras must share one 3-channel size; got "
                                     f"{', '.join(f'{k} {v}' for k, v in keys.items())}")
        height, width = next(iter(sizes))
        self.keys = list(keys)
        self.renderer = Renderer(build_render_scene(build), width=width, height=height)
        self.heading = HeadingSmoother(n, fps=fps)

    def reset(self) -> None:
        self.heading.reset()

    def images(self, state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        heading = self.heading.update(state["root_pose"][:, 3:7])
        n = len(heading)
        out = {k: np.empty((n, 3, self.renderer.height, self.renderer.width), np.float32)
               for k in self.keys}
        for e in range(n):
            self.renderer.set_state(state["root_pose"][e], state["joint_pos"][e],
                                    state["object_pose"][e])
            for k in self.keys:
                img = self.renderer.render(k.removeprefix(IMAGE_PREFIX), heading=float(heading[e]))
                out[k][e] = np.moveaxis(img, -1, 0) / 255.0
        return out

    def close(self) -> None:
        self.renderer.close()


@dataclass(frozen=True)
class PolicyInputs:
    """What a policy reads: its state features (name -> size) and its cameras
    (name -> (3, H, W))."""

    state: dict[str, int]
    images: dict[str, tuple[int, ...]]


def policy_inputs(config) -> PolicyInputs:
    """The input features a LeRobot policy's model uses (its robot state,
    environment state and images: what lerobot's policies read), checked
    against what haul produces live; the error lists every one it cannot."""
    used = {}
    if config.robot_state_feature is not None:
        used["observation.state"] = tuple(config.robot_state_feature.shape)
    for key, ft in config.input_features.items():
        if ft is config.env_state_feature:
            used[key] = tuple(ft.shape)
    images = {k: tuple(ft.shape) for k, ft in config.image_features.items()}
    bad = [f"{k} {list(shape)}" for k, shape in used.items()
           if LIVE_FEATURES.get(k) is None or shape != (LIVE_FEATURES[k],)]
    bad += [f"{k} {list(shape)}" for k, shape in images.items()
            if not k.startswith(IMAGE_PREFIX) or len(shape) != 3]
    if bad:
        have = ", ".join(f"{k} [{n}]" for k, n in LIVE_FEATURES.items())
        raise LeRobotPolicyError(
            f"the policy reads input features haul's scene cannot provide: {', '.join(bad)}; it "
            f"provides {have} and camera images observation.images.head / .follow")
    return PolicyInputs({k: s[0] for k, s in used.items()}, images)


class LeRobotActor:
    """A LeRobot policy folder as ``learning.evaluate``'s actor: it acts on
    ``CarryEnv`` worlds whose action is the whole joint target (no frozen base)."""

    kind = "lerobot"

    def __init__(self, path: Path, *, device: str = "cpu") -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        from datagen.dataset.writer import quiet_lerobot

        quiet_lerobot()
        self.folder = policy_folder(path)
        try:
            config = PreTrainedConfig.from_pretrained(self.folder)
        except Exception as exc:  # draccus reports a bad config in many types
            raise LeRobotPolicyError(f"{self.folder}/config.json is not a LeRobot policy "
                                     f"config: {exc}") from None
        config.device = device
        act = config.action_feature
        if act is None or tuple(act.shape) != (g1.NUM_JOINTS,):
            raise LeRobotPolicyError(
                f"the policy's action is {None if act is None else list(act.shape)}, not the "
                f"{g1.NUM_JOINTS} joint targets of haul's action feature")
        self.inputs = policy_inputs(config)
        # lerobot prints as it loads; keep stdout for --json.
        with contextlib.redirect_stdout(sys.stderr):
            self.policy = get_policy_class(config.type).from_pretrained(self.folder,
                                                                        config=config)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(config, pretrained_path=str(self.folder))
        self.config = config
        self.cameras: LiveCameras | None = None
        self._cameras_for: tuple | None = None
        self.env: CarryEnv | None = None
        self._clipped = 0

    # -- what evaluate() asks of an actor ------------------------------------------
    def describe(self) -> dict:
        """The results' identification of this policy: type, folder, training."""
        train = self.folder / "train_config.json"
        doc = json.loads(train.read_text()) if train.is_file() else {}
        steps = _training_step(self.folder)
        return {"checkpoint": str(self.folder), "kind": self.kind,
                "policy_type": self.config.type, "name": policy_name(self.folder),
                "trained_on": (doc.get("dataset") or {}).get("root"),
                "iterations": steps if steps is not None else int(doc.get("steps", 0)),
                "env_steps": None, "base": None,
                "inputs": sorted(self.inputs.state) + sorted(self.inputs.images)}

    def env_config(self, *, mass: float, max_s: float) -> CarryEnvConfig:
        """Trials with no randomization, the action the whole joint target."""
        return CarryEnvConfig(num_envs=1, randomize=False, episode_s=max_s, residual=False,
                              curriculum=CurriculumConfig(target_mass=max(mass, 0.1)))

    def start(self, env: CarryEnv):
        """Begin a batch of trials in ``env`` (just reset): the policy's action
        queue emptied, the cameras' heading restarted. Returns the step callable."""
        self.env = env
        self.policy.reset()
        if self.inputs.images:
            # One renderer per object and batch size, kept across batches.
            key = (id(env.build), env.num_envs)
            if self.cameras is None or self._cameras_for != key:
                self.close()
                self.cameras = LiveCameras(env.build, self.inputs.images, env.num_envs)
                self._cameras_for = key
            self.cameras.reset()
        # targets_for is affine in the action: its offset and per-joint scale.
        zero = np.zeros((1, g1.NUM_JOINTS))
        self._offset = env.targets_for(zero)[0]
        self._scale = env.targets_for(zero + 1.0)[0] - self._offset
        return self

    def observation(self, env: CarryEnv) -> dict[str, torch.Tensor]:
        """The policy's input batch for the worlds of ``env`` as they are now."""
        closed = env.sim.eq_active(env.scene.weld_ids).all(axis=1)
        feats = live_features({k: env.state[k] for k in STATE_KEYS}, closed)
        batch = {k: torch.from_numpy(feats[k]) for k in self.inputs.state}
        if self.cameras is not None:
            batch |= {k: torch.from_numpy(v) for k, v in self.cameras.images(env.state).items()}
        return batch

    def targets(self, env: CarryEnv) -> np.ndarray:
        """(n, 29) joint targets the policy chooses now."""
        with torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(self.observation(env))))
        return action.detach().cpu().numpy().astype(np.float64).reshape(env.num_envs, -1)

    def __call__(self, obs) -> torch.Tensor:
        """The env action whose joint targets are the policy's (``obs`` unused:
        the policy reads haul's features, not the carry observation)."""
        env = self.env
        a = (self.targets(env) - self._offset) / self._scale
        # CarryEnv clips actions to ±10 (2.5 rad from the default pose).
        over = int((np.abs(a) > 10).sum())
        if over:
            self._clipped += over
            log.warning("the policy asked for %d joint targets beyond the env's action clip "
                        "(%d so far)", over, self._clipped)
        return torch.as_tensor(a)

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()
            self.cameras = None


def _training_step(folder: Path) -> int | None:
    """The lerobot-train step a checkpoint was saved at (training_state beside it)."""
    step = folder.parent / "training_state" / "training_step.json"
    try:
        return int(json.loads(step.read_text())["step"])
    except (OSError, ValueError, KeyError):
        return None


def policy_name(folder: Path) -> str:
    """A short name for a policy folder: its lerobot-train output folder's name."""
    parts = [p for p in Path(folder).resolve().parts
             if p not in ("pretrained_model", "checkpoints", "last") and not p.isdigit()]
    return parts[-1] if parts else str(folder)


__all__ = ["LIVE_FEATURES", "HeadingSmoother", "LeRobotActor",
           "LeRobotPolicyError", "LiveCameras", "live_features", "policy_folder", "policy_inputs"]
