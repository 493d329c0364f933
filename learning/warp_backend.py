"""MuJoCo Warp backend: every world stepped in one batched device call.

``WarpBackend`` implements ``learning.sim_backend.SimBackend`` on MuJoCo Warp
(``mujoco_warp``), for GPUs. On CUDA the substep loop is captured once per
substep count into a CUDA graph, so a control step is one graph launch instead
of hundreds of kernel launches. Warp's CPU device runs the same kernels (one
thread, no graphs); it exists so the parity test can run without a GPU.

It covers the carry scene's needs as well: the arms' bias feed-forward
(``bias_dofs``), stale kinematics (``refresh=False``), equality constraints
switched per world (``Data.eq_active`` has a world axis) and the welds' wrench
from the constraint rows, which MuJoCo Warp keeps per world
(``efc.type/id/force/J``, sparse rows for models of more than 32 dofs).

Differences from ``NativeBackend`` that callers may notice:

- Warp computes in float32 (native MuJoCo in float64); trajectories agree to
  float32 round-off amplified by contact dynamics (see the parity tests).
- Domain randomization writes per-world copies of the ``RANDOMIZABLE_FIELDS``
  and ``CARRY_FIELDS`` (``put_model`` with a leading world dimension of
  ``num_envs``); derived model quantities (e.g. ``body_subtreemass``) are not
  recomputed, as in native.
- ``reset`` and ``forward`` run Warp's forward pass on all worlds (it has no
  per-world one), then put back the other worlds' body poses, velocities,
  bias and actuator forces (``KEPT_FIELDS``), so their state and next step
  are as if nothing had run. Not put back: the contact list, shared by all
  worlds, and the constraint rows, so after a ``reset`` or ``forward`` the
  other worlds' ``contact`` and ``weld_wrenches`` are from the current instant
  rather than from the last physics step (the carry env reads wrenches right
  after stepping only).
"""

from __future__ import annotations

import gc
import logging
from typing import Any

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

# Not re-exported by mujoco_warp's public API.
from mujoco_warp._src.types import ConstraintType, ContactType, OverflowType

from learning.grasp import free_dof
from learning.sim_backend import (
    CARRY_FIELDS,
    RANDOMIZABLE_FIELDS,
    BackendError,
    SimState,
    body_velocities,
)

log = logging.getLogger(__name__)

# Contact/constraint capacities. Warp preallocates them; contacts beyond
# nconmax * num_envs (shared by all worlds) or constraint rows beyond njmax (per
# world) are dropped, which changes the physics, so the defaults are well above
# what a fallen G1 produces (mjlab's G1 tasks use 70 / 300) and overflows are logged.
DEFAULT_NCONMAX = 128
DEFAULT_NJMAX = 512
MODEL_FIELDS = RANDOMIZABLE_FIELDS + CARRY_FIELDS
# Data a forward pass of all worlds rewrites that the worlds not asked for must
# keep: what ``state`` and the bias feed-forward read, and the poses
# ``weld_wrenches`` moves the torque with.
KEPT_FIELDS = ("xpos", "xquat", "xmat", "site_xpos", "cvel", "subtree_com", "actuator_force",
               "qfrc_bias")


@wp.kernel
def _scatter_rows(ids: wp.array(dtype=wp.int32), row: int, src: wp.array(dtype=Any),
                  dst: wp.array(dtype=Any)):
    """dst[ids[i] * row + k] = src[i * row + k]: write whole world rows of a flat array."""
    t = wp.tid()
    i = t // row
    dst[ids[i] * row + (t - i * row)] = src[t]


