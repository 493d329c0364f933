"""MuJoCo Warp backend: every world stepped in one batched device call.

``WarpBackend`` implements ``learning.sim_backend.SimBackend`` on MuJoCo Warp
(``mujoco_warp``), for GPUs. On CUDA the substep loop is captured once per
substep count into a CUDA graph, so a control step is one graph launch instead
of hundreds of kernel launches. Warp's CPU device runs the same kernels (one
thread, no graphs); it exists so the parity test can run without a GPU.

Differences from ``NativeBackend`` that callers may notice:

- Warp computes in float32 (native MuJoCo in float64); trajectories agree to
  float32 round-off amplified by contact dynamics (see the parity test).
- Domain randomization writes per-world copies of the ``RANDOMIZABLE_FIELDS``
  (``put_model`` with a leading world dimension of ``num_envs``); derived model
  quantities (e.g. ``body_subtreemass``) are not recomputed — as in native.
- ``reset`` runs ``forward`` on all worlds (Warp has no per-world forward).
  ``forward`` writes derived quantities only, so the other worlds' trajectories
  are unchanged, but their ``contact`` and ``actuator_force`` are then from the
  current instant rather than from the last substep.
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
from mujoco_warp._src.types import ContactType, OverflowType

from learning.sim_backend import RANDOMIZABLE_FIELDS, BackendError, SimState, body_velocities

log = logging.getLogger(__name__)

# Contact/constraint capacities. Warp preallocates them; contacts beyond
# nconmax * num_envs (shared by all worlds) or constraint rows beyond njmax (per
# world) are dropped, which changes the physics, so the defaults are well above
# what a fallen G1 produces (mjlab's G1 tasks use 70 / 300) and overflows are logged.
DEFAULT_NCONMAX = 128
DEFAULT_NJMAX = 512


@wp.kernel
def _scatter_rows(ids: wp.array(dtype=wp.int32), row: int, src: wp.array(dtype=Any),
                  dst: wp.array(dtype=Any)):
    """dst[ids[i] * row + k] = src[i * row + k]: write whole world rows of a flat array."""
    t = wp.tid()
    i = t // row
    dst[ids[i] * row + (t - i * row)] = src[t]


class WarpBackend:
    """All worlds in one MuJoCo Warp ``Data`` with ``nworld = num_envs``."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, *, bodies: np.ndarray,
                 contact_bodies: np.ndarray, device: str = "cuda", root_body: int = 1,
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
                        for name in RANDOMIZABLE_FIELDS}
        self._graphs: dict[int, Any] = {}
        self._reset_graph = None
        self._forward_graph = None
        self._cache: SimState | None = None
        self._overflow_seen = 0
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        with wp.ScopedDevice(self.device):
            try:
                self.m = mjw.put_model(model, batch_sizes={f: num_envs for f in RANDOMIZABLE_FIELDS})
            except NotImplementedError as e:
                raise BackendError(f"MuJoCo Warp cannot simulate this model: {e}") from e
            self.d = mjw.put_data(model, data, nworld=num_envs, nconmax=nconmax, njmax=njmax)
            self._reset_mask = wp.zeros(num_envs, dtype=bool)
            self._use_graphs = self.device.is_cuda and wp.is_mempool_enabled(self.device)
            if self._use_graphs:
                self._reset_graph = self._capture(
                    lambda: mjw.reset_data(self.m, self.d, reset=self._reset_mask))
                self._forward_graph = self._capture(lambda: mjw.forward(self.m, self.d))
        log.info("WarpBackend: %d worlds on %s (CUDA graphs: %s)", num_envs, self.device,
                 self._use_graphs)

    # -- model fields ---------------------------------------------------------------
    def set_model_field(self, ids, name, index, values) -> None:
        if name not in RANDOMIZABLE_FIELDS:
            raise BackendError(f"unknown randomizable field {name!r}; valid fields: "
                               f"{', '.join(RANDOMIZABLE_FIELDS)}")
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
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[uniq] = True
        with wp.ScopedDevice(self.device):
            self._reset_mask.assign(mask)
            # Time, warm start, activations, applied forces → defaults, as mj_resetData.
            self._launch(self._reset_graph, lambda: mjw.reset_data(self.m, self.d,
                                                                   reset=self._reset_mask))
            self._scatter(self.d.qpos, uniq, np.asarray(qpos)[rows])
            self._scatter(self.d.qvel, uniq, np.asarray(qvel)[rows])
            self._scatter(self.d.ctrl, uniq, np.asarray(ctrl)[rows])
            self._launch(self._forward_graph, lambda: mjw.forward(self.m, self.d))
        self._cache = None

    def set_qvel(self, ids, qvel) -> None:
        ids = self._check_ids(ids)
        if not len(ids):
            return
        uniq, rows = _last_unique(ids)
        self._scatter(self.d.qvel, uniq, np.asarray(qvel)[rows])
        self._cache = None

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
            mjw.step(self.m, self.d)
        # mjw.step leaves positions one step ahead of the derived quantities;
        # recompute kinematics and velocities so observations see one instant
        # (the same calls NativeBackend makes; contacts stay from the last substep).
        mjw.kinematics(self.m, self.d)
        mjw.com_pos(self.m, self.d)
        mjw.com_vel(self.m, self.d)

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
