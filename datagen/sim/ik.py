"""Bimanual arm IK with mink: palm sites to grasp targets, arms only.

The legs, waist and floating base belong to the locomotion policy, so the IK
freezes them (mink's ``DofFreezingTask`` as an equality constraint) and moves
the 14 arm joints only, within joint limits, with a velocity limit, and with
mink's collision-avoidance limit keeping the forearms and hands out of the
torso, pelvis and thighs. The IK keeps its own arm configuration between
calls (the PD controllers track it), so physical arm sag never feeds back
into the kinematic plan.
"""

from __future__ import annotations

import ctypes
import logging
import math
from dataclasses import dataclass

import daqp
import mink
import mujoco
import numpy as np
import qpsolvers

from datagen.sim import g1
from datagen.sim.rig import Rig, as_slice

log = logging.getLogger(__name__)

ARM_GEOMS = (
    "left_elbow_yaw_collision", "left_wrist_collision", "left_hand_collision",
    "right_elbow_yaw_collision", "right_wrist_collision", "right_hand_collision",
)
BODY_GEOMS = (
    "torso_collision", "pelvis_collision", "left_hip_collision", "right_hip_collision",
    "left_thigh_collision", "right_thigh_collision",
)


@dataclass(frozen=True)
class IKConfig:
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 0.02
    damping: float = 1e-3
    max_joint_speed: float = 4.0  # rad/s
    iterations: int = 1  # QP solves per control step (warm-started from the last)
    min_collision_distance: float = 0.02  # m, arm geoms to torso/legs
    collision_avoidance: bool = True
    solver: str = "daqp"

    def __post_init__(self) -> None:
        for k in ("position_cost", "orientation_cost", "posture_cost", "damping",
                  "max_joint_speed", "min_collision_distance"):
            if getattr(self, k) < 0:
                raise ValueError(f"IKConfig.{k} must be >= 0, got {getattr(self, k)}")
        if self.iterations < 1:
            raise ValueError(f"IKConfig.iterations must be >= 1, got {self.iterations}")


