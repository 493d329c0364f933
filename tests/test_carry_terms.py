"""Stage-3 reward and termination terms on hand-built batched states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datagen.sim.rotations import yaw_quat
from learning.carry_terms import (
    REWARD_TERMS,
    CarryInputs,
    RewardConfig,
    TerminationLimits,
    carry_inputs,
    reward_terms,
    termination_terms,
    total_reward,
)
from learning.grasp import GripStrength, grip_check

N_J = 29


def _inputs(n: int = 1, **kw) -> CarryInputs:
    """Every error zero, the robot standing at 0.75 m, no action change."""
    base = dict(
        object_pos_error=np.zeros(n), object_rot_error=np.zeros(n), joint_error=np.zeros(n),
        anchor_rot_error=np.zeros(n), lin_vel_error=np.zeros(n), anchor_pos_error=np.zeros(n),
        pelvis_height=np.full(n, 0.75), action=np.zeros((n, N_J)),
        prev_action=np.zeros((n, N_J)), joint_pos=np.zeros((n, N_J)),
        joint_lo=np.full(N_J, -1.0), joint_hi=np.full(N_J, 1.0), grip_load=np.zeros((n, 2)),
        dropped=np.zeros(n, dtype=bool))
    base.update(kw)
    return CarryInputs(**base)


def test_reward_at_zero_error_is_the_sum_of_the_weights():
    parts = reward_terms(_inputs(), RewardConfig())
    assert list(parts) == list(REWARD_TERMS)
    # r_o = 1 + 0.5 at zero error, times 2; joint, anchor rotation and velocity 0.5 each.
    np.testing.assert_allclose(total_reward(parts), [2.0 * 1.5 + 0.5 + 0.5 + 0.5])
    assert parts["anchor_pos"][0] == 0.0 and parts["grip_load"][0] == 0.0  # off by default


def test_object_position_kernel_is_two_exp_of_e_over_a_tenth():
    e = np.array([0.0, 0.05, 0.1])
    parts = reward_terms(_inputs(3, object_pos_error=e), RewardConfig(lam_w=0.0))
    np.testing.assert_allclose(parts["object"], 2.0 * np.exp(-e / 0.1))
    np.testing.assert_allclose(parts["object"][2], 2.0 / math.e)
    # The orientation half: λw·exp(−e_θ/0.3 rad), 0.5·e⁻¹ at 0.3 rad.
    rot = reward_terms(_inputs(object_rot_error=np.array([0.3])), RewardConfig(object_weight=1.0))
    np.testing.assert_allclose(rot["object"], [1.0 + 0.5 * math.exp(-3.33 * 0.3)])


def test_gaussian_terms_and_penalties_at_known_errors():
    rc = RewardConfig(anchor_pos_weight=0.7, anchor_pos_sigma=0.5)
    a = np.zeros((1, N_J))
    a[0, :4] = 0.5  # ‖Δa‖² = 4 · 0.25 = 1
    q = np.zeros((1, N_J))
    q[0, 0], q[0, 1] = 1.25, -1.5  # 0.25 + 0.5 rad beyond the limits
    parts = reward_terms(_inputs(joint_error=np.array([1.0]), anchor_rot_error=np.array([0.4]),
                                 lin_vel_error=np.array([0.25]), anchor_pos_error=np.array([0.5]),
                                 action=a, joint_pos=q), rc)
    np.testing.assert_allclose(parts["joint"], [0.5 * math.exp(-1.0)])
    np.testing.assert_allclose(parts["anchor_rot"], [0.5 * math.exp(-1.0)])
    np.testing.assert_allclose(parts["lin_vel"], [0.5 * math.exp(-0.25)])
    np.testing.assert_allclose(parts["anchor_pos"], [0.7 * math.exp(-1.0)])
    np.testing.assert_allclose(parts["action_rate"], [-0.05])
    np.testing.assert_allclose(parts["joint_limit"], [-0.75])


def test_grip_load_penalty_at_a_known_wrench():
    """60 N and 4 N·m on a 100 N / 10 N·m grip: load 0.6 (the force); above an
    onset of 0.5 the penalty is ((0.6 − 0.5) / 0.5)² = 0.04 per hand."""
    strength = GripStrength(force=100.0, torque=10.0)
    wrench = np.array([[[60.0, 4.0], [20.0, 7.0]]])  # left: force-bound, right: torque-bound
    over, load, let_go = grip_check(wrench, np.ones((1, 2), dtype=bool), np.zeros((1, 2), int),
                                    strength)
    np.testing.assert_allclose(load, [[0.6, 0.7]])
    assert not let_go.any() and (over == 0).all()
    parts = reward_terms(_inputs(grip_load=load), RewardConfig(grip_load=2.0, grip_onset=0.5))
    np.testing.assert_allclose(parts["grip_load"], [-2.0 * (0.2**2 + 0.4**2)])


def test_grip_lets_go_after_hold_steps_overloaded_checks_in_a_row():
    strength = GripStrength(force=100.0, torque=10.0, hold_steps=2)
    over = np.zeros((2, 1), dtype=int)
    held = np.ones((2, 1), dtype=bool)
    heavy = np.array([[[150.0, 1.0]], [[150.0, 1.0]]])
    light = np.array([[[50.0, 1.0]], [[50.0, 1.0]]])
    over, _, let_go = grip_check(heavy, held, over, strength)
    assert (over == 1).all() and not let_go.any()  # an impact: one check only
    over, _, _ = grip_check(light, held, over, strength)
    assert (over == 0).all()  # the count starts again below the strength
    checked = np.array([[True], [False]])  # world 1 in its grace period: not checked
    for _ in range(2):
        over, load, let_go = grip_check(heavy, checked, over, strength)
    assert let_go[:, 0].tolist() == [True, False]
    assert over[:, 0].tolist() == [2, 0] and load[1, 0] == 0.0


def test_terminations_at_their_limits():
    lim = TerminationLimits()  # 0.25 m, 1 rad, pelvis 0.55 m, no path bound
    x = _inputs(5, object_pos_error=np.array([0.25, 0.2501, 0.0, 0.0, 0.0]),
                object_rot_error=np.array([0.0, 0.0, 1.01, 0.0, 0.0]),
                pelvis_height=np.array([0.75, 0.75, 0.75, 0.55, 0.549]),
                anchor_pos_error=np.full(5, 50.0))
    t = termination_terms(x, lim)
    assert set(t) == {"fell", "object_position", "object_rotation", "dropped", "off_path"}
    assert t["object_position"].tolist() == [False, True, False, False, False]
    assert t["object_rotation"].tolist() == [False, False, True, False, False]
    assert t["fell"].tolist() == [False, False, False, False, True]
    assert not t["off_path"].any()  # unbounded: 50 m off the path is no failure
    assert np.any(np.stack(list(t.values())), axis=0).tolist() == [False, True, True, False, True]


def test_path_bound_and_drop_end_an_episode():
    x = _inputs(3, anchor_pos_error=np.array([0.99, 1.01, 0.0]),
                dropped=np.array([False, False, True]))
    t = termination_terms(x, TerminationLimits(max_path_error=1.0))
    assert t["off_path"].tolist() == [False, True, False]
    assert t["dropped"].tolist() == [False, False, True]


def _pose(xy, yaw):
    q = yaw_quat(np.array([yaw]))[0]
    return np.array([xy[0], xy[1], 0.75, *q])


def _state(root, obj_offset_heading, yaw):
    """A robot at ``root`` and an object held ``obj_offset_heading`` ahead of it
    (in its heading frame), both with heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy, oz = obj_offset_heading
    obj = np.array([root[0] + c * ox - s * oy, root[1] + s * ox + c * oy, oz,
                    *yaw_quat(np.array([yaw]))[0]])
    return {"root_pose": root[None], "object_pose": obj[None], "anchor_pose": root[None],
            "root_vel": np.zeros((1, 6)), "joint_pos": np.zeros((1, N_J))}


