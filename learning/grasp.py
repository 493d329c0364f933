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
that squeeze acting over the grip's length along and around a 48 mm tube
(fingers and palm span about 0.1 m): ≈ 100 N × 0.1 m = 10 N·m. Above either
limit, for longer than an impact, the hand lets go: the weld is switched off
and the object is free to drop.

Measured on the default scaffold frame, the base alone (Stage-2 tracker, zero
residual, held-out references, no randomization): per-hand palm torque
p50/p95/p99 1.1/2.0/2.5 N·m at 1 kg, 2.5/4.3/5.0 at 3 kg, 4.5/7.2/7.4 at
5 kg; force p95 11, 25, 42 N. Arm jitter adds internal wrenches on top (two
hands welded to one rigid object): residual exploration at std 0.3 released
0.4–0.9 kg frames at 5 N·m, which is why the limit is not set lower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class GripStrength:
    force: float = 100.0  # N, per hand
    torque: float = 10.0  # N·m, per hand, about the grip point (the palm)
    # Impacts at footfall spike the constraint force for a few milliseconds;
    # the grip slips only if the overload lasts this many checks (two per
    # control step, 10 ms apart).
    hold_steps: int = 2

    def __post_init__(self) -> None:
        if not (self.force > 0 and self.torque > 0 and self.hold_steps >= 1):
            raise ValueError(f"GripStrength needs force > 0, torque > 0 and hold_steps >= 1, "
                             f"got {self}")


