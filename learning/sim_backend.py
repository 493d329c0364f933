"""Batched physics for the training environments: N copies of one MuJoCo scene.

Two backends share one interface (``SimBackend``) so observation, reward and
termination code never knows which one stepped the worlds:

- ``NativeBackend`` (default): native MuJoCo, one ``MjModel``/``MjData`` per
  world (per-world models carry the domain randomization), stepped on a
  thread pool. ``mj_step`` releases the GIL, so threads scale on real cores.
- ``WarpBackend`` (``learning.warp_backend``): MuJoCo Warp, every world in
  one batched device call, for GPUs (its CPU device is used by the parity test).

State comes back as numpy arrays with a leading world axis (``SimState``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from datagen.sim.rig import as_slice
from learning.errors import LearningError
from learning.grasp import WeldWrenches

log = logging.getLogger(__name__)

BACKENDS = ("cpu", "cuda", "warp-cpu")
# Model fields the environments randomize per world; both backends support these.
RANDOMIZABLE_FIELDS = ("geom_friction", "geom_solref", "body_ipos", "body_mass")
# Per-world fields the carry scene needs as well (the held object's inertia,
# scaled with its mass, and the hand welds' relative poses).
CARRY_FIELDS = ("body_inertia", "eq_data")


#: A per-world check between physics steps: (world, its model, its data).
WorldCheck = Callable[[int, mujoco.MjModel, mujoco.MjData], None]


class BackendError(LearningError):
    """A simulation backend cannot be built as asked."""


@dataclass
class SimState:
    """Batched state after a step. Body arrays cover the watched bodies only.

    ``body_lin_vel`` is the world-frame velocity of each body frame's origin and
    ``body_ang_vel`` its world-frame angular velocity; ``contact`` is True where
    a watched contact body touches anything."""

    qpos: np.ndarray  # (n, nq)
    qvel: np.ndarray  # (n, nv)
    xpos: np.ndarray  # (n, B, 3)
    xquat: np.ndarray  # (n, B, 4) wxyz
    body_lin_vel: np.ndarray  # (n, B, 3)
    body_ang_vel: np.ndarray  # (n, B, 3)
    contact: np.ndarray  # (n, C) bool
    actuator_force: np.ndarray  # (n, nu)


class SimBackend(Protocol):
    """N worlds of one scene. Backends take, besides the watched bodies:

    - ``bias_dofs``: degrees of freedom whose applied force is set to their bias
      force (gravity and Coriolis) before every physics step, a feed-forward
      that compensates the arms' own weight;
    - ``refresh``: whether kinematics and body velocities are recomputed after
      the last physics step of ``step`` (True), or left as the last step's
      forward pass computed them, one physics step behind the positions (False).
    """

    num_envs: int
    model: mujoco.MjModel  # the unrandomized template

    def set_model_field(self, ids: np.ndarray, name: str, index: np.ndarray | int,
                        values: np.ndarray) -> None:
        """Set ``model.<name>[index]`` in each world of ``ids`` (values: (len(ids), ...))."""

    def reset(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
              ctrl: np.ndarray) -> None:
        """Reset worlds to full states (time 0, warm start cleared) and run forward."""

    def forward(self, ids: np.ndarray) -> None:
        """Recompute the derived quantities of worlds ``ids`` (after a change of
        their model fields or equality flags) and refresh their state."""

    def set_qvel(self, ids: np.ndarray, qvel: np.ndarray) -> None:
        """Overwrite velocities (random pushes) without resetting anything else."""

    def set_eq_active(self, ids: np.ndarray, eq_ids: np.ndarray, active: np.ndarray) -> None:
        """Switch equality constraints ``eq_ids`` on or off in worlds ``ids``
        (active: (len(ids), len(eq_ids)) bool)."""

    def eq_active(self, eq_ids: np.ndarray) -> np.ndarray:
        """(n, len(eq_ids)) bool: which of these constraints are on in each world."""

    def weld_wrenches(self, eq_ids: np.ndarray, about_sites: np.ndarray, *,
                      vectors: bool = False) -> np.ndarray:
        """(n, len(eq_ids), 2): force (N) and torque (N·m) each weld applies to its
        second body, a free body, the torque taken about site ``about_sites[i]``
        (zero for welds that are off), after the last physics step; with
        ``vectors``, (n, len(eq_ids), 6): the force and torque vectors, world frame."""

    def step(self, ctrl: np.ndarray, substeps: int) -> None:
        """Hold ``ctrl`` (n, nu) for ``substeps`` physics steps in every world."""

    def state(self) -> SimState: ...

    def close(self) -> None: ...


def body_velocities(cvel: np.ndarray, xpos: np.ndarray, subtree_com: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World linear velocity at body origins and angular velocity, from ``cvel``.

    MuJoCo's ``cvel`` (..., 6) = [ω; v] where v is the velocity of the point
    at the root subtree's centre of mass moving rigidly with the body, so the
    velocity at the body origin is v + ω × (xpos − c)."""
    w = cvel[..., :3]
    v = cvel[..., 3:] + np.cross(w, xpos - subtree_com[..., None, :])
    return v, w