@wp.kernel
def _restore_rows(changed: wp.array(dtype=bool), row: int, saved: wp.array(dtype=Any),
                  dst: wp.array(dtype=Any)):
    """dst = saved in the world rows not ``changed``, of flat per-world arrays."""
    t = wp.tid()
    if not changed[t // row]:
        dst[t] = saved[t]


@wp.kernel
def _bias_feedforward(dofs: wp.array(dtype=wp.int32), bias: wp.array2d(dtype=wp.float32),
                      applied: wp.array2d(dtype=wp.float32)):
    w, i = wp.tid()
    applied[w, dofs[i]] = bias[w, dofs[i]]


@wp.kernel
def _weld_wrench(eq_ids: wp.array(dtype=wp.int32), bodies: wp.array(dtype=wp.int32),
                 dofs: wp.array(dtype=wp.int32), sites: wp.array(dtype=wp.int32),
                 equality: int, sparse: int, njmax: int, nefc: wp.array(dtype=wp.int32),
                 efc_type: wp.array2d(dtype=wp.int32), efc_id: wp.array2d(dtype=wp.int32),
                 efc_force: wp.array2d(dtype=wp.float32), efc_J: wp.array3d(dtype=wp.float32),
                 rownnz: wp.array2d(dtype=wp.int32), rowadr: wp.array2d(dtype=wp.int32),
                 colind: wp.array3d(dtype=wp.int32), xpos: wp.array2d(dtype=wp.vec3),
                 xmat: wp.array2d(dtype=wp.mat33), site_xpos: wp.array2d(dtype=wp.vec3),
                 out: wp.array3d(dtype=wp.float32)):
    """out[w, i] = (force, torque about site i), world frame, that weld i applies
    to its second body (a free body): Jᵀλ of the weld's rows on that body's six
    dofs (translation world-frame, rotation body-frame), as ``WeldWrenches.vectors``."""
    w, i = wp.tid()
    eq = eq_ids[i]
    dof = dofs[i]
    g = wp.spatial_vector()  # generalized force on the free joint's six dofs
    for r in range(wp.min(nefc[w], njmax)):
        if efc_type[w, r] == equality and efc_id[w, r] == eq:
            lam = efc_force[w, r]
            if sparse:
                adr = rowadr[w, r]
                for j in range(rownnz[w, r]):
                    c = colind[w, 0, adr + j] - dof
                    if c >= 0 and c < 6:
                        g[c] = g[c] + efc_J[w, 0, adr + j] * lam
            else:
                for c in range(6):
                    g[c] = g[c] + efc_J[w, r, dof + c] * lam
    body = bodies[i]
    f = wp.vec3(g[0], g[1], g[2])
    t = xmat[w, body] @ wp.vec3(g[3], g[4], g[5]) + wp.cross(xpos[w, body] - site_xpos[w, sites[i]], f)
    for c in range(3):
        out[w, i, c] = f[c]
        out[w, i, 3 + c] = t[c]


class WarpBackend:
    """All worlds in one MuJoCo Warp ``Data`` with ``nworld = num_envs``."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, *, bodies: np.ndarray,
                 contact_bodies: np.ndarray, device: str = "cuda", root_body: int = 1,
                 bias_dofs: np.ndarray | None = None, refresh: bool = True,
                 nconmax: int = DEFAULT_NCONMAX, njmax: int = DEFAULT_NJMAX) -> None:
        if num_envs < 1:
            raise BackendError(f"num_envs must be at least 1, got {num_envs}")
        try:
            self.device = wp.get_device(device)
        except (RuntimeError, ValueError) as e:
            raise BackendError(f"Warp device {device!r} is not available: {e}") from e
        self.model = model
        self.num_envs = num_envs
        self.bodies = np.asarray(bodies, dtype=int)
        self.root_body = root_body
        self.refresh = refresh
        self.njmax = njmax
        contact_bodies = np.asarray(contact_bodies, dtype=int)
        # Body id → column of ``contact`` (−1 for bodies not watched).
        self._contact_col = np.full(model.nbody, -1)
        self._contact_col[contact_bodies] = np.arange(len(contact_bodies))
        self._ncontact = len(contact_bodies)
        self._geom_body = model.geom_bodyid.copy()
        # Host mirrors of the per-world randomizable fields, so an arbitrary
        # numpy ``index`` works exactly as on an MjModel; changed rows are uploaded.
        self._fields = {name: np.broadcast_to(getattr(model, name),
                                              (num_envs, *getattr(model, name).shape)).copy()
                        for name in MODEL_FIELDS}
        self._graphs: dict[int, Any] = {}
        self._weld_cache: dict[tuple, tuple[list, wp.array]] = {}
        self._reset_graph = None
        self._forward_graph = None
        self._cache: SimState | None = None
        self._overflow_seen = 0
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        with wp.ScopedDevice(self.device):
            try:
                self.m = mjw.put_model(model, batch_sizes={f: num_envs for f in MODEL_FIELDS})
            except NotImplementedError as e:
                raise BackendError(f"MuJoCo Warp cannot simulate this model: {e}") from e
            self.d = mjw.put_data(model, data, nworld=num_envs, nconmax=nconmax, njmax=njmax)
            self._reset_mask = wp.zeros(num_envs, dtype=bool)
            self._bias = (None if bias_dofs is None or not len(bias_dofs) else
                          wp.array(np.asarray(bias_dofs, dtype=np.int32), dtype=wp.int32))
            self._kept = [(getattr(self.d, f).flatten(), wp.empty_like(getattr(self.d, f).flatten()))
                          for f in KEPT_FIELDS]
            self._use_graphs = self.device.is_cuda and wp.is_mempool_enabled(self.device)
            if self._use_graphs:
                self._reset_graph = self._capture(
                    lambda: mjw.reset_data(self.m, self.d, reset=self._reset_mask))
                self._forward_graph = self._capture(self._masked_forward)
        log.info("WarpBackend: %d worlds on %s (CUDA graphs: %s)", num_envs, self.device,
                 self._use_graphs)

    # -- model fields ---------------------------------------------------------------
    def set_model_field(self, ids, name, index, values) -> None:
        if name not in MODEL_FIELDS:
            raise BackendError(f"unknown randomizable field {name!r}; valid fields: "
                               f"{', '.join(MODEL_FIELDS)}")
        ids = self._check_ids(ids)
        values = np.asarray(values)
        mirror = self._fields[name]
        for j, e in enumerate(ids):  # in order, so a repeated world keeps its last value
            mirror[e][index] = values[j]
        uniq = np.unique(ids)
        self._scatter(getattr(self.m, name), uniq, mirror[uniq])

    # -- state writes -----------------------------------------------------------------
    def reset(self, ids, qpos, qvel, ctrl) -> None:
        ids = self._check_ids(ids)
        if not len(ids):
            return
        uniq, rows = _last_unique(ids)
        with wp.ScopedDevice(self.device):
            self._set_mask(uniq)
            # Time, warm start, activations, applied forces → defaults, as mj_resetData.
            self._launch(self._reset_graph, lambda: mjw.reset_data(self.m, self.d,
                                                                   reset=self._reset_mask))
            self._scatter(self.d.qpos, uniq, np.asarray(qpos)[rows])
            self._scatter(self.d.qvel, uniq, np.asarray(qvel)[rows])
            self._scatter(self.d.ctrl, uniq, np.asarray(ctrl)[rows])
            self._launch(self._forward_graph, self._masked_forward)
        self._cache = None

    def forward(self, ids) -> None:
        ids = self._check_ids(ids)
        if not len(ids):
            return
        with wp.ScopedDevice(self.device):
            self._set_mask(np.unique(ids))
            self._launch(self._forward_graph, self._masked_forward)
        self._cache = None

    def set_eq_active(self, ids, eq_ids, active) -> None:
        ids = self._check_ids(ids)
        if not len(ids):
            return
        # A few bytes a world: the whole flag table goes down and back up in place.
        flags = self.d.eq_active.numpy()
        flags[ids[:, None], np.asarray(eq_ids, dtype=int)] = np.asarray(active, dtype=bool)
        self.d.eq_active.assign(flags)

    def eq_active(self, eq_ids) -> np.ndarray:
        return self.d.eq_active.numpy()[:, np.asarray(eq_ids, dtype=int)].astype(bool)

    def weld_wrenches(self, eq_ids, about_sites, *, vectors: bool = False) -> np.ndarray:
        eq_ids, sites = np.asarray(eq_ids, dtype=int), np.asarray(about_sites, dtype=int)
        if len(eq_ids) != len(sites):
            raise BackendError(f"{len(eq_ids)} welds need as many sites, got {len(sites)}")
        out = np.zeros((self.num_envs, len(eq_ids), 6))
        if len(eq_ids):
            i32, res = self._weld_inputs(eq_ids, sites)
            d, efc = self.d, self.d.efc
            wp.launch(_weld_wrench, dim=(self.num_envs, len(eq_ids)), device=self.device,
                      inputs=[*i32, int(ConstraintType.EQUALITY), int(self.m.is_sparse),
                              self.njmax, d.nefc, efc.type, efc.id, efc.force, efc.J,
                              efc.J_rownnz, efc.J_rowadr, efc.J_colind, d.xpos, d.xmat,
                              d.site_xpos, res])
            out = res.numpy().astype(np.float64)
        if vectors:
            return out
        return np.stack([np.linalg.norm(out[..., :3], axis=-1),
                         np.linalg.norm(out[..., 3:], axis=-1)], axis=-1)

    def set_qvel(self, ids, qvel) -> None:
        ids = self._check_ids(ids)
        if not len(ids):
            return
        uniq, rows = _last_unique(ids)
        self._scatter(self.d.qvel, uniq, np.asarray(qvel)[rows])
        self._cache = None

    def _weld_inputs(self, eq_ids: np.ndarray, sites: np.ndarray) -> tuple[list, wp.array]:
        """The device arrays ``_weld_wrench`` takes for these welds and sites, made
        once (the carry env asks twice a control step)."""
        key = (tuple(eq_ids.tolist()), tuple(sites.tolist()))
        if key not in self._weld_cache:
            bodies = self.model.eq_obj2id[eq_ids]
            dofs = [free_dof(self.model, int(b)) for b in bodies]
            i32 = [wp.array(np.asarray(x, dtype=np.int32), dtype=wp.int32, device=self.device)
                   for x in (eq_ids, bodies, dofs, sites)]
            res = wp.zeros((self.num_envs, len(eq_ids), 6), dtype=wp.float32, device=self.device)
            self._weld_cache[key] = (i32, res)
        return self._weld_cache[key]

    # -- stepping -----------------------------------------------------------------------
    def step(self, ctrl: np.ndarray, substeps: int) -> None:
        ctrl = np.asarray(ctrl, dtype=np.float32)
        if ctrl.shape != (self.num_envs, self.model.nu):
            raise BackendError(f"ctrl must have shape {(self.num_envs, self.model.nu)}, "
                               f"got {ctrl.shape}")
        if substeps < 1:
            raise BackendError(f"substeps must be at least 1, got {substeps}")
        with wp.ScopedDevice(self.device):
            self.d.ctrl.assign(ctrl)
            if self._use_graphs:
                if substeps not in self._graphs:
                    self._graphs[substeps] = self._capture(lambda: self._substeps(substeps))
                wp.capture_launch(self._graphs[substeps])
            else:
                self._substeps(substeps)
        self._cache = None

    def _substeps(self, substeps: int) -> None:
        for _ in range(substeps):
            if self._bias is not None:
                # The bias force of the last forward pass, as NativeBackend applies it.
                wp.launch(_bias_feedforward, dim=(self.num_envs, self._bias.shape[0]),
                          inputs=[self._bias, self.d.qfrc_bias, self.d.qfrc_applied])
            mjw.step(self.m, self.d)
        if self.refresh:
            # mjw.step leaves positions one step ahead of the derived quantities;
            # recompute kinematics and velocities so observations see one instant
            # (the same calls NativeBackend makes; contacts stay from the last substep).
            mjw.kinematics(self.m, self.d)
            mjw.com_pos(self.m, self.d)
            mjw.com_vel(self.m, self.d)

    def _set_mask(self, ids: np.ndarray) -> None:
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[ids] = True
        self._reset_mask.assign(mask)

    def _masked_forward(self) -> None:
        """Warp's forward pass on the worlds of ``_reset_mask``: all worlds run it,
        then the others get their ``KEPT_FIELDS`` back."""
        for src, saved in self._kept:
            wp.copy(saved, src)
        mjw.forward(self.m, self.d)
        for src, saved in self._kept:
            wp.launch(_restore_rows, dim=src.shape[0],
                      inputs=[self._reset_mask, src.shape[0] // self.num_envs, saved, src])

    # -- reading ------------------------------------------------------------------------
    def state(self) -> SimState:
        """The batched state; one device→host copy per field, cached until the next write."""
        if self._cache is not None:
            return self._cache
        d, b = self.d, self.bodies
        xpos = d.xpos.numpy()[:, b].astype(np.float64)
        cvel = d.cvel.numpy()[:, b].astype(np.float64)
        com = d.subtree_com.numpy()[:, self.root_body].astype(np.float64)
        lin, ang = body_velocities(cvel, xpos, com)
        self._cache = SimState(
            qpos=d.qpos.numpy().astype(np.float64), qvel=d.qvel.numpy().astype(np.float64),
            xpos=xpos, xquat=d.xquat.numpy()[:, b].astype(np.float64),
            body_lin_vel=lin, body_ang_vel=ang, contact=self._contacts(),
            actuator_force=d.actuator_force.numpy().astype(np.float64))
        self._check_overflow()
        return self._cache

    def _contacts(self) -> np.ndarray:
        """(n, C) bool from Warp's contact list, which is shared by all worlds:
        the first ``nacon`` entries are live and each names its world."""
        out = np.zeros((self.num_envs, self._ncontact), dtype=bool)
        c = self.d.contact
        nacon = min(int(self.d.nacon.numpy()[0]), self.d.naconmax)
        if nacon == 0 or self._ncontact == 0:
            return out
        geom = c.geom[:nacon].numpy()
        world = c.worldid[:nacon].numpy()
        # Sensor-only contacts (collision sensors) do not touch anything.
        keep = (c.type[:nacon].numpy() & int(ContactType.CONSTRAINT)) != 0
        geom, world = geom[keep], world[keep]
        cols = np.where(geom >= 0, self._contact_col[self._geom_body[np.maximum(geom, 0)]], -1)
        worlds = np.repeat(world, 2)
        cols = cols.ravel()
        hit = cols >= 0
        out[worlds[hit], cols[hit]] = True
        return out

    def _check_overflow(self) -> None:
        """Log once per new kind of overflow: Warp drops what does not fit."""
        bits = int(np.bitwise_or.reduce(self.d.overflow.numpy()))
        new = bits & ~self._overflow_seen
        if new:
            log.warning("MuJoCo Warp overflow %s: contacts or constraint rows were dropped; "
                        "raise nconmax/njmax", OverflowType(new))
            self._overflow_seen |= new

    def close(self) -> None:
        self._graphs.clear()
        self._weld_cache.clear()
        self._reset_graph = self._forward_graph = None
        self._cache = None

    # -- helpers --------------------------------------------------------------------------
    def _check_ids(self, ids) -> np.ndarray:
        """World ids as ints; out-of-range ids would write past device arrays."""
        ids = np.atleast_1d(np.asarray(ids, dtype=int))
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise BackendError(f"world ids must be in [0, {self.num_envs}), got {ids}")
        return ids

    def _scatter(self, dst: wp.array, ids: np.ndarray, values: np.ndarray) -> None:
        """Overwrite whole world rows ``dst[ids]`` (leading world axis) in place, so
        captured graphs, which hold array pointers, keep seeing the new values."""
        if not len(ids):
            return
        flat = dst.flatten()
        row = flat.shape[0] // dst.shape[0]
        inner = getattr(dst.dtype, "_shape_", ())
        src = np.ascontiguousarray(values, dtype=np.float32).reshape((len(ids) * row, *inner))
        with wp.ScopedDevice(self.device):
            wp.launch(_scatter_rows, dim=len(ids) * row,
                      inputs=[wp.array(ids.astype(np.int32), dtype=wp.int32), row,
                              wp.array(src, dtype=dst.dtype), flat])

    def _capture(self, fn) -> Any:
        """A CUDA graph of ``fn``. GC is held off during capture: a stale graph
        finalized mid-capture breaks it (mjlab hit this)."""
        enabled = gc.isenabled()
        gc.disable()
        try:
            with wp.ScopedCapture() as capture:
                fn()
        finally:
            if enabled:
                gc.enable()
        return capture.graph

    def _launch(self, graph, fn) -> None:
        if graph is not None:
            wp.capture_launch(graph)
        else:
            fn()


def _last_unique(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique world ids and, for each, the position of its last occurrence in ``ids``
    (NativeBackend applies repeated ids in order, so the last one wins)."""
    rev = ids[::-1]
    uniq, first_in_rev = np.unique(rev, return_index=True)
    return uniq, len(ids) - 1 - first_in_rev
