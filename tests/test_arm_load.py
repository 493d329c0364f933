"""The arms' static load of a carried object: the hands' wrench split, and joint
torques that match finite differences of the hands' kinematics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from datagen.sim import g1
from learning.arm_load import ARMS, GRAVITY, hand_wrenches, static_arm_load


@pytest.mark.parametrize("com", [(0.2, 0.0, 0.9), (0.25, 0.1, 0.85), (0.3, -0.15, 1.0)])
def test_hand_wrenches_hold_the_weight_still(com):
    pl, pr = np.array([0.3, 0.21, 0.9]), np.array([0.3, -0.21, 0.92])
    c = np.array(com)
    f, t = hand_wrenches(pl, pr, c)
    # Forces carry the weight; forces and torques leave no moment about the CoM.
    np.testing.assert_allclose(f.sum(axis=0), [0, 0, GRAVITY], atol=1e-12)
    moment = np.cross(pl - c, f[0]) + np.cross(pr - c, f[1]) + t.sum(axis=0)
    np.testing.assert_allclose(moment, 0, atol=1e-12)
    # The lever rule: the hand nearer the CoM along their line takes more.
    nearer = int(np.argmin([abs(c[1] - pl[1]), abs(c[1] - pr[1])]))
    assert f[nearer, 2] >= f[1 - nearer, 2]


def test_centred_object_splits_evenly_without_torque():
    f, t = hand_wrenches(np.array([0.3, 0.2, 0.9]), np.array([0.3, -0.2, 0.9]),
                         np.array([0.3, 0.0, 0.9]))
    np.testing.assert_allclose(f[:, 2], GRAVITY / 2)
    np.testing.assert_allclose(t, 0, atol=1e-12)


def test_arm_torques_match_finite_differences_of_the_hands(short_dataset):
    """Each arm joint's torque per kg is the virtual work of the hands' wrenches:
    d/dq of f·p(q) plus t·ω(q) at the grasp points, by central differences."""
    from datagen.sim.rig import RigConfig
    from datagen.sim.scene import build_scene
    from learning.motion import load_motions
    from learning.train import dataset_build

    build = dataset_build(short_dataset)
    frame = load_motions(short_dataset)[0].at(40)
    load = static_arm_load(build, [frame])
    scene = build_scene(build, config=RigConfig(), object_pos=frame["object_pose"][:3],
                        object_quat=frame["object_pose"][3:], mass=1.0)
    rig, m = scene.rig, scene.rig.model
    d = mujoco.MjData(m)
    a, oq = rig.root_qpos_adr, scene.object_qpos_adr
    d.qpos[a:a + 7] = frame["root_pose"]
    d.qpos[rig.qpos_adr] = frame["joint_pos"]
    d.qpos[oq:oq + 7] = frame["object_pose"]
    mujoco.mj_kinematics(m, d)
    sites = d.site_xpos[scene.grasp_site_ids].copy()
    f, t = hand_wrenches(sites[0], sites[1], d.xipos[scene.object_body].copy())
    # Each grasp point fixed in its hand's frame.
    local = [d.xmat[h].reshape(3, 3).T @ (sites[i] - d.xpos[h])
             for i, h in enumerate(rig.hand_ids)]
    q0 = d.qpos.copy()

    def hands(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        return ([d.xpos[h] + d.xmat[h].reshape(3, 3) @ local[i]
                 for i, h in enumerate(rig.hand_ids)],
                [d.xmat[h].reshape(3, 3).copy() for h in rig.hand_ids])

    eps = 1e-6
    fd = np.zeros(len(ARMS))
    for k, j in enumerate(ARMS):
        qp, qm = q0.copy(), q0.copy()
        qp[rig.qpos_adr[j]] += eps
        qm[rig.qpos_adr[j]] -= eps
        (pp, rp), (pm, rm) = hands(qp), hands(qm)
        for h in range(2):
            w = np.zeros(3)
            mujoco.mju_mat2Quat(quat := np.zeros(4), (rp[h] @ rm[h].T).ravel())
            mujoco.mju_quat2Vel(w, quat, 1.0)  # rotation vector over 2 eps
            fd[k] += f[h] @ (pp[h] - pm[h]) / (2 * eps) + t[h] @ w / (2 * eps)
    np.testing.assert_allclose(load.torque_per_kg, np.abs(fd), rtol=1e-4, atol=1e-5)
    # The heaviest mass is where the limiting joint reaches its effort limit.
    j = ARMS.index(g1.JOINT_NAMES.index(load.limiting_joint))
    assert load.max_mass * load.torque_per_kg[j] == pytest.approx(load.effort[j])
    assert load.explain(load.max_mass * 0.99) == ""
    assert load.limiting_joint in load.explain(load.max_mass * 1.5)