class NativeBackend:
    """Native MuJoCo worlds stepped on a thread pool.

    One ``MjModel`` per thread, not per world: the G1's meshes make a model
    about 100 MB, so 64 copies would cost gigabytes. Randomized fields are kept
    per world and written into the thread's model before that world steps
    (a few small array copies)."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, *, bodies: np.ndarray,
                 contact_bodies: np.ndarray, threads: int = 2, root_body: int = 1,
                 bias_dofs: np.ndarray | None = None, refresh: bool = True,
                 scenes: list[mujoco.MjModel] | None = None,
                 world_scene: np.ndarray | None = None) -> None:
        """``scenes`` and ``world_scene``: worlds of several scenes of one
        structure (the same robot with different held objects): world ``e``
        simulates ``scenes[world_scene[e]]``; ``model`` is then ``scenes[0]``.
        Without them every world simulates ``model``."""
        if num_envs < 1:
            raise BackendError(f"num_envs must be at least 1, got {num_envs}")
        if threads < 1:
            raise BackendError(f"threads must be at least 1, got {threads}")
        scenes = [model] if scenes is None else list(scenes)
        kind = (np.zeros(num_envs, dtype=int) if world_scene is None
                else np.asarray(world_scene, dtype=int))
        check_same_structure(scenes)
        if len(kind) != num_envs or kind.min() < 0 or kind.max() >= len(scenes):
            raise BackendError(f"world_scene must give each of the {num_envs} worlds one of "
                               f"the {len(scenes)} scenes")
        self.model = scenes[0]
        self.scenes = scenes
        self.world_scene = kind
        self.num_envs = num_envs
        self.threads = min(threads, num_envs)
        self._chunks = np.array_split(np.arange(num_envs), self.threads)
        self._owner = np.zeros(num_envs, dtype=int)
        for t, c in enumerate(self._chunks):
            self._owner[c] = t
        # Each thread's copy of the scenes its worlds simulate (one task uses a
        # thread's models; a copy is ~70 MB, so scenes no world of the thread
        # needs are not copied).
        used = [set(kind[c].tolist()) for c in self._chunks]
        self._scene_models = [[_copy_model(m) if k in mine else None
                               for k, m in enumerate(scenes)] for mine in used]
        self.datas = [mujoco.MjData(scenes[k]) for k in kind]
        # name -> (index, per-world values (n, ...)) of randomized fields.
        self._fields: dict[str, tuple[object, np.ndarray]] = {}
        self._field_views: list[list[tuple[np.ndarray, object, np.ndarray]]] = []
        self._refresh_views()
        # Weld readers by the welds they read: the lookups are the model's structure.
        self._readers: dict[tuple[int, ...], WeldWrenches] = {}
        self.bodies = np.asarray(bodies, dtype=int)
        self.root_body = root_body
        self.bias_dofs = None if bias_dofs is None else np.asarray(bias_dofs, dtype=int)
        self._bias_pairs: list[tuple[np.ndarray, np.ndarray, object]] | None = None
        self.refresh = refresh
        self._check: WorldCheck | None = None
        self._every = 1
        # Body id → column of ``contact`` (−1 for bodies not watched).
        self._contact_col = np.full(model.nbody, -1)
        self._contact_col[np.asarray(contact_bodies, dtype=int)] = np.arange(len(contact_bodies))
        self._ncontact = len(contact_bodies)
        self._geom_body = [m.geom_bodyid.copy() for m in scenes]
        self.pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        n, B = num_envs, len(self.bodies)
        self._buf = SimState(
            qpos=np.zeros((n, model.nq)), qvel=np.zeros((n, model.nv)),
            xpos=np.zeros((n, B, 3)), xquat=np.zeros((n, B, 4)),
            body_lin_vel=np.zeros((n, B, 3)), body_ang_vel=np.zeros((n, B, 3)),
            contact=np.zeros((n, self._ncontact), dtype=bool),
            actuator_force=np.zeros((n, model.nu)))
        self._cvel = np.zeros((n, B, 6))
        self._com = np.zeros((n, 3))
        if self.bias_dofs is not None:
            self._bias_pairs = [_bias_views(d, self.bias_dofs) for d in self.datas]
        for e in range(n):
            mujoco.mj_forward(self.model_of(e), self.datas[e])
        self._run(self._gather_range)

    def model_of(self, e: int) -> mujoco.MjModel:
        """World ``e``'s model: its thread's copy of its scene with its own
        randomized fields."""
        t, k = self._owner[e], self.world_scene[e]
        for array, index, vals in self._field_views[t][k]:
            array[index] = vals[e]
        return self._scene_models[t][k]

    def _refresh_views(self) -> None:
        # An MjModel's arrays never move, so each thread model's randomized
        # arrays are looked up once, not at every world's every step.
        self._field_views = [[[(getattr(m, name), index, vals)
                               for name, (index, vals) in self._fields.items()]
                              if m is not None else [] for m in models]
                             for models in self._scene_models]

    # -- model fields ---------------------------------------------------------------
    def set_model_field(self, ids, name, index, values) -> None:
        if name not in RANDOMIZABLE_FIELDS + CARRY_FIELDS:
            raise BackendError(f"unknown randomizable field {name!r}; valid fields: "
                               f"{', '.join(RANDOMIZABLE_FIELDS + CARRY_FIELDS)}")
        values = np.asarray(values)
        key = name
        if key in self._fields and not _same_index(self._fields[key][0], index):
            raise BackendError(f"{name} is already randomized at another index")
        if key not in self._fields:
            # Each world starts from its own scene's value.
            base = [np.asarray(getattr(m, name)[index]) for m in self.scenes]
            self._fields[key] = (index, np.stack([base[k] for k in self.world_scene]))
        self._fields[key][1][np.asarray(ids, dtype=int)] = values
        self._refresh_views()

    # -- state writes -----------------------------------------------------------------
    def reset(self, ids, qpos, qvel, ctrl) -> None:
        for j, e in enumerate(np.asarray(ids, dtype=int)):
            m, d = self.model_of(e), self.datas[e]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[j]
            d.qvel[:] = qvel[j]
            d.ctrl[:] = ctrl[j]
            mujoco.mj_forward(m, d)
            self._gather_one(e)

    def forward(self, ids) -> None:
        for e in np.asarray(ids, dtype=int):
            mujoco.mj_forward(self.model_of(e), self.datas[e])
            self._gather_one(e)

    def set_qvel(self, ids, qvel) -> None:
        for j, e in enumerate(np.asarray(ids, dtype=int)):
            self.datas[e].qvel[:] = qvel[j]
            self._buf.qvel[e] = qvel[j]

    def set_eq_active(self, ids, eq_ids, active) -> None:
        eq_ids = np.asarray(eq_ids, dtype=int)
        active = np.asarray(active, dtype=bool)
        for j, e in enumerate(np.asarray(ids, dtype=int)):
            self.datas[e].eq_active[eq_ids] = active[j]

    def eq_active(self, eq_ids) -> np.ndarray:
        eq_ids = np.asarray(eq_ids, dtype=int)
        return np.stack([d.eq_active[eq_ids] for d in self.datas]).astype(bool)

    def weld_wrenches(self, eq_ids, about_sites, *, vectors: bool = False) -> np.ndarray:
        eq_ids, sites = np.asarray(eq_ids, dtype=int), np.asarray(about_sites, dtype=int)
        key = tuple(eq_ids.tolist())
        reader = self._readers.get(key)
        if reader is None:
            reader = self._readers[key] = WeldWrenches(self.model, eq_ids)
        # On this thread: the reads are short Python that holds the GIL, so a
        # pass of the thread pool would only add its hand-offs.
        if vectors:
            return np.stack([reader.vectors(d, d.site_xpos[sites]) for d in self.datas])
        # The magnitudes as the per-world grip checks on the threads read them,
        # to the last bit.
        return np.array([reader.held_magnitudes(d, sites, d.eq_active[eq_ids].astype(bool)
                                                .tolist()) for d in self.datas])

    # -- stepping -----------------------------------------------------------------------
    def step(self, ctrl: np.ndarray, substeps: int, *, check: WorldCheck | None = None,
             every: int = 1) -> None:
        """As ``SimBackend.step``; with ``check``, also call ``check(e, model, data)``
        for each world after each ``every`` of its physics steps, on the thread that
        steps it. Worlds are independent, so this is the same as stepping all worlds
        ``every`` steps at a time and checking them in between, without a pass of
        the thread pool per check."""
        self._prepare_step(ctrl, substeps, check, every)
        self._run(self._step_range)

    def _prepare_step(self, ctrl: np.ndarray, substeps: int, check: WorldCheck | None,
                      every: int) -> None:
        if check is not None and (every < 1 or substeps % every):
            raise BackendError(f"checks every {every} physics steps must divide the "
                               f"{substeps} steps of a call")
        self._ctrl = ctrl
        self._substeps = substeps
        self._check, self._every = check, every

    def _run(self, fn) -> None:
        if self.pool is None:
            fn(self._chunks[0])
        else:
            list(self.pool.map(fn, self._chunks))

    def _step_range(self, ids: np.ndarray) -> None:
        pairs, check, every = self._bias_pairs, self._check, self._every
        for e in ids:
            m, d = self.model_of(e), self.datas[e]
            d.ctrl[:] = self._ctrl[e]
            for k in range(self._substeps):
                if pairs is not None:
                    # The bias force of the last forward pass: the state one
                    # physics step ago, as a controller running at the physics
                    # rate would see it.
                    applied, bias, idx = pairs[e]
                    applied[idx] = bias[idx]
                mujoco.mj_step(m, d)
                if check is not None and (k + 1) % every == 0:
                    check(e, m, d)
            if self.refresh:
                # mj_step leaves positions one step ahead of the derived quantities;
                # recompute kinematics and velocities so observations see one instant.
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                mujoco.mj_comVel(m, d)
            self._gather_one(e)

    def _gather_range(self, ids: np.ndarray) -> None:
        for e in ids:
            self._gather_one(e)

    def _gather_one(self, e: int) -> None:
        d, b = self.datas[e], self._buf
        b.qpos[e] = d.qpos
        b.qvel[e] = d.qvel
        b.xpos[e] = d.xpos[self.bodies]
        b.xquat[e] = d.xquat[self.bodies]
        self._cvel[e] = d.cvel[self.bodies]
        self._com[e] = d.subtree_com[self.root_body]
        b.actuator_force[e] = d.actuator_force
        if not self._ncontact:
            return
        row = b.contact[e]
        row[:] = False
        if d.ncon:
            geoms = d.contact.geom[: d.ncon]
            cols = self._contact_col[self._geom_body[self.world_scene[e]][geoms]].ravel()
            row[cols[cols >= 0]] = True

    def state(self) -> SimState:
        b = self._buf
        b.body_lin_vel, b.body_ang_vel = body_velocities(self._cvel, b.xpos, self._com)
        return b

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None


def step_together(backends: list[NativeBackend], ctrls: list[np.ndarray], substeps: int, *,
                  checks: list[WorldCheck | None], every: int = 1) -> None:
    """``NativeBackend.step`` of several backends in one pass of the first one's
    thread pool: each pool thread steps the same share of every backend's worlds
    (their thread models are each used by one task), so a few worlds of each of
    many scenes cost one hand-off instead of one per scene. Each world steps
    exactly as its own backend's ``step`` would step it."""
    for b, ctrl, check in zip(backends, ctrls, checks, strict=True):
        b._prepare_step(ctrl, substeps, check, every)
    tasks = [[(b, b._chunks[t]) for b in backends if t < len(b._chunks)]
             for t in range(max(len(b._chunks) for b in backends))]

    def run(task: list[tuple[NativeBackend, np.ndarray]]) -> None:
        for b, ids in task:
            b._step_range(ids)

    pool = backends[0].pool
    if pool is None or len(tasks) == 1:
        for task in tasks:
            run(task)
    else:
        list(pool.map(run, tasks))


