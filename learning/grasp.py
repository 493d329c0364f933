"""A grasp with limited strength: the hand welds release above a grip force/torque.

Defaults are an engineering estimate for a G1-class dexterous hand (Unitree
Dex3-1 / Inspire RH56 class: fingertip forces of order 10 N, five to seven
actuated joints). A power grasp squeezing a scaffold tube with about 60 N of
normal force and a rubber-on-steel friction coefficient of about 0.8 holds
≈ 2·µ·N ≈ 100 N before slipping. The weld's torque is measured about the
wrist-link origin, about 0.1 m behind the palm, so it includes the lever of
the grasp force (100 N × 0.1 m); 10 N·m is the resulting limit. Above either,
the hand lets go: the weld is switched off and the object is free to drop.
Measured on the default scaffold frame held in the carry pose by the base
alone: per-hand torque p50/p95 ≈ 1.7/3.3 N·m at 1 kg and 5/8 N·m at 3 kg.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class GripStrength:
    force: float = 100.0  # N, per hand
    torque: float = 10.0  # N·m, per hand, about the wrist link
    # Impacts at footfall spike the constraint force for a few milliseconds;
    # the grip slips only if the overload lasts this many checks (two per
    # control step, 10 ms apart).
    hold_steps: int = 2

    def __post_init__(self) -> None:
        if not (self.force > 0 and self.torque > 0 and self.hold_steps >= 1):
            raise ValueError(f"GripStrength needs force > 0, torque > 0 and hold_steps >= 1, "
                             f"got {self}")


def weld_wrench(model: mujoco.MjModel, data: mujoco.MjData, eq_id: int) -> tuple[float, float]:
    """(force N, torque N·m) the weld ``eq_id`` transmits now (0 when inactive)."""
    rows = np.nonzero((data.efc_type[:data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
                      & (data.efc_id[:data.nefc] == eq_id))[0]
    if len(rows) < 6:
        return 0.0, 0.0
    f = data.efc_force[rows]
    return float(np.linalg.norm(f[:3])), float(np.linalg.norm(f[3:6]))


class GraspMonitor:
    """Tracks overload per hand and releases welds that exceed the grip."""

    def __init__(self, weld_ids: np.ndarray, strength: GripStrength | None = None) -> None:
        self.weld_ids = np.asarray(weld_ids)
        self.strength = strength or GripStrength()
        self.over = np.zeros(len(self.weld_ids), dtype=int)
        self.peak = np.zeros((len(self.weld_ids), 2))
        self.last_release: tuple[int, float, float] | None = None

    def reset(self) -> None:
        self.over[:] = 0
        self.peak[:] = 0

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """After a physics step: release overloaded welds. True if any hand let go now."""
        released = False
        s = self.strength
        for i, eq in enumerate(self.weld_ids):
            if not data.eq_active[eq]:
                continue
            f, t = weld_wrench(model, data, int(eq))
            self.peak[i] = np.maximum(self.peak[i], (f, t))
            if f > s.force or t > s.torque:
                self.over[i] += 1
            else:
                self.over[i] = 0
            if self.over[i] >= s.hold_steps:
                data.eq_active[eq] = 0
                self.last_release = (i, f, t)
                released = True
        return released
