"""The pretrained locomotion policy: observation layout, arm mask, walking."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.demos.walk import simulate_walk
from datagen.sim import g1
from datagen.sim.locomotion import LocomotionPolicy, RobotState
from datagen.sim.policy_config import PolicyConfigError, builtin_policy, resolve_policy


def _state(n=1, seed=0):
    rng = np.random.default_rng(seed)
    q = g1.DEFAULT_JOINT_POS + 0.1 * rng.standard_normal((n, 29))
    quat = rng.standard_normal((n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return RobotState(q, rng.standard_normal((n, 29)), quat, rng.standard_normal((n, 3)))


def test_observation_layout_is_sorted_terms_with_scales():
    pol = LocomotionPolicy(num_envs=1)
    pol.set_command(np.array([0.3, -0.1, 0.2]))
    pol._update_phase()
    s = _state()
    obs = pol.observe(s)[0]
    assert obs.shape == (100,)
    sl = pol.config.obs_slices()
    assert list(sl) == sorted(sl)
    np.testing.assert_allclose(obs[sl["base_ang_vel"]], 0.25 * s.root_ang_vel[0], rtol=1e-6)
    np.testing.assert_allclose(obs[sl["dof_vel"]], 0.05 * s.joint_vel[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        obs[sl["dof_pos"]], s.joint_pos[0] - g1.DEFAULT_JOINT_POS, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(obs[sl["command_lin_vel"]], [0.3, -0.1], rtol=1e-6)
    np.testing.assert_allclose(obs[sl["command_ang_vel"]], [0.2], rtol=1e-6)
    # First moving step after standing: the phases restart at (0, π).
    np.testing.assert_allclose(obs[sl["sin_phase"]], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[sl["cos_phase"]], [1.0, -1.0], atol=1e-6)
    pol._update_phase()
    dphi = 2 * np.pi * 0.02
    np.testing.assert_allclose(
        pol.observe(s)[0][sl["sin_phase"]], np.sin([dphi, -np.pi + dphi]), atol=1e-6
    )
    # Gravity in the body frame of an upright robot is (0, 0, -1).
    up = RobotState(s.joint_pos, s.joint_vel, np.array([[1.0, 0, 0, 0]]), s.root_ang_vel)
    np.testing.assert_allclose(pol.observe(up)[0][sl["projected_gravity"]], [0, 0, -1], atol=1e-7)


def test_phase_held_at_pi_when_standing():
    pol = LocomotionPolicy(num_envs=2)
    pol.set_command(np.array([[0.0, 0, 0], [0.5, 0, 0]]))
    for _ in range(7):
        pol._update_phase()
    np.testing.assert_allclose(pol.phase[0], [np.pi, np.pi])
    assert np.all(np.abs(pol.phase[1]) <= np.pi)
    np.testing.assert_allclose(pol.phase[1, 1] - pol.phase[1, 0], -np.pi, atol=1e-9)


def test_one_env_gait_phase_follows_the_batched_one():
    # A single env advances its phase in Python floats, several in arrays:
    # through starts, stops and turns the two agree.
    rng = np.random.default_rng(2)
    one, many = LocomotionPolicy(num_envs=1), LocomotionPolicy(num_envs=3)
    for k in range(300):
        cmd = rng.uniform(-0.5, 0.5, 3) * (k % 60 > 20)
        one.set_command(cmd[None])
        many.set_command(np.tile(cmd, (3, 1)))
        one._update_phase()
        many._update_phase()
        np.testing.assert_allclose(one.phase[0], many.phase[0], rtol=0, atol=1e-12)
        assert one.standing[0] == many.standing[0]


def test_arm_mask_removes_arm_state():
    masked = LocomotionPolicy(num_envs=1, arm_mask=True)
    plain = LocomotionPolicy(num_envs=1, arm_mask=False)
    s1 = _state(seed=1)
    s2 = _state(seed=1)
    arms = list(g1.ARM_JOINTS)
    s2.joint_pos[:, arms] += 0.7
    s2.joint_vel[:, arms] -= 3.0
    np.testing.assert_array_equal(masked.observe(s1), masked.observe(s2))
    assert not np.allclose(plain.observe(s1), plain.observe(s2))
    # Legs still observed when masked.
    s3 = _state(seed=1)
    s3.joint_pos[:, 3] += 0.2
    assert not np.allclose(masked.observe(s1), masked.observe(s3))


def test_batched_inference_equals_single():
    pol = LocomotionPolicy(num_envs=4)
    s = _state(n=4, seed=3)
    obs = pol.observe(s)
    batched = pol.infer(obs)
    single = np.concatenate([pol.infer(obs[i : i + 1]) for i in range(4)])
    np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-5)


def test_commands_clamped_and_strict_errors():
    pol = LocomotionPolicy(num_envs=1)
    got = pol.set_command(np.array([3.0, 0.0, -5.0]))
    np.testing.assert_allclose(got[0], [1.0, 0.0, -1.0])
    with pytest.raises(PolicyConfigError, match="outside the policy's ranges"):
        pol.set_command(np.array([3.0, 0.0, 0.0]), strict=True)


def test_bad_policy_inputs(tmp_path):
    with pytest.raises(PolicyConfigError, match="neither a built-in"):
        resolve_policy(str(tmp_path / "missing.onnx"))
    bad = tmp_path / "junk.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(PolicyConfigError, match="cannot load ONNX"):
        resolve_policy(str(bad))
    onnx = builtin_policy("ppo").onnx_path
    toml = tmp_path / "short.toml"
    toml.write_text(
        f'onnx = "{onnx}"\n[[obs]]\nname = "dof_pos"\n[[obs]]\nname = "dof_vel"\nscale = 0.05\n'
    )
    with pytest.raises(PolicyConfigError, match="takes 100 observation values.*describes 58"):
        resolve_policy(str(toml))
    toml.write_text(f'onnx = "{onnx}"\nobs = []\ncolour = "red"\n')
    with pytest.raises(PolicyConfigError, match="unknown keys"):
        resolve_policy(str(toml))


def test_policy_toml_reproduces_builtin(tmp_path):
    cfg = builtin_policy("ppo")
    lines = [f'onnx = "{cfg.onnx_path}"', "action_scale = 0.25"]
    for t in cfg.obs:
        lines += ["[[obs]]", f'name = "{t.name}"', f"scale = {t.scale}"]
    (tmp_path / "p.toml").write_text("\n".join(lines) + "\n")
    custom = resolve_policy(str(tmp_path / "p.toml"))
    s = _state(seed=5)
    a = LocomotionPolicy(cfg).act(s)
    b = LocomotionPolicy(custom).act(s)
    np.testing.assert_allclose(a, b)


@pytest.mark.parametrize("arms", ["default", "carry"])
def test_walks_half_a_metre_per_second(arms):
    r = simulate_walk((0.5, 0.0, 0.0), seconds=10.0, arms=arms)
    assert not r.fell
    assert r.min_pelvis_height > 0.6
    assert abs(r.distance - 5.0) < 0.25 * 5.0, r.distance
    assert r.heading_drift < 0.3


def test_stands_on_zero_command():
    r = simulate_walk((0.0, 0.0, 0.0), seconds=10.0)
    assert not r.fell and r.min_pelvis_height > 0.6
    assert r.distance < 0.3


def test_fastsac_policy_walks():
    r = simulate_walk((0.5, 0.0, 0.0), seconds=6.0, policy="fastsac")
    assert not r.fell and r.distance > 1.5