def check_same_structure(scenes: list[mujoco.MjModel]) -> None:
    """Refuse scenes whose worlds cannot share one state layout: every array
    of the batched state and every index into it must mean the same in each."""
    sizes = ("nq", "nv", "nu", "nbody", "njnt", "neq", "nsite")
    first = {k: getattr(scenes[0], k) for k in sizes}
    for i, m in enumerate(scenes[1:], start=1):
        other = {k: getattr(m, k) for k in sizes}
        if other != first:
            diff = ", ".join(f"{k} {first[k]} vs {other[k]}" for k in sizes
                             if first[k] != other[k])
            raise BackendError(f"scene {i} differs in structure from scene 0 ({diff}); the "
                               "worlds of one backend need the same bodies, joints, actuators, "
                               "equality constraints and sites")


def _bias_views(d: mujoco.MjData, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray, object]:
    """(qfrc_applied, qfrc_bias, index) of ``dofs`` in ``d``: slices of the two
    arrays when the dofs are one run (an arm's are), so the feed-forward write of
    every physics step needs no fancy indexing."""
    block = as_slice(dofs)
    if isinstance(block, slice):
        return d.qfrc_applied[block], d.qfrc_bias[block], slice(None)
    return d.qfrc_applied, d.qfrc_bias, dofs


def _same_index(a, b) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b))


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(model)