# Cyclic index rolls: (a × b)_i = a_{i+1} b_{i+2} − a_{i+2} b_{i+1}.
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def free_dof(model: mujoco.MjModel, body: int) -> int:
    if model.body_jntnum[body] != 1 or (
            model.jnt_type[model.body_jntadr[body]] != mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError(f"a weld's second body {model.body(body).name!r} must be a free "
                         "body (the held object)")
    return int(model.jnt_dofadr[model.body_jntadr[body]])


class WeldWrenches:
    """The wrenches of welds ``eq_ids`` on their second bodies, each a free body
    (the held object), read from one ``MjData`` after a physics step.

    The bodies and their degrees of freedom are looked up once, as the grip
    checks read them twice a control step for every world. Only the model's
    structure is read (sizes, equality objects, joints), never a randomized
    field, so one reader serves every world of a scene."""

    def __init__(self, model: mujoco.MjModel, eq_ids: np.ndarray) -> None:
        self.eq_ids = np.asarray(eq_ids, dtype=int).ravel()
        self.bodies = np.array([int(model.eq_obj2id[eq]) for eq in self.eq_ids], dtype=int)
        self.dofs = np.array([free_dof(model, b) for b in self.bodies], dtype=int)
        # Each weld's six Jacobian columns (its body's free dofs), for one gather.
        self._cols = self.dofs[:, None] + np.arange(6)
        # Both hands hold one object: one column slice and one rotation serve all.
        self._shared = len(set(self.bodies.tolist())) == 1
        self.model = model
        self.nv = model.nv
        self.dense = not mujoco.mj_isSparse(model)
        # When these welds are the model's equality constraints, in order, the
        # equality rows are exactly the active welds' six each, in weld order:
        # ``held_magnitudes`` then needs no row lookup.
        self._rows_known = (self.dense and self._shared
                            and np.array_equal(self.eq_ids, np.arange(model.neq))
                            and bool(np.all(model.eq_type == mujoco.mjtEq.mjEQ_WELD)))

    def vectors(self, data: mujoco.MjData, about: np.ndarray | None = None) -> np.ndarray:
        """(k, 6): force (N, world) and torque (N·m, world) each weld applies to
        its second body, the torque taken about the world points ``about`` (k, 3)
        (default: that body's origin). Zero for inactive welds.

        Reads the equality rows (MuJoCo puts them first) and the objects' six
        Jacobian columns only, all welds at once (an inactive weld has no rows, so
        its wrench is zero): the grip checks call this twice
        a control step for every world, so its numpy calls are counted."""
        k = len(self.eq_ids)
        ne, nv = data.ne, self.nv
        if ne == 0:
            return np.zeros((k, 6))
        # (k, ne): each weld's multipliers on its own rows, zero elsewhere.
        lam = np.where(data.efc_id[:ne] == self.eq_ids[:, None], data.efc_force[:ne], 0.0)
        if self.dense and self._shared:
            d0 = self.dofs[0]
            w = lam @ data.efc_J[:ne * nv].reshape(ne, nv)[:, d0:d0 + 6]
        elif self.dense:
            J = data.efc_J[:ne * nv].reshape(ne, nv)
            w = np.einsum("kn,nkj->kj", lam, J[:, self._cols])
        else:
            w = np.empty((k, 6))
            for i in range(k):
                full = np.zeros(data.nefc)
                full[:ne] = lam[i]
                q = np.zeros(nv)
                mujoco.mj_mulJacTVec(self.model, data, q, full)
                w[i] = q[self._cols[i]]
        f = w[:, :3]
        if self._shared:
            b = self.bodies[0]
            t = w[:, 3:] @ data.xmat[b].reshape(3, 3).T
            r = None if about is None else data.xpos[b] - about
        else:
            t = np.einsum("kij,kj->ki", data.xmat[self.bodies].reshape(k, 3, 3), w[:, 3:])
            r = None if about is None else data.xpos[self.bodies] - about
        if r is not None:
            # r × f by index rolls: numpy's cross costs more than the rest here.
            t += r[:, _NEXT] * f[:, _PREV] - r[:, _PREV] * f[:, _NEXT]
        return np.concatenate([f, t], axis=1)

    def magnitudes(self, data: mujoco.MjData, about: np.ndarray | None = None) -> np.ndarray:
        """(k, 2): the magnitudes of ``vectors`` (force N, torque N·m)."""
        w = self.vectors(data, about).reshape(-1, 2, 3)
        return np.sqrt(np.einsum("kij,kij->ki", w, w))

    def held_magnitudes(self, data: mujoco.MjData, about_sites: np.ndarray,
                        holding: list[bool]) -> list[tuple[float, float]]:
        """``magnitudes`` about the sites ``about_sites`` as Python floats, one
        (force, torque) per weld, given which welds are active (``holding``, as
        ``data.eq_active`` says): (0, 0) for the others.

        The grip check runs this on the simulation threads twice a control step
        for every world, holding the GIL the other threads' ``mj_step`` waits
        for; one small matrix product and scalar arithmetic take a third of the
        time of ``magnitudes``' array calls on two hands."""
        if not self._rows_known:
            return [tuple(row) for row in self.magnitudes(data, data.site_xpos[about_sites])
                    .tolist()]
        ne, nv, d0, b = data.ne, self.nv, int(self.dofs[0]), int(self.bodies[0])
        n = ne // 6
        if n == 0:
            return [(0.0, 0.0)] * len(holding)
        jac = data.efc_J[:ne * nv].reshape(n, 6, nv)[:, :, d0:d0 + 6]
        w = (data.efc_force[:ne].reshape(n, 1, 6) @ jac).reshape(n, 6).tolist()
        r = data.xmat[b].tolist()
        ox, oy, oz = data.xpos[b].tolist()
        sites = data.site_xpos[about_sites].tolist()
        out: list[tuple[float, float]] = []
        row = 0
        for h, on in enumerate(holding):
            if not on:
                out.append((0.0, 0.0))
                continue
            fx, fy, fz, a, b_, c = w[row]
            row += 1
            # The body-frame torque in world axes, then moved to the grip point.
            tx = r[0] * a + r[1] * b_ + r[2] * c
            ty = r[3] * a + r[4] * b_ + r[5] * c
            tz = r[6] * a + r[7] * b_ + r[8] * c
            rx, ry, rz = ox - sites[h][0], oy - sites[h][1], oz - sites[h][2]
            tx += ry * fz - rz * fy
            ty += rz * fx - rx * fz
            tz += rx * fy - ry * fx
            out.append((math.sqrt(fx * fx + fy * fy + fz * fz),
                        math.sqrt(tx * tx + ty * ty + tz * tz)))
        return out


def weld_wrenches(model: mujoco.MjModel, data: mujoco.MjData, eq_ids: np.ndarray,
                  about: np.ndarray | None = None) -> np.ndarray:
    """(k, 2): ``WeldWrenches.magnitudes`` of welds ``eq_ids`` (force N, torque N·m)."""
    return WeldWrenches(model, eq_ids).magnitudes(data, about)


def grip_check(wrench: np.ndarray, active: np.ndarray, over: np.ndarray,
               strength: GripStrength) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One check of the wrenches hands hold against their grip, batched.

    ``wrench`` (..., hands, 2): force and torque per hand; ``active`` (..., hands):
    hands that hold and are checked now; ``over``: consecutive overloaded checks
    so far. Returns (``over`` updated, each checked hand's load, the hands that
    let go now). The load is the larger of the force and torque ratios to the
    strength (1: the grip slips); a hand lets go after ``hold_steps`` overloaded
    checks in a row. Hands not checked keep their count and have load 0."""
    f, t = wrench[..., 0], wrench[..., 1]
    load = np.where(active, np.maximum(f / strength.force, t / strength.torque), 0.0)
    exceeded = (f > strength.force) | (t > strength.torque)
    over = np.where(active, np.where(exceeded, over + 1, 0), over)
    return over, load, active & (over >= strength.hold_steps)


def grip_check_world(wrench: list[tuple[float, float]], holding: list[bool], over: np.ndarray,
                     load: np.ndarray, strength: GripStrength) -> list[int]:
    """``grip_check`` of one world's hands in scalars, updating ``over`` and the
    running maximum ``load`` in place; returns the hands that let go now.

    The native backend runs it on the simulation threads under the GIL, where
    each numpy call on two hands costs more than the arithmetic."""
    let_go = []
    for h, on in enumerate(holding):
        if not on:
            continue
        f, t = wrench[h]
        load[h] = max(load[h], f / strength.force, t / strength.torque)
        over[h] = over[h] + 1 if (f > strength.force or t > strength.torque) else 0
        if over[h] >= strength.hold_steps:
            let_go.append(h)
    return let_go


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
        # Largest wrench-to-strength ratio per hand since ``begin_step``.
        self.load = np.zeros(len(self.weld_ids))
        self.last_release: tuple[int, float, float] | None = None

    def reset(self) -> None:
        self.over[:] = 0
        self.peak[:] = 0
        self.load[:] = 0

    def begin_step(self) -> None:
        """Start a control step's ``load`` afresh."""
        self.load[:] = 0

    def wrenches(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """(hands, 2): force and torque each hand holds now."""
        about = None if self.grip_sites is None else data.site_xpos[self.grip_sites]
        return weld_wrenches(model, data, self.weld_ids, about)

    def wrench(self, model: mujoco.MjModel, data: mujoco.MjData, i: int) -> tuple[float, float]:
        f, t = self.wrenches(model, data)[i]
        return float(f), float(t)

    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """After a physics step: release overloaded welds. True if any hand let go now."""
        w = self.wrenches(model, data)
        active = data.eq_active[self.weld_ids].astype(bool)
        self.peak = np.where(active[:, None], np.maximum(self.peak, w), self.peak)
        self.over, load, let_go = grip_check(w, active, self.over, self.strength)
        self.load = np.maximum(self.load, load)
        for i in np.nonzero(let_go)[0]:
            data.eq_active[self.weld_ids[i]] = 0
            self.last_release = (int(i), float(w[i, 0]), float(w[i, 1]))
        return bool(let_go.any())
