"""Closing the loop around the locomotion policy's velocity command.

The pretrained policy under-tracks its forward command (about 0.39 m/s on a
0.5 m/s command with the default arms, measured in the rig) and drifts in
heading. ``CommandTracker`` turns a *desired* base velocity into the command
sent to the policy: an integral term on the filtered velocity error in the
heading frame, and a proportional term on the heading error against the
integrated desired yaw rate. Batched over envs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagen.sim.rotations import wrap_angle, yaw_of


@dataclass(frozen=True)
class TrackerGains:
    ki_lin: float = 1.5  # 1/s, on the velocity error (m/s)
    max_boost: float = 0.5  # m/s, bound on the integral correction
    filter_s: float = 0.5  # velocity low-pass time constant (s); the gait oscillates
    kp_yaw: float = 1.0  # 1/s, on the heading error (rad)
    max_yaw_boost: float = 0.5  # rad/s
    kp_pos: float = 1.0  # 1/s, on the position error against a reference path (m)
    ki_pos: float = 0.2  # 1/s², integral of that error (the policy's speed bias)
    max_pos_boost: float = 0.3  # m/s
    stand_deadband: float = 0.04  # m: standing, smaller position errors are left alone

    def __post_init__(self) -> None:
        for k in ("ki_lin", "max_boost", "filter_s", "kp_yaw", "max_yaw_boost", "kp_pos",
                  "ki_pos", "max_pos_boost", "stand_deadband"):
            if getattr(self, k) < 0:
                raise ValueError(f"TrackerGains.{k} must be >= 0, got {getattr(self, k)}")


class CommandTracker:
    def __init__(self, num_envs: int = 1, *, dt: float = 0.02, gains: TrackerGains | None = None):
        self.num_envs = num_envs
        self.dt = dt
        self.gains = gains or TrackerGains()
        self.reset()

    def reset(self, env_ids: np.ndarray | None = None, *, heading: np.ndarray | None = None):
        n = self.num_envs
        if env_ids is None:
            self.v_filt = np.zeros((n, 2))
            self.boost = np.zeros((n, 2))
            self.heading_ref = np.zeros(n) if heading is None else np.asarray(heading, float)
            self.initialized = np.zeros(n, dtype=bool)
        else:
            self.v_filt[env_ids] = 0.0
            self.boost[env_ids] = 0.0
            self.initialized[env_ids] = False
            if heading is not None:
                self.heading_ref[env_ids] = heading

    def command(
        self,
        desired: np.ndarray,
        root_quat: np.ndarray,
        root_lin_vel_world: np.ndarray,
        *,
        root_pos: np.ndarray | None = None,
        ref_pose: np.ndarray | None = None,
    ) -> np.ndarray:
        """desired (N, 3) = (vx, vy, yaw rate) in the heading frame -> policy command (N, 3).

        With ``ref_pose`` (N, 3: x, y, yaw, world) and ``root_pos`` the tracker
        also steers back onto a reference path, heading included."""
        g = self.gains
        n = self.num_envs
        if n == 1:
            return self._command_one(desired, root_quat, root_lin_vel_world,
                                     root_pos=root_pos, ref_pose=ref_pose)
        desired = np.asarray(desired, float)
        if desired.shape != (n, 3):
            desired = np.broadcast_to(desired, (n, 3))
        yaw = yaw_of(root_quat)
        if not self.initialized.all():
            first = ~self.initialized
            self.heading_ref[first] = yaw[first]
            self.initialized[:] = True
        # World xy into the heading frame: a planar rotation by -yaw (what
        # rotating by the inverse yaw quaternion does, without its 3-D work).
        c, s = np.cos(yaw), np.sin(yaw)

        def to_heading(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            out = np.empty((n, 2))
            out[:, 0] = c * x + s * y
            out[:, 1] = c * y - s * x
            return out

        v = np.asarray(root_lin_vel_world, float)
        v_head = to_heading(v[:, 0], v[:, 1])
        alpha = self.dt / max(g.filter_s, self.dt)
        self.v_filt += alpha * (v_head - self.v_filt)
        moving = np.hypot(desired[:, 0], desired[:, 1]) > 1e-3
        err = desired[:, :2] - self.v_filt
        boost = self.boost + g.ki_lin * err * self.dt
        np.clip(boost, -g.max_boost, g.max_boost, out=boost)
        boost[~moving] = 0.0
        self.boost = boost
        self.heading_ref = wrap_angle(self.heading_ref + desired[:, 2] * self.dt)
        still = ~moving & (np.abs(desired[:, 2]) < 1e-3)
        lin = desired[:, :2] + boost
        if ref_pose is not None:
            # Following a path: PI on the position error replaces the speed
            # integral (the policy over-walks slow commands and under-walks
            # fast ones, so the bias is not a constant gain).
            ref_pose = np.asarray(ref_pose, float)
            if ref_pose.shape != (n, 3):
                ref_pose = np.broadcast_to(ref_pose, (n, 3))
            self.heading_ref = ref_pose[:, 2].copy()
            if root_pos is not None:
                root_pos = np.asarray(root_pos)
                e_head = to_heading(ref_pose[:, 0] - root_pos[:, 0],
                                    ref_pose[:, 1] - root_pos[:, 1])
            else:
                e_head = np.zeros((n, 2))
            boost += g.ki_pos * e_head * self.dt
            np.clip(boost, -g.max_pos_boost, g.max_pos_boost, out=boost)
            small = np.hypot(e_head[:, 0], e_head[:, 1]) < g.stand_deadband
            boost[still & small] *= 0.9
            corr = g.kp_pos * e_head + boost
            np.clip(corr, -g.max_pos_boost, g.max_pos_boost, out=corr)
            lin = desired[:, :2] + corr
            # Standing, small errors are left alone: stepping to fix a
            # centimetre would make the feet shuffle.
            still &= small
        yaw_err = wrap_angle(self.heading_ref - yaw)
        out = np.empty((n, 3))
        out[:, :2] = lin
        out[:, 2] = desired[:, 2] + np.clip(g.kp_yaw * yaw_err, -g.max_yaw_boost,
                                            g.max_yaw_boost)
        out[still] = 0.0
        return out

    def _command_one(self, desired, root_quat, root_lin_vel_world, *, root_pos, ref_pose
                     ) -> np.ndarray:
        """``command`` for a single env in Python floats: the same law, term for
        term, at the per-step cost of one episode's loop (the batched path's
        few dozen array operations on one row cost about ten times as much)."""
        g = self.gains
        dx, dy, dyaw = (float(x) for x in np.ravel(desired)[:3])
        yaw = float(yaw_of(np.ravel(root_quat)[:4]))
        if not self.initialized[0]:
            self.heading_ref[0] = yaw
            self.initialized[0] = True
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = (float(v) for v in np.ravel(root_lin_vel_world)[:2])
        alpha = self.dt / max(g.filter_s, self.dt)
        f0, f1 = (float(v) for v in self.v_filt[0])
        f0 += alpha * ((c * vx + s * vy) - f0)
        f1 += alpha * ((c * vy - s * vx) - f1)
        self.v_filt[0] = f0, f1
        moving = math.hypot(dx, dy) > 1e-3
        b0, b1 = (float(v) for v in self.boost[0])
        if moving:
            b0 = _clip(b0 + g.ki_lin * (dx - f0) * self.dt, g.max_boost)
            b1 = _clip(b1 + g.ki_lin * (dy - f1) * self.dt, g.max_boost)
        else:
            b0 = b1 = 0.0
        heading_ref = float(wrap_angle(float(self.heading_ref[0]) + dyaw * self.dt))
        still = not moving and abs(dyaw) < 1e-3
        l0, l1 = dx + b0, dy + b1
        if ref_pose is not None:
            rx, ry, ryaw = (float(v) for v in np.ravel(ref_pose)[:3])
            heading_ref = ryaw
            e0 = e1 = 0.0
            if root_pos is not None:
                px, py = (float(v) for v in np.ravel(root_pos)[:2])
                ex, ey = rx - px, ry - py
                e0, e1 = c * ex + s * ey, c * ey - s * ex
            b0 = _clip(b0 + g.ki_pos * e0 * self.dt, g.max_pos_boost)
            b1 = _clip(b1 + g.ki_pos * e1 * self.dt, g.max_pos_boost)
            small = math.hypot(e0, e1) < g.stand_deadband
            if still and small:
                b0 *= 0.9
                b1 *= 0.9
            l0 = dx + _clip(g.kp_pos * e0 + b0, g.max_pos_boost)
            l1 = dy + _clip(g.kp_pos * e1 + b1, g.max_pos_boost)
            still = still and small
        self.boost[0] = b0, b1
        self.heading_ref[0] = heading_ref
        yaw_err = float(wrap_angle(heading_ref - yaw))
        if still:
            return np.zeros((1, 3))
        return np.array([[l0, l1, dyaw + _clip(g.kp_yaw * yaw_err, g.max_yaw_boost)]])


def _clip(v: float, bound: float) -> float:
    return -bound if v < -bound else bound if v > bound else v