@pytest.mark.parametrize("yaw", [0.0, 1.2])
def test_object_error_is_taken_in_each_robots_heading_frame(yaw):
    """The robot 2 m from its reference and turned: only the object's offset
    from where the hands should hold it counts (5 cm low)."""
    state = _state(_pose((2.0, -1.0), yaw), (0.4, 0.0, 0.87), yaw)
    ref = _state(_pose((0.0, 0.0), 0.0), (0.4, 0.0, 0.92), 0.0)
    x = carry_inputs(state, ref, action=np.zeros((1, N_J)), prev_action=np.zeros((1, N_J)),
                     joint_lo=np.full(N_J, -1.0), joint_hi=np.full(N_J, 1.0),
                     grip_load=np.zeros((1, 2)), dropped=np.zeros(1, dtype=bool))
    np.testing.assert_allclose(x.object_pos_error, [0.05], atol=1e-12)
    np.testing.assert_allclose(x.object_rot_error, [0.0], atol=1e-6)
    np.testing.assert_allclose(x.anchor_pos_error, [math.sqrt(5.0)])
    np.testing.assert_allclose(x.anchor_rot_error, [yaw], atol=1e-9)
    assert x.pelvis_height[0] == 0.75


def test_object_position_error_is_taken_at_the_given_point_of_the_object():
    from datagen.sim.rotations import quat_rotate
    from learning.terms import relative_object_errors

    rng = np.random.default_rng(3)
    n = 6
    root = np.tile([0.0, 0.0, 0.75, 1.0, 0.0, 0.0, 0.0], (n, 1))
    grip = np.array([-0.32, 0.0, 0.02])  # the grasp midpoint, well off the origin
    ref_q = rng.normal(size=(n, 4))
    ref_q /= np.linalg.norm(ref_q, axis=1, keepdims=True)
    ref = np.concatenate([rng.normal(size=(n, 3)) * 0.1 + [0.4, 0, 0.9], ref_q], axis=1)
    # The same object turned by 0.3 rad about a horizontal axis through the grip.
    half = 0.15
    turn = np.array([np.cos(half), 0.0, np.sin(half), 0.0])
    from datagen.sim.rotations import quat_mul

    q = quat_mul(np.broadcast_to(turn, (n, 4)), ref_q)
    grip_world = ref[:, :3] + quat_rotate(ref_q, grip)
    pos = grip_world - quat_rotate(q, grip)
    obj = np.concatenate([pos, q], axis=1)
    at_grip, rot = relative_object_errors(root, obj, root, ref, about=grip)
    at_origin, rot0 = relative_object_errors(root, obj, root, ref)
    np.testing.assert_allclose(at_grip, 0.0, atol=1e-12)
    np.testing.assert_allclose(rot, 0.3, atol=1e-9)
    np.testing.assert_array_equal(rot, rot0)
    # At the origin: the chord of a 0.3-rad arc of the lever arm off the turn's
    # (world y) axis.
    lever = quat_rotate(ref_q, grip)
    np.testing.assert_allclose(at_origin, 2 * np.hypot(lever[:, 0], lever[:, 2]) * np.sin(0.15),
                               rtol=1e-9)
    assert at_origin.min() > 0.02
    # A pure shift is the same wherever it is measured.
    shifted = ref.copy()
    shifted[:, :3] += [0.05, -0.02, 0.01]
    a, _ = relative_object_errors(root, shifted, root, ref, about=grip)
    b, _ = relative_object_errors(root, shifted, root, ref)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a, np.linalg.norm([0.05, -0.02, 0.01]), rtol=1e-12)
