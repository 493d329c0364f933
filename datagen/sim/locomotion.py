"""The pretrained G1 locomotion policy (holosoma-inference), run with onnxruntime.

Batched over N envs: the ONNX graph's fixed batch dimension is made symbolic at
load time so all envs run in one call. The observation is assembled from the
terms of a ``LocoPolicyConfig``; with ``arm_mask`` the 14 arm joints are hidden
from the policy (offset and velocity fed as 0) so another controller can own
them without the legs reacting to it (DESIGN.md).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from datagen.sim import g1
from datagen.sim.policy_config import LocoPolicyConfig, PolicyConfigError, builtin_policy
from datagen.sim.rotations import quat_rotate_inverse

log = logging.getLogger(__name__)


@dataclass
class RobotState:
    """Batched proprioception, haul joint order; quaternions w, x, y, z."""

    joint_pos: np.ndarray  # (N, 29)
    joint_vel: np.ndarray  # (N, 29)
    root_quat: np.ndarray  # (N, 4) world
    root_ang_vel: np.ndarray  # (N, 3) body frame
    root_lin_vel: np.ndarray | None = None  # (N, 3) world


def projected_gravity(quat: np.ndarray) -> np.ndarray:
    """World down (0, 0, -1) in the body frames of unit quaternions (N, 4): minus
    the third row of each rotation matrix, without a general rotation's work."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    out = np.empty((len(quat), 3))
    out[:, 0] = 2.0 * (w * y - x * z)
    out[:, 1] = -2.0 * (w * x + y * z)
    out[:, 2] = 2.0 * (x * x + y * y) - 1.0
    return out


def batched_session(path, input_name: str, output_name: str):
    """An onnxruntime session of the ONNX MLP at ``path`` with the batch dimension
    of ``input_name`` and ``output_name`` made symbolic, so N envs run in one call
    (one intra-op thread: the simulation threads own the cores)."""
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(path))
    for vi in list(model.graph.input) + list(model.graph.output):
        if vi.name in (input_name, output_name):
            dim = vi.type.tensor_type.shape.dim[0]
            dim.ClearField("dim_value")
            dim.dim_param = "batch"
    # Traced intermediate shapes would pin the batch again (onnxruntime warns on
    # every call); shape inference recomputes them.
    del model.graph.value_info[:]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    # One small MLP a call: no parallel execution, and no idle thread spinning
    # for work on cores the simulation (or another worker) needs.
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return ort.InferenceSession(
        model.SerializeToString(), sess_options=opts, providers=["CPUExecutionProvider"]
    )


