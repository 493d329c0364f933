"""The bimanual IK's arm-only program is mink's full differential-IK program, reduced."""

from __future__ import annotations

import mink
import numpy as np
import pytest
import qpsolvers

from datagen.sim import g1
from datagen.sim.ik import BimanualIK, IKConfig
from datagen.sim.rig import RigBuilder


def _mink_step(ik: BimanualIK, limits: list) -> np.ndarray:
    """The arm step of ``mink.build_ik`` on every dof, with the non-arm dofs frozen
    as equality constraints (mink's DofFreezingTask), solved by qpsolvers."""
    tasks = [*ik.tasks.values(), ik.posture]
    problem = mink.build_ik(ik.configuration, tasks, ik.dt, damping=ik.cfg.damping,
                            limits=limits, constraints=ik.constraints)
    x = qpsolvers.solve_problem(problem, solver="daqp").x
    return x / ik.dt


@pytest.mark.parametrize("offset", [0.0, 0.03, 0.25])
def test_arm_program_matches_minks_full_program(offset):
    rig = RigBuilder().compile()
    data = rig.make_data()
    rig.reset(data)
    ik = BimanualIK(rig, IKConfig(), dt=0.02)
    ik.set_posture(data.qpos.copy())
    targets = ik.palm_poses()
    # A reach in front and towards the body: far targets hit the step bounds,
    # inward ones bring the collision rows in.
    targets["left"][:3, 3] += [offset, -offset, 0.5 * offset]
    targets["right"][:3, 3] += [offset, offset, -0.5 * offset]
    for _ in range(5):
        q = data.qpos.copy()
        q[ik.arm_qpos] = ik.arm_q
        ik.configuration.update(q)
        for side, T in targets.items():
            ik.tasks[side].set_target(mink.SE3.from_matrix(T))
        ours = ik._solve_arms(collisions=True)
        theirs = _mink_step(ik, ik.limits)
        np.testing.assert_allclose(ours, theirs, atol=1e-6)
        ik.solve(data.qpos, targets)
    arm_dofs = rig.qvel_adr[list(g1.ARM_JOINTS)]
    assert not np.any(np.delete(ours, arm_dofs))


def test_palm_targets_are_minks_own_se3():
    from datagen.sim.ik import _se3, pose_matrix

    T = pose_matrix(np.array([0.3, -0.2, 0.9]), np.array([0.2, 0.5, -0.7, 0.4]) / np.sqrt(0.94))
    np.testing.assert_array_equal(_se3(T).wxyz_xyz, mink.SE3.from_matrix(T).wxyz_xyz)
