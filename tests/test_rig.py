"""The G1 rig: joint order, gains and actuator constants agree everywhere."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from datagen.sim import g1
from datagen.sim.policy_config import builtin_policy, read_onnx_metadata
from datagen.sim.rig import PHYSICS_DT, RigBuilder, RigConfig, RigError


@pytest.fixture(scope="module")
def rig():
    return RigBuilder().compile()


def _first_mismatch(names, a, b, rtol=1e-6):
    for n, x, y in zip(names, a, b, strict=True):
        if not np.isclose(x, y, rtol=rtol, atol=1e-9):
            return f"{n}: {x} vs {y}"
    return None


def test_joint_order_matches_onnx_and_model(rig):
    meta = read_onnx_metadata(builtin_policy("ppo").onnx_path)
    assert list(meta["dof_names"]) == list(g1.JOINT_NAMES)
    m = rig.model
    model_joints = [m.joint(i).name for i in range(m.njnt) if m.jnt_type[i] != 0]
    assert model_joints == list(g1.JOINT_NAMES)


@pytest.mark.parametrize("policy", ["ppo", "fastsac"])
def test_onnx_gains_match_mjlab_constants(policy):
    cfg = builtin_policy(policy)
    c = g1.actuator_constants()
    bad = _first_mismatch(g1.JOINT_NAMES, cfg.kp, c.stiffness, rtol=1e-6)
    assert bad is None, f"kp disagrees with mjlab at {bad}"
    bad = _first_mismatch(g1.JOINT_NAMES, cfg.kd, c.damping, rtol=1e-6)
    assert bad is None, f"kd disagrees with mjlab at {bad}"


def test_compiled_actuators_match_constants(rig):
    m = rig.model
    c = g1.actuator_constants()
    pol = builtin_policy("ppo")
    jids = [m.joint(j).id for j in g1.JOINT_NAMES]
    dofs = m.jnt_dofadr[jids]
    checks = {
        "armature": (m.dof_armature[dofs], c.armature),
        "effort limit": (rig.effort_limit, c.effort_limit),
        "kp": (rig.kp, pol.kp),
        "kd": (rig.kd, pol.kd),
    }
    for what, (got, want) in checks.items():
        bad = _first_mismatch(g1.JOINT_NAMES, got, want)
        assert bad is None, f"compiled {what} disagrees at {bad}"
    assert m.opt.timestep == PHYSICS_DT
    # Each actuator drives the joint of the same name.
    for jn, a in zip(g1.JOINT_NAMES, rig.ctrl_idx, strict=True):
        assert m.actuator_trnid[a, 0] == m.joint(jn).id, jn


def test_effort_limits_are_the_g1_motor_ratings():
    c = g1.actuator_constants()
    by_name = dict(zip(g1.JOINT_NAMES, c.effort_limit, strict=True))
    assert by_name["left_knee_joint"] == 139.0
    assert by_name["left_hip_pitch_joint"] == 88.0
    assert by_name["left_wrist_yaw_joint"] == 5.0
    assert by_name["left_ankle_pitch_joint"] == 50.0
    assert by_name["left_elbow_joint"] == 25.0


def test_position_actuator_is_pd(rig):
    d = rig.make_data()
    rig.reset(d)
    target = g1.DEFAULT_JOINT_POS + 0.01
    rig.set_targets(d, target)
    d.qvel[rig.qvel_adr] = 0.1
    mujoco.mj_forward(rig.model, d)
    q, qd = rig.joint_pos(d), rig.joint_vel(d)
    expect = np.clip(rig.kp * (target - q) - rig.kd * qd, -rig.effort_limit, rig.effort_limit)
    np.testing.assert_allclose(rig.joint_torques(d), expect, rtol=1e-9, atol=1e-9)


def test_hooks_site_friction_and_errors():
    b = RigBuilder()
    b.add_site("torso_link", "probe", pos=(0.1, 0, 0))
    b.set_floor_friction(0.4)
    rig = b.compile()
    assert rig.model.site("probe").id >= 0
    assert rig.model.geom_friction[rig.floor_geom, 0] == pytest.approx(0.4)
    with pytest.raises(RigError, match="no body 'nope'"):
        RigBuilder().add_site("nope", "x")
    with pytest.raises(RigError, match="floor_friction"):
        RigConfig(floor_friction=-1)


def test_default_pose_stands_on_floor(rig):
    d = rig.make_data()
    rig.reset(d)
    foot_z = d.xpos[rig.foot_ids, 2]
    # ankle-roll bodies sit ~4 cm above their soles.
    assert np.all(np.abs(foot_z - 0.04) < 0.03), foot_z


def test_motor_constants_match_mjlab():
    from mjlab.asset_zoo.robots.unitree_g1 import g1_constants as c

    per_motor = {
        "5020": (c.ACTUATOR_5020, 1.0),
        "7520_14": (c.ACTUATOR_7520_14, 1.0),
        "7520_22": (c.ACTUATOR_7520_22, 1.0),
        "4010": (c.ACTUATOR_4010, 1.0),
        "waist": (c.ACTUATOR_5020, 2.0),
        "ankle": (c.ACTUATOR_5020, 2.0),
    }
    for name, (act, n) in per_motor.items():
        arm, eff, vel = g1.MOTORS[name]
        assert arm == pytest.approx(act.reflected_inertia * n, rel=1e-12), name
        assert eff == pytest.approx(act.effort_limit * n), name
        assert vel == pytest.approx(act.velocity_limit), name
    assert g1.NATURAL_FREQ == c.NATURAL_FREQ and g1.DAMPING_RATIO == c.DAMPING_RATIO
    assert g1.g1_xml_path() == c.G1_XML
    # mjlab's per-actuator-group gains, joint by joint.
    import re

    consts = g1.actuator_constants()
    for cfg in c.G1_ARTICULATION.actuators:
        for i, jn in enumerate(g1.JOINT_NAMES):
            if any(re.fullmatch(p, jn) for p in cfg.target_names_expr):
                assert consts.stiffness[i] == pytest.approx(cfg.stiffness, rel=1e-12), jn
                assert consts.damping[i] == pytest.approx(cfg.damping, rel=1e-12), jn
                assert consts.effort_limit[i] == pytest.approx(cfg.effort_limit), jn
                assert consts.armature[i] == pytest.approx(cfg.armature, rel=1e-12), jn


def _ankle_roll_peak(integrator: str, steps: int = 2500) -> float:
    """Largest ankle-roll velocity, in standard deviations, sampled at the control
    instants of a walk with the arms on the carry pose."""
    from datagen.sim.carry_arms import carry_arm_targets, walk_step
    from datagen.sim.command_tracking import CommandTracker
    from datagen.sim.locomotion import LocomotionPolicy

    pol = builtin_policy("ppo")
    rig = RigBuilder(RigConfig(kp=pol.kp, kd=pol.kd, integrator=integrator)).compile()
    d = rig.make_data()
    rig.reset(d)
    loco = LocomotionPolicy(pol, num_envs=1, arm_mask=True)
    tracker = CommandTracker(1, dt=0.02)
    arms = carry_arm_targets()
    joints = [g1.JOINT_NAMES.index(j) for j in ("left_ankle_roll_joint",
                                                 "right_ankle_roll_joint")]
    v = []
    for _ in range(steps):
        walk_step(rig, d, loco, desired=np.array([[0.4, 0.0, 0.0]]), tracker=tracker,
                  arm_targets=arms)
        v.append(rig.joint_vel(d)[joints])
    v = np.array(v)[100:]
    return float((np.abs(v - v.mean(0)) / v.std(0)).max())


def test_implicitfast_integrator_removes_the_ankle_spikes_of_foot_strikes():
    rig = RigBuilder(RigConfig(integrator="implicitfast")).compile()
    assert rig.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert RigBuilder().compile().model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    with pytest.raises(RigError, match="choose one of implicitfast, euler"):
        RigConfig(integrator="rk4")
    # Explicit Euler at the 5 ms step resolves each foot strike in one step and
    # the ankle-roll velocity spikes past 10 standard deviations; with the PD
    # damping integrated implicitly it stays a few.
    peaks = {i: _ankle_roll_peak(i) for i in ("euler", "implicitfast")}
    assert peaks["euler"] > 10 and peaks["implicitfast"] < 6, peaks
