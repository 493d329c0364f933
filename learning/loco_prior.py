"""The locomotion prior: a base that needs no Stage-2 training.

The pretrained locomotion policy (arm observation masked) drives the legs and
waist along a reference's root path (the Stage-1 command tracker, with the
reference's path command ``LOOKAHEAD`` steps ahead as feed-forward), and the
reference's own arm joint targets drive the arms. Stage 3 uses it as a frozen
base; Stage 2 uses it as the teacher of the tracker's warm start.
"""

from __future__ import annotations

import numpy as np

from datagen.sim import g1
from datagen.sim.command_tracking import CommandTracker, TrackerGains
from datagen.sim.locomotion import LocomotionPolicy, RobotState
from datagen.sim.policy_config import builtin_policy
from datagen.sim.rig import CONTROL_DT
from datagen.sim.rotations import yaw_of

LOOKAHEAD = 25  # control steps of velocity feed-forward, as in Stage 1
ARMS = list(g1.ARM_JOINTS)


class LocoPrior:
    def __init__(self, num_envs: int, *, path_boost: float = TrackerGains.max_pos_boost) -> None:
        """``path_boost``: the largest correction (m/s) the command tracker adds
        to the reference's velocity to steer back onto its path."""
        self.loco = LocomotionPolicy(builtin_policy("ppo"), num_envs=num_envs, arm_mask=True)
        self.tracker = CommandTracker(num_envs, dt=CONTROL_DT,
                                      gains=TrackerGains(max_pos_boost=path_boost))

    def reset(self, ids: np.ndarray, ref_root_pose: np.ndarray) -> None:
        self.loco.reset(ids)
        self.tracker.reset(ids, heading=yaw_of(ref_root_pose[:, 3:7]))

    def reset_into(self, ids: np.ndarray, phase: np.ndarray, standing: np.ndarray,
                   prev_action: np.ndarray, ref_root_pose: np.ndarray) -> None:
        """Reset mid-reference: the gait phase and last action the demonstration's
        locomotion policy had just before this frame (``phase_track``), so the
        legs continue the reference's gait instead of restarting it."""
        self.reset(ids, ref_root_pose)
        last = (prev_action - self.loco.config.default_pose) / self.loco.config.action_scale
        self.loco.set_internal_state(ids, phase=phase, standing=standing, last_action=last)

    def phase_track(self, policy_command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The demonstration's gait phase per frame, replayed from its recorded
        policy commands."""
        return self.loco.phase_track(policy_command)

    def reset_along(self, ids: np.ndarray, tracks: list[tuple[np.ndarray, np.ndarray]],
                    actions: list[np.ndarray], motion_idx: np.ndarray, starts: np.ndarray,
                    ref_root_pose: np.ndarray) -> None:
        """``reset_into`` each env at frame ``starts`` of motion ``motion_idx``:
        ``tracks`` are the motions' ``phase_track``s, ``actions`` their recorded
        joint targets. Frame 0 starts standing, as the demonstration did."""
        phase = np.empty((len(ids), 2))
        standing = np.empty(len(ids), dtype=bool)
        prev = np.empty((len(ids), 29))
        for j, (m, t) in enumerate(zip(motion_idx, starts, strict=True)):
            ph, st = tracks[m]
            if t == 0:
                phase[j], standing[j] = (np.pi, np.pi), True
            else:
                phase[j], standing[j] = ph[t - 1], st[t - 1]
            prev[j] = actions[m][max(t - 1, 0)]
        self.reset_into(ids, phase, standing, prev, ref_root_pose)

    def targets(self, state: RobotState, root_pos: np.ndarray, ref: dict, ahead: dict, *,
                command_offset: np.ndarray | None = None) -> np.ndarray:
        """Joint targets (N, 29). ``ref``/``ahead``: reference frames now and
        LOOKAHEAD steps ahead (``root_pose``, ``command``, ``action``).
        ``command_offset`` (N, 3): added to the velocity command (forward m/s,
        lateral m/s, yaw rad/s) after the path tracker, before the policy's
        ranges clip it."""
        ref_xy_yaw = np.concatenate([ref["root_pose"][:, :2],
                                     yaw_of(ref["root_pose"][:, 3:7])[:, None]], axis=1)
        cmd = self.tracker.command(ahead["command"], state.root_quat, state.root_lin_vel,
                                   root_pos=root_pos, ref_pose=ref_xy_yaw)
        if command_offset is not None:
            cmd = cmd + command_offset
        self.loco.set_command(cmd)
        targets = self.loco.act(state)
        targets[:, ARMS] = ref["action"][:, ARMS]
        return targets