class LocomotionPolicy:
    """Velocity-command locomotion for N envs."""

    def __init__(
        self,
        config: LocoPolicyConfig | None = None,
        *,
        num_envs: int = 1,
        arm_mask: bool = False,
        control_dt: float = 0.02,
    ) -> None:
        self.config = config or builtin_policy("ppo")
        self.num_envs = num_envs
        self.arm_mask = arm_mask
        self.control_dt = control_dt
        self._session = batched_session(
            self.config.onnx_path, self.config.input_name, self.config.output_name
        )
        self._mask = np.ones(g1.NUM_JOINTS)
        self._mask[list(g1.ARM_JOINTS)] = 0.0
        ranges = self.config.command_ranges
        self._cmd_lo = np.array(
            [ranges.get("lin_vel_x", (-np.inf,))[0], ranges.get("lin_vel_y", (-np.inf,))[0],
             ranges.get("ang_vel_yaw", (-np.inf,))[0]]
        )
        self._cmd_hi = np.array(
            [ranges.get("lin_vel_x", (0, np.inf))[1], ranges.get("lin_vel_y", (0, np.inf))[1],
             ranges.get("ang_vel_yaw", (0, np.inf))[1]]
        )
        # Each observation term's columns and scale, in the config's order.
        cols = self.config.obs_slices()
        self._layout = [(t.name, cols[t.name], float(t.scale)) for t in self.config.obs]
        self._obs_dim = self.config.obs_dim
        self.reset()

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        n = self.num_envs
        if env_ids is None:
            self.last_action = np.zeros((n, g1.NUM_JOINTS))
            self.command = np.zeros((n, 3))
            self.phase = np.tile([np.pi, np.pi], (n, 1))
            self.standing = np.ones(n, dtype=bool)
        else:
            self.last_action[env_ids] = 0.0
            self.command[env_ids] = 0.0
            self.phase[env_ids] = np.pi
            self.standing[env_ids] = True

    def set_internal_state(self, env_ids: np.ndarray, *, phase: np.ndarray,
                           standing: np.ndarray, last_action: np.ndarray) -> None:
        """Restore gait phase, standing flag and last action (e.g. mid-reference)."""
        self.phase[env_ids] = phase
        self.standing[env_ids] = standing
        self.last_action[env_ids] = last_action

    def phase_track(self, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gait phase (T, 2) and standing flag (T,) after each step of a command
        sequence (T, 3) from a fresh reset, as ``act`` would have advanced them.
        Uses env 0's slots and resets it afterwards."""
        T = len(commands)
        phase, standing = np.empty((T, 2)), np.empty(T, dtype=bool)
        self.reset(np.array([0]))
        saved = self.command.copy()
        for k in range(T):
            self.command[0] = commands[k]
            self._update_phase()
            phase[k], standing[k] = self.phase[0], self.standing[0]
        self.command = saved
        self.reset(np.array([0]))
        return phase, standing

    def set_command(self, command: np.ndarray, *, strict: bool = False) -> np.ndarray:
        """Set (vx, vy, yaw_rate) per env, clamped to the policy's ranges."""
        cmd = np.asarray(command, dtype=float)
        if cmd.shape != (self.num_envs, 3):
            cmd = np.broadcast_to(cmd, (self.num_envs, 3))
        clipped = np.minimum(np.maximum(cmd, self._cmd_lo), self._cmd_hi)
        if strict and not np.allclose(clipped, cmd):
            raise PolicyConfigError(
                f"command {cmd[0].tolist()} is outside the policy's ranges "
                f"vx {self._cmd_lo[0]}..{self._cmd_hi[0]}, vy {self._cmd_lo[1]}..{self._cmd_hi[1]}"
                f", yaw rate {self._cmd_lo[2]}..{self._cmd_hi[2]}"
            )
        self.command = clipped  # a new array: none of the caller's
        return self.command

    def _update_phase(self) -> None:
        # holosoma's order: advance, then hold both feet at π while the command
        # is (near) zero, and restart from (0, π) when it starts moving again.
        dphi = 2 * np.pi * self.control_dt / self.config.gait_period
        thr = self.config.stand_threshold
        if self.num_envs == 1:
            self._update_phase_one(dphi, thr)
            return
        self.phase = np.fmod(self.phase + dphi + np.pi, 2 * np.pi) - np.pi
        still = (np.linalg.norm(self.command[:, :2], axis=1) < thr) & (
            np.abs(self.command[:, 2]) < thr
        )
        starting = ~still & self.standing
        self.phase[still] = np.pi
        self.phase[starting] = [0.0, np.pi]
        self.standing = still

    def _update_phase_one(self, dphi: float, thr: float) -> None:
        """``_update_phase`` of a single env in Python floats (one episode's
        per-step path); the same operations as the batched one."""
        vx, vy, wz = (float(c) for c in self.command[0])
        still = math.hypot(vx, vy) < thr and abs(wz) < thr
        if still:
            self.phase = np.array([[np.pi, np.pi]])
        elif self.standing[0]:
            self.phase = np.array([[0.0, np.pi]])
        else:
            p0, p1 = (float(p) for p in self.phase[0])
            self.phase = np.array([[math.fmod(p0 + dphi + math.pi, 2 * math.pi) - math.pi,
                                    math.fmod(p1 + dphi + math.pi, 2 * math.pi) - math.pi]])
        self.standing = np.array([still])

    def observe(self, state: RobotState) -> np.ndarray:
        """The policy's observation (N, obs dim), float32: each term written,
        scaled, into its columns (the per-step path: no list of parts to join)."""
        n = len(state.joint_pos)
        obs = np.empty((n, self._obs_dim), dtype=np.float32)
        for name, sl, scale in self._layout:
            term = self._term(name, state)
            obs[:, sl] = term if scale == 1.0 else term * scale
        return obs

    def _term(self, name: str, state: RobotState) -> np.ndarray:
        if name == "actions":
            return self.last_action
        if name == "base_ang_vel":
            return state.root_ang_vel
        if name == "base_lin_vel":
            if state.root_lin_vel is None:
                raise PolicyConfigError("policy observes base_lin_vel but none was given")
            return quat_rotate_inverse(state.root_quat, state.root_lin_vel)
        if name == "command_ang_vel":
            return self.command[:, 2:3]
        if name == "command_lin_vel":
            return self.command[:, :2]
        if name == "cos_phase":
            return np.cos(self.phase)
        if name == "sin_phase":
            return np.sin(self.phase)
        if name == "dof_pos":
            q_off = state.joint_pos - self.config.default_pose
            return q_off * self._mask if self.arm_mask else q_off
        if name == "dof_vel":
            return state.joint_vel * self._mask if self.arm_mask else state.joint_vel
        if name == "projected_gravity":
            return projected_gravity(state.root_quat)
        raise PolicyConfigError(f"unknown observation term {name!r}")  # pragma: no cover

    def infer(self, obs: np.ndarray) -> np.ndarray:
        out = self._session.run([self.config.output_name], {self.config.input_name: obs})[0]
        out = out.astype(float)
        lim = self.config.action_clip
        return np.minimum(np.maximum(out, -lim, out=out), lim, out=out)

    def act(self, state: RobotState) -> np.ndarray:
        """One control step: joint position targets (N, 29); advances the gait phase."""
        self._update_phase()
        action = self.infer(self.observe(state))
        self.last_action = action
        return self.config.default_pose + self.config.action_scale * action