class BimanualIK:
    def __init__(self, rig: Rig, config: IKConfig | None = None, *, dt: float = 0.02) -> None:
        self.rig = rig
        self.cfg = config or IKConfig()
        self.dt = dt
        m = rig.model
        self.configuration = mink.Configuration(m)
        arm_dofs = set(int(rig.qvel_adr[i]) for i in g1.ARM_JOINTS)
        self.arm_qpos = rig.qpos_adr[list(g1.ARM_JOINTS)]
        frozen = [i for i in range(m.nv) if i not in arm_dofs]
        self.constraints = [mink.DofFreezingTask(m, dof_indices=frozen)]
        self._arm_dofs = np.array(sorted(arm_dofs))
        self.tasks = {
            side: mink.FrameTask(
                frame_name=site, frame_type="site",
                position_cost=self.cfg.position_cost, orientation_cost=self.cfg.orientation_cost,
            )
            for side, site in zip(("left", "right"), g1.PALM_SITES, strict=True)
        }
        self.posture = mink.PostureTask(m, cost=self.cfg.posture_cost)
        self.limits: list = [mink.ConfigurationLimit(m)]
        arm_names = [g1.JOINT_NAMES[i] for i in g1.ARM_JOINTS]
        self.limits.append(mink.VelocityLimit(m, {n: self.cfg.max_joint_speed for n in arm_names}))
        self._collision: mink.CollisionAvoidanceLimit | None = None
        if self.cfg.collision_avoidance:
            pairs = [([g for g in ARM_GEOMS if g.startswith(s)], list(BODY_GEOMS))
                     for s in ("left", "right")]
            self._collision = mink.CollisionAvoidanceLimit(
                m, geom_pairs=pairs,
                minimum_distance_from_collisions=self.cfg.min_collision_distance,
                collision_detection_distance=self.cfg.min_collision_distance + 0.05,
            )
            self.limits.append(self._collision)
        # Column and qpos indexing of the arms as slices where they are one
        # block (the G1's are): views instead of copies, every step.
        self._acols = as_slice(self._arm_dofs)
        self._aq = as_slice(self.arm_qpos)
        self._no_rows = np.zeros((0, len(self._arm_dofs)))
        # The arm joints' position limits and step bound as boxes on the arm
        # step (what mink's ConfigurationLimit and VelocityLimit rows say).
        self._pos_gain = self.limits[0].gain
        self._arm_lo = self.limits[0].lower[self.arm_qpos]
        self._arm_hi = self.limits[0].upper[self.arm_qpos]
        self._step_max = np.full(len(self.arm_qpos), self.cfg.max_joint_speed * dt)
        self.arm_q = g1.DEFAULT_JOINT_POS[list(g1.ARM_JOINTS)].copy()
        self._palm_sites = {side: m.site(site).id
                            for side, site in zip(("left", "right"), g1.PALM_SITES, strict=True)}
        self._posture_q = None
        self.infeasible_steps = 0
        lim = [j for j in range(m.njnt) if m.jnt_limited[j] and m.jnt_type[j] in (2, 3)]
        self._lim_adr = m.jnt_qposadr[lim]
        self._lim_lo = m.jnt_range[lim, 0] + 1e-6
        self._lim_hi = m.jnt_range[lim, 1] - 1e-6

    def reset(self, arm_q: np.ndarray) -> None:
        self.arm_q = np.asarray(arm_q, dtype=float).copy()

    def set_posture(self, qpos: np.ndarray) -> None:
        self.posture.set_target(qpos)

    def solve(self, sim_qpos: np.ndarray, targets: dict[str, np.ndarray], *,
              iterations: int | None = None) -> np.ndarray:
        """One control step: targets {'left'|'right': 4x4 world pose of the palm site}.

        Returns the 14 arm joint targets."""
        q = np.array(sim_qpos, dtype=float)
        # MuJoCo's joint limits are soft, so a simulated joint can sit a hair
        # outside its range; frozen there, it would make the QP infeasible.
        q[self._lim_adr] = np.clip(q[self._lim_adr], self._lim_lo, self._lim_hi)
        q[self.arm_qpos] = self.arm_q
        self.configuration.update(q)
        if self._posture_q is None:
            self.posture.set_target(q)
            self._posture_q = True
        for side, T in targets.items():
            self.tasks[side].set_target(_se3(T))
        for _ in range(iterations or self.cfg.iterations):
            try:
                vel = self._solve_arms(collisions=True)
            except mink.NoSolutionFound:
                # Infeasible limits (an arm already inside the avoidance margin):
                # solve with the joint limits alone for this step.
                self.infeasible_steps += 1
                vel = self._solve_arms(collisions=False)
            self.configuration.integrate_inplace(vel, self.dt)
        self.arm_q = self.configuration.q[self.arm_qpos].copy()
        return self.arm_q.copy()

    def _solve_arms(self, *, collisions: bool) -> np.ndarray:
        """mink's differential IK step (``mink.build_ik`` of the palm tasks, the
        posture task and the limits) with every non-arm dof frozen, assembled
        and solved in the 14 arm dofs alone.

        Freezing pins the other dofs' step to zero, so only the arm columns of
        the tasks' Jacobians matter: the objective is built from those columns
        directly, and the joint-position and velocity limits of the arm
        joints, both boxes on the step, go to the solver as one pair of
        bounds. The same program as the full 41-dof one, at a fraction of
        its assembly cost (``tests/test_ik.py`` compares the two)."""
        a, aq = self._acols, self._aq
        n = len(self._arm_dofs)
        cfg = self.configuration
        (wl, el, mu_l), (wr, er, mu_r) = (t.compute_qp_residual(cfg) for t in self.tasks.values())
        W = np.concatenate((wl[:, a], wr[:, a]))
        H = W.T @ W
        c = -(np.concatenate((el, er)) @ W)
        # The posture task on the arm dofs (hinges: q - target; its Jacobian
        # is the identity, its Levenberg-Marquardt term mink's default 0).
        w = self.cfg.posture_cost
        q_arm = cfg.q[aq]
        H.flat[::n + 1] += w * w + self.cfg.damping + mu_l + mu_r
        c += (w * w * self.posture.gain) * (q_arm - self.posture.target_q[aq])
        ub = np.minimum(self._pos_gain * (self._arm_hi - q_arm), self._step_max)
        lb = np.maximum(self._pos_gain * (self._arm_lo - q_arm), -self._step_max)
        G = h = None
        if collisions and self._collision is not None:
            ineq = self._collision.compute_qp_inequalities(cfg, self.dt)
            if not ineq.inactive:
                G = ineq.G[:, a]
                rows = np.any(G != 0.0, axis=1)
                G, h = G[rows], ineq.h[rows]
        x = self._qp(H, c, G, h, lb, ub)
        vel = np.zeros(cfg.model.nv)
        vel[a] = x / self.dt
        return vel

    def _qp(self, H: np.ndarray, c: np.ndarray, G: np.ndarray | None, h: np.ndarray | None,
            lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """min ½xᵀHx + cᵀx, Gx <= h, lb <= x <= ub; daqp called directly (the
        per-step path: qpsolvers' problem checks cost as much as the solve)."""
        if self.cfg.solver != "daqp":
            result = qpsolvers.solve_problem(qpsolvers.Problem(H, c, G, h, lb=lb, ub=ub),
                                             solver=self.cfg.solver)
            if not result.found:
                raise mink.NoSolutionFound(self.cfg.solver)
            return result.x
        if G is None or not len(G):
            A, upper, lower = self._no_rows, ub, lb
        else:
            A = G
            upper = np.concatenate((ub, h))
            lower = np.concatenate((lb, np.full(len(h), -1e30)))
        # daqp takes the first len(c) bounds as bounds on x, the rest as A's rows.
        x, _, exitflag, _ = daqp.solve(H, c, A, upper, lower,
                                       np.zeros(len(upper), dtype=ctypes.c_int))
        if exitflag <= 0:
            raise mink.NoSolutionFound(self.cfg.solver)
        return x

    def palm_poses(self) -> dict[str, np.ndarray]:
        """Palm-site world poses of the IK's own configuration (4x4)."""
        return {
            side: self.configuration.get_transform_frame_to_world(site, "site").as_matrix()
            for side, site in zip(("left", "right"), g1.PALM_SITES, strict=True)
        }

    def errors(self, targets: dict[str, np.ndarray]) -> tuple[float, float]:
        """(max position error m, max orientation error rad) of the IK solution."""
        # The configuration's own kinematics are current after each solve
        # (mink updates them as it integrates): read the sites' poses there.
        data = self.configuration.data
        pe, oe = 0.0, 0.0
        for side, T in targets.items():
            sid = self._palm_sites[side]
            dp = data.site_xpos[sid] - T[:3, 3]
            pe = max(pe, math.sqrt(float(dp @ dp)))
            # trace(Rᵀ T) without the product: the elementwise sum of R and T.
            tr = float(data.site_xmat[sid] @ T[:3, :3].ravel())
            oe = max(oe, math.acos(min(1.0, max(-1.0, (tr - 1) / 2))))
        return pe, oe


def _se3(T: np.ndarray) -> mink.SE3:
    """``mink.SE3.from_matrix(T)`` (the same mju_mat2Quat quaternion) without
    its intermediate SO3 objects."""
    wxyz_xyz = np.empty(7)
    mujoco.mju_mat2Quat(wxyz_xyz[:4], T[:3, :3].ravel())
    wxyz_xyz[4:] = T[:3, 3]
    return mink.SE3(wxyz_xyz=wxyz_xyz)


def pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=float))
    T[:3, :3] = mat.reshape(3, 3)
    T[:3, 3] = pos
    return T
