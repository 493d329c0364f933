"""Carry paths: segments (walk, turn, side-step, stand) and a seeded random generator.

A path becomes a reference trajectory of the robot's heading frame, sampled at
the control rate: desired velocity in the heading frame (vx, vy, yaw rate) with
bounded accelerations, and the pose (x, y, yaw) it integrates to from the start
pose. The command tracker closes the loop on that pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.demos.errors import DemoError

SEGMENT_TYPES = ("walk", "turn", "side", "stand")
# Ramps keep the commands smooth: the policy trips on velocity steps.
MAX_LIN_ACCEL = 0.5  # m/s²
MAX_YAW_ACCEL = 1.0  # rad/s²



class PathError(DemoError):
    """A path segment or generator range is invalid."""


@dataclass(frozen=True)
class Segment:
    type: str
    distance: float = 0.0  # m, walk (forward, negative = backward) and side (left +)
    speed: float = 0.4  # m/s, walk and side
    angle: float = 0.0  # rad, turn (left +)
    rate: float = 0.5  # rad/s, turn
    seconds: float = 1.0  # stand

    def __post_init__(self) -> None:
        if self.type not in SEGMENT_TYPES:
            raise PathError(
                f"unknown path segment type {self.type!r}; valid: {', '.join(SEGMENT_TYPES)}"
            )
        if self.type in ("walk", "side") and not 0.05 <= self.speed <= 1.0:
            raise PathError(f"{self.type} segment speed must be in [0.05, 1.0] m/s, got {self.speed}")
        if self.type == "turn" and not 0.05 <= self.rate <= 1.0:
            raise PathError(f"turn segment rate must be in [0.05, 1.0] rad/s, got {self.rate}")
        if self.type == "stand" and not self.seconds >= 0:
            raise PathError(f"stand segment seconds must be >= 0, got {self.seconds}")

    @property
    def duration(self) -> float:
        if self.type == "walk" or self.type == "side":
            return abs(self.distance) / self.speed
        if self.type == "turn":
            return abs(self.angle) / self.rate
        return self.seconds

    def velocity(self) -> np.ndarray:
        """Cruise velocity (vx, vy, yaw rate) in the heading frame."""
        if self.type == "walk":
            return np.array([np.sign(self.distance) * self.speed, 0.0, 0.0])
        if self.type == "side":
            return np.array([0.0, np.sign(self.distance) * self.speed, 0.0])
        if self.type == "turn":
            return np.array([0.0, 0.0, np.sign(self.angle) * self.rate])
        return np.zeros(3)

    def describe(self) -> str:
        if self.type == "walk":
            return f"walk {abs(self.distance):.1f} m {'forward' if self.distance >= 0 else 'back'}"
        if self.type == "side":
            return f"side-step {abs(self.distance):.1f} m {'left' if self.distance >= 0 else 'right'}"
        if self.type == "turn":
            return f"turn {'left' if self.angle >= 0 else 'right'} {np.degrees(abs(self.angle)):.0f}°"
        return f"stand {self.seconds:.1f} s"


@dataclass(frozen=True)
class RandomPathConfig:
    duration: tuple[float, float] = (60.0, 90.0)  # s of path, sampled per episode
    walk_distance: tuple[float, float] = (1.5, 4.0)
    walk_speed: tuple[float, float] = (0.3, 0.55)
    turn_angle_deg: tuple[float, float] = (30.0, 120.0)  # magnitude; the side is random
    turn_rate: tuple[float, float] = (0.3, 0.6)
    side_distance: tuple[float, float] = (0.2, 0.5)
    side_speed: tuple[float, float] = (0.15, 0.25)
    stand_seconds: tuple[float, float] = (0.5, 2.0)
    # Relative odds of each segment type after a walk.
    weights: tuple[float, float, float, float] = (0.45, 0.3, 0.1, 0.15)

    def __post_init__(self) -> None:
        for name in ("duration", "walk_distance", "walk_speed", "turn_angle_deg", "turn_rate",
                     "side_distance", "side_speed", "stand_seconds"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi):
                raise PathError(f"path.random.{name} must be [lo, hi] with 0 <= lo <= hi, "
                                f"got [{lo}, {hi}]")
        if len(self.weights) != 4 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise PathError("path.random.weights needs 4 non-negative odds (walk, turn, side, "
                            "stand) with a positive sum")


def random_segments(cfg: RandomPathConfig, rng: np.random.Generator) -> list[Segment]:
    target = rng.uniform(*cfg.duration)
    segs: list[Segment] = []
    total = 0.0
    while total < target:
        if not segs or segs[-1].type != "walk":
            kind = "walk"
        else:
            kind = rng.choice(SEGMENT_TYPES, p=np.asarray(cfg.weights) / sum(cfg.weights))
        if kind == "walk":
            s = Segment("walk", distance=rng.uniform(*cfg.walk_distance),
                        speed=rng.uniform(*cfg.walk_speed))
        elif kind == "turn":
            sign = rng.choice([-1.0, 1.0])
            s = Segment("turn", angle=sign * np.radians(rng.uniform(*cfg.turn_angle_deg)),
                        rate=rng.uniform(*cfg.turn_rate))
        elif kind == "side":
            sign = rng.choice([-1.0, 1.0])
            s = Segment("side", distance=sign * rng.uniform(*cfg.side_distance),
                        speed=rng.uniform(*cfg.side_speed))
        else:
            s = Segment("stand", seconds=rng.uniform(*cfg.stand_seconds))
        segs.append(s)
        total += s.duration + 1.0  # ramps add about a second per segment
    return segs


@dataclass
class Reference:
    """Heading-frame reference at the control rate."""

    t: np.ndarray  # (T,)
    velocity: np.ndarray  # (T, 3) desired vx, vy (heading frame), yaw rate
    pose: np.ndarray  # (T, 3) x, y, yaw (world)
    segment: np.ndarray  # (T,) index of the segment, -1 outside the path

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


def _ramp_to(v: np.ndarray, target: np.ndarray, dt: float) -> np.ndarray:
    step = np.array([MAX_LIN_ACCEL, MAX_LIN_ACCEL, MAX_YAW_ACCEL]) * dt
    return v + np.clip(target - v, -step, step)


def plan(segments: list[Segment], *, start: tuple[float, float, float], dt: float) -> Reference:
    """Integrate segments into a heading-frame reference.

    Each segment cruises until its distance/angle is covered, with a ramp down
    to rest at its end, so every segment ends exactly where it says.
    """
    x, y, yaw = start
    ts, vels, poses, segidx = [], [], [], []
    t = 0.0
    v = np.zeros(3)
    for k, seg in enumerate(segments):
        goal = seg.velocity()
        if seg.type == "stand":
            n = int(round(seg.seconds / dt))
            for _ in range(n):
                ts.append(t), vels.append(np.zeros(3)), poses.append((x, y, yaw)), segidx.append(k)
                t += dt
            continue
        axis = {"walk": 0, "side": 1, "turn": 2}[seg.type]
        amount = abs(seg.distance) if seg.type != "turn" else abs(seg.angle)
        accel = MAX_YAW_ACCEL if axis == 2 else MAX_LIN_ACCEL
        done = 0.0
        v = np.zeros(3)
        while done < amount - 1e-9:
            speed = abs(v[axis])
            remaining = amount - done
            # Brake when the stopping distance reaches what is left.
            if speed**2 / (2 * accel) >= remaining - speed * dt:
                target = np.zeros(3)
                target[axis] = np.sign(goal[axis]) * max(np.sqrt(2 * accel * remaining) - accel * dt,
                                                         0.05 * abs(goal[axis]))
                v = _ramp_to(v, target, dt)
            else:
                v = _ramp_to(v, goal, dt)
            inc = min(abs(v[axis]) * dt, remaining)
            done += inc
            vv = np.zeros(3)
            vv[axis] = np.sign(goal[axis]) * inc / dt
            c, s = np.cos(yaw), np.sin(yaw)
            x += (c * vv[0] - s * vv[1]) * dt
            y += (s * vv[0] + c * vv[1]) * dt
            yaw += vv[2] * dt
            ts.append(t), vels.append(vv), poses.append((x, y, yaw)), segidx.append(k)
            t += dt
    if not ts:
        return Reference(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=int))
    return Reference(np.asarray(ts), np.asarray(vels), np.asarray(poses),
                     np.asarray(segidx, dtype=int))


def describe(segments: list[Segment]) -> str:
    return ", ".join(s.describe() for s in segments if s.type != "stand") or "stand"


def approach(start: tuple[float, float, float], goal: tuple[float, float, float], *,
             speed: float, dt: float, yaw_rate: float = 0.3) -> Reference:
    """A reference from the measured pose ``start`` to ``goal`` (x, y, yaw, world):
    position and heading on one minimum-jerk profile, so the robot side-steps and
    turns as it walks and arrives at rest; ``speed`` and ``yaw_rate`` bound the
    mean rates."""
    p0, p1 = np.asarray(start, float), np.asarray(goal, float)
    delta = p1 - p0
    delta[2] = (delta[2] + np.pi) % (2 * np.pi) - np.pi
    dist = float(np.linalg.norm(delta[:2]))
    duration = max(dist / speed, abs(delta[2]) / yaw_rate, 1.0)
    n = max(int(np.ceil(duration / dt)), 2)
    tau = np.arange(1, n + 1) / n
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / (n * dt)
    pose = p0 + s[:, None] * delta
    vw = ds[:, None] * delta  # world-frame rates
    c, sn = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    vel = np.stack([c * vw[:, 0] + sn * vw[:, 1], -sn * vw[:, 0] + c * vw[:, 1], vw[:, 2]], 1)
    return Reference(np.arange(n) * dt, vel, pose, np.zeros(n, dtype=int))


def reanchor(pose: np.ndarray, planned: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Poses (N, 3) moved rigidly so that the pose ``planned`` lands on ``measured``."""
    dyaw = float(measured[2] - planned[2])
    c, s = np.cos(dyaw), np.sin(dyaw)
    rel = pose[:, :2] - planned[:2]
    out = pose.copy()
    out[:, 0] = measured[0] + c * rel[:, 0] - s * rel[:, 1]
    out[:, 1] = measured[1] + s * rel[:, 0] + c * rel[:, 1]
    out[:, 2] = pose[:, 2] + dyaw
    return out
