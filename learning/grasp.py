"""A grasp with limited strength: the hand welds release above a grip force/torque.

The wrench a hand must hold is the weld's constraint force on the object,
taken as generalized force on the object's free joint (Jᵀλ, so the weld's
internal scaling of its rotation rows does not enter) and moved to the grip
point: the object's grasp site, where the palm closes around the tube. (The
weld's own rows give the torque about the object's origin, and twice it; a
grip cannot feel either.)

Defaults are an engineering estimate for a G1-class dexterous hand (Unitree
Dex3-1 / Inspire RH56 class: fingertip forces of order 10 N, five to seven
actuated joints). A power grasp squeezing a scaffold tube with about 60 N of
normal force and a rubber-on-steel friction coefficient of about 0.8 holds
≈ 2·µ·N ≈ 100 N of pull before slipping. Torque at the palm is resisted by
that squeeze acting across the hand, whose fingers and palm span about
0.1 m around and along a 48 mm tube: ≈ 100 N × 0.05 m = 5 N·m. Above either
limit, for longer than an impact, the hand lets go: the weld is switched off
and the object is free to drop.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class GripStrength:
    force: float = 100.0  # N, per hand
    torque: float = 5.0  # N·m, per hand, about the grip point (the palm)
    # Impacts at footfall spike the constraint force for a few milliseconds;
    # the grip slips only if the overload lasts this many checks (two per
    # control step, 10 ms apart).
    hold_steps: int = 2

    def __post_init__(self) -> None:
        if not (self.force > 0 and self.torque > 0 and self.hold_steps >= 1):
            raise ValueError(f"GripStrength needs force > 0, torque > 0 and hold_steps >= 1, "
                             f"got {self}")


def weld_wrench(model: mujoco.MjModel, data: mujoco.MjData, eq_id: int,
                about: np.ndarray | None = None) -> tuple[float, float]:
    """(force N, torque N·m) the weld ``eq_id`` applies to its second body, a free
    body, with the torque taken about the world point ``about`` (default: that
    body's origin). Zero when the weld is inactive."""
    rows = np.nonzero((data.efc_type[:data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
                      & (data.efc_id[:data.nefc] == eq_id))[0]
    if len(rows) < 6:
        return 0.0, 0.0
    lam = np.zeros(data.nefc)
    lam[rows] = data.efc_force[rows]
    qfrc = np.zeros(model.nv)
    mujoco.mj_mulJacTVec(model, data, qfrc, lam)
    body = int(model.eq_obj2id[eq_id])
    if model.body_jntnum[body] != 1 or (
            model.jnt_type[model.body_jntadr[body]] != mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError(f"weld {eq_id}: its second body {model.body(body).name!r} must be "
                         "a free body (the held object)")
    dof = int(model.jnt_dofadr[model.body_jntadr[body]])
    force = qfrc[dof:dof + 3]
    torque = data.xmat[body].reshape(3, 3) @ qfrc[dof + 3:dof + 6]  # local -> world
    if about is not None:
        torque = torque + np.cross(data.xpos[body] - np.asarray(about), force)
    return float(np.linalg.norm(force)), float(np.linalg.norm(torque))


class GraspMonitor:
    """Tracks overload per hand and releases welds that exceed the grip.

    ``grip_sites`` (one site id per weld) are the grip points torque is taken
    about; without them, the held body's origin."""

    def __init__(self, weld_ids: np.ndarray, strength: GripStrength | None = None, *,
                 grip_sites: np.ndarray | None = None) -> None:
        self.weld_ids = np.asarray(weld_ids)
        if grip_sites is not None and len(grip_sites) != len(self.weld_ids):
            raise ValueError(f"{len(self.weld_ids)} welds need as many grip sites, "
                             f"got {len(grip_sites)}")
        self.grip_sites = None if grip_sites is None else np.asarray(grip_sites)
        self.strength = strength or GripStrength()
        self.over = np.zeros(len(self.weld_ids), dtype=int)
        self.peak = np.zeros((len(self.weld_ids), 2))
        self.last_release: tuple[int, float, float] | None = None

    def reset(self) -> None:
        self.over[:] = 0
        self.peak[:] = 0

    def wrench(self, model: mujoco.MjModel, data: mujoco.MjData, i: int) -> tuple[float, float]:
        about = None if self.grip_sites is None else data.site_xpos[self.grip_sites[i]]
        return weld_wrench(model, data, int(self.weld_ids[i]), about)

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """After a physics step: release overloaded welds. True if any hand let go now."""
        released = False
        s = self.strength
        for i, eq in enumerate(self.weld_ids):
            if not data.eq_active[eq]:
                continue
            f, t = self.wrench(model, data, i)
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
