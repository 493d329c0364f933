"""Closed-loop alignment: small corrective steps until a point the robot carries
(its hands, or the object in them) stands within a few centimetres of a goal.

The locomotion policy has no position input and its small-command response is
biased: commanded 0.05-0.15 m/s it drifts about 0.07 m/s forward and 0.05 m/s
to the right, and when the command drops to zero it takes a stopping step that
moves the pelvis a further 1-10 cm, depending on the gait phase at which it
stops: 1-2 cm when the left foot's phase (mod π) lies in 0.7-1.45 rad, 5-10 cm
elsewhere (measured on flat ground, carry arms, 0.05 m/s). So the aligner
steps under a PID law (the integral absorbs the bias, the rate term the
policy's quarter-second lag), stops near the goal only inside that phase
window, lets the robot settle, and judges only the settled error: if the
stopping step threw it out of tolerance, it steps again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.demos.errors import DemoError


@dataclass(frozen=True)
class AlignConfig:
    stop_tol: float = 0.03  # m: stepping stops once the error is below this
    stop_yaw: float = np.radians(3.0)
    accept_tol: float = 0.05  # m: a settled error below this is converged
    accept_yaw: float = np.radians(6.0)
    kp: float = 1.0  # 1/s on the error (m)
    ki: float = 0.3  # 1/s² on its integral
    max_bias: float = 0.15  # m/s: bound on the integral's share of the command
    kd: float = 0.5  # s, on the error's rate: the policy answers a command late
    filter_s: float = 0.2  # s: low-pass on the error; the pelvis sways ±5 cm a step
    kp_yaw: float = 1.5  # 1/s on the heading error (rad)
    max_speed: float = 0.15  # m/s
    max_yaw_rate: float = 0.4  # rad/s
    settle_s: float = 0.8  # s of zero command before the error is judged
    timeout_s: float = 20.0  # s before the alignment is given up
    # Left-foot gait phase (rad, mod π) at which a stop costs the least step.
    stop_window: tuple[float, float] = (0.7, 1.45)

    def __post_init__(self) -> None:
        for k in ("stop_tol", "accept_tol", "kp", "ki", "kd", "max_bias", "filter_s", "kp_yaw",
                  "max_speed", "max_yaw_rate", "settle_s", "timeout_s"):
            if not getattr(self, k) > 0:
                raise DemoError(f"AlignConfig.{k} must be > 0, got {getattr(self, k)}")
        if self.stop_tol > self.accept_tol:
            raise DemoError(f"AlignConfig.stop_tol ({self.stop_tol}) must not exceed "
                            f"accept_tol ({self.accept_tol})")


def heading_error(offset_world: np.ndarray, yaw: float) -> np.ndarray:
    """A world-frame horizontal offset (2,) in the heading frame of ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * offset_world[0] + s * offset_world[1],
                     -s * offset_world[0] + c * offset_world[1]])


class Aligner:
    """One alignment: call :meth:`step` every control step with the current error.

    ``error`` is where the carried point must still move, in the robot's heading
    frame (m, (2,)); ``yaw_error`` the heading it must still turn (rad). The
    answer is the velocity command (vx, vy, yaw rate) and the state: ``"moving"``,
    ``"settling"``, ``"done"`` or ``"timeout"``."""

    def __init__(self, config: AlignConfig | None = None, *, dt: float) -> None:
        self.cfg = config or AlignConfig()
        self.dt = dt
        self.steps = 0
        self.integral = np.zeros(2)
        self.filtered: np.ndarray | None = None
        self.rate = np.zeros(2)
        self.settled_steps = 0
        self.moving = True
        self.stops = 0  # how many times the robot stopped to be judged

    @property
    def elapsed(self) -> float:
        return self.steps * self.dt

    def step(self, error: np.ndarray, yaw_error: float, *,
             gait_phase: float | None = None) -> tuple[np.ndarray, str]:
        """``gait_phase`` is the left foot's phase of the locomotion policy while it
        steps (None while it stands); with it, stops fall in the phase window
        where the stopping step is small."""
        c = self.cfg
        self.steps += 1
        error = np.asarray(error, float)
        dist = float(np.linalg.norm(error))
        if self.filtered is None:
            self.filtered = error.copy()
        prev = self.filtered.copy()
        a = min(self.dt / c.filter_s, 1.0)
        self.filtered += a * (error - self.filtered)
        self.rate += a * ((self.filtered - prev) / self.dt - self.rate)
        if self.elapsed > c.timeout_s:
            return np.zeros(3), "timeout"
        if self.moving:
            e = self.filtered
            in_window = gait_phase is None or \
                c.stop_window[0] <= float(np.mod(gait_phase, np.pi)) <= c.stop_window[1]
            # The raw error: in the window the pelvis stops about where it is.
            if dist < c.stop_tol and abs(yaw_error) < c.stop_yaw and in_window:
                self.moving = False
                self.settled_steps = 0
                self.stops += 1
            else:
                self.integral = np.clip(self.integral + e * self.dt,
                                        -c.max_bias / c.ki, c.max_bias / c.ki)
                v = c.kp * e + c.kd * self.rate + c.ki * self.integral
                speed = float(np.linalg.norm(v))
                if speed > c.max_speed:
                    v *= c.max_speed / speed
                w = float(np.clip(c.kp_yaw * yaw_error, -c.max_yaw_rate, c.max_yaw_rate))
                return np.array([v[0], v[1], w]), "moving"
        self.settled_steps += 1
        if self.settled_steps * self.dt < c.settle_s:
            return np.zeros(3), "settling"
        if dist <= c.accept_tol and abs(yaw_error) <= c.accept_yaw:
            return np.zeros(3), "done"
        # The stopping step threw it out: step again (the integral is kept,
        # it holds the policy's bias).
        self.moving = True
        return np.zeros(3), "settling"
