"""CarryEnv on the simulation backend: welds, grip release, per-world mass and
resets, and the native backend's carry features on a small scene."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import torch

from learning.sim_backend import BackendError, NativeBackend

HANGING = """<mujoco><option timestep="0.005"/><worldbody>
  <body name="hand" pos="0 0 1" mocap="true"><geom size="0.02" contype="0" conaffinity="0"/>
  </body>
  <body name="load" pos="0 0 1"><freejoint/><site name="grip"/>
    <geom size="0.05" mass="1" contype="0" conaffinity="0"/></body>
  </worldbody>
  <equality><weld name="g" body1="hand" body2="load"/></equality></mujoco>"""


def _hanging(n: int, **kw) -> tuple[mujoco.MjModel, NativeBackend]:
    m = mujoco.MjModel.from_xml_string(HANGING)
    load = m.body("load").id
    return m, NativeBackend(m, n, bodies=np.array([load]), contact_bodies=np.zeros(0, int),
                            threads=2, root_body=load, **kw)


def test_native_backend_weld_forces_follow_each_worlds_mass():
    """Two worlds of a load hanging from a weld, 5 and 15 kg: each weld carries
    its own world's weight; switched off in one world, only that load falls."""
    m, sim = _hanging(2)
    load = m.body("load").id
    masses = np.array([5.0, 15.0])
    sim.set_model_field([0, 1], "body_mass", load, masses)
    sim.set_model_field([0, 1], "body_inertia", load, masses[:, None] * m.body_inertia[load])
    sim.forward([0, 1])
    for _ in range(100):
        sim.step(np.zeros((2, 0)), 4)  # settle
    w = sim.weld_wrenches([0], [m.site("grip").id])
    np.testing.assert_allclose(w[:, 0, 0], masses * 9.81, rtol=1e-3)
    np.testing.assert_allclose(w[:, 0, 1], 0.0, atol=1e-6)  # held at its centre
    assert sim.eq_active([0]).tolist() == [[True], [True]]
    sim.set_eq_active([1], [0], np.array([[False]]))
    assert sim.eq_active([0]).tolist() == [[True], [False]]
    z0 = sim.state().xpos[:, 0, 2].copy()
    for _ in range(25):
        sim.step(np.zeros((2, 0)), 4)
    z = sim.state().xpos[:, 0, 2]
    np.testing.assert_allclose(z[0], z0[0], atol=1e-4)  # still held
    assert z[1] < z0[1] - 0.3  # free: 0.5 s of falling
    assert sim.weld_wrenches([0], [m.site("grip").id])[1, 0, 0] == 0.0
    with pytest.raises(BackendError, match="eq_data"):
        sim.set_model_field([0], "actuator_gear", 0, [1.0])
    sim.close()


def test_native_backend_reset_of_one_world_leaves_the_other():
    m, sim = _hanging(2)
    sim.set_eq_active([0, 1], [0], np.zeros((2, 1), dtype=bool))
    for _ in range(10):
        sim.step(np.zeros((2, 0)), 4)
    before = sim.state().qpos[0].copy(), sim.state().qvel[0].copy()
    sim.reset([1], m.qpos0[None], np.zeros((1, m.nv)), np.zeros((1, 0)))
    s = sim.state()
    np.testing.assert_array_equal(s.qpos[0], before[0])
    np.testing.assert_array_equal(s.qvel[0], before[1])
    np.testing.assert_array_equal(s.qpos[1], m.qpos0)
    assert sim.eq_active([0]).tolist() == [[False], [True]]  # the reset world's weld is back
    sim.close()


def test_backend_refresh_recomputes_kinematics_after_the_last_step():
    """``refresh=False`` leaves body poses as the last step's forward pass saw
    them (one physics step behind the positions); True brings them up to date."""
    fresh, stale = _hanging(1)[1], _hanging(1, refresh=False)[1]
    for sim in (fresh, stale):
        sim.set_eq_active([0], [0], np.zeros((1, 1), dtype=bool))
        for _ in range(5):
            sim.step(np.zeros((1, 0)), 4)
    assert np.array_equal(fresh.state().qpos, stale.state().qpos)
    z_qpos = fresh.state().qpos[0, 2]
    np.testing.assert_allclose(fresh.state().xpos[0, 0, 2], z_qpos)
    assert stale.state().xpos[0, 0, 2] > z_qpos + 1e-4  # falling: the stale pose is higher


def test_unknown_backends_are_refused_with_the_choices():
    from learning.backends import make_backend
    from learning.carry_env import CarryEnvConfig

    m = mujoco.MjModel.from_xml_string(HANGING)
    with pytest.raises(BackendError, match="choose one of cpu, cuda, warp-cpu"):
        make_backend("gpu", m, 1, bodies=np.array([1]), contact_bodies=np.zeros(0, int))
    with pytest.raises(ValueError, match="unknown backend 'gpu'; choose one of cpu, cuda"):
        CarryEnvConfig(backend="gpu")


# -- CarryEnv ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def parts(short_dataset):
    from learning.motion import load_motions
    from learning.train import dataset_build

    return load_motions(short_dataset), dataset_build(short_dataset)


def _env(parts, n=2, **cfg):
    from learning.carry_env import CarryEnv, env_config

    motions, build = parts
    eval_mass = cfg.pop("eval_mass", 1.0)
    return CarryEnv(motions, build, env_config(num_envs=n, randomize=False, threads=1, **cfg),
                    eval_mass=eval_mass)


def _object_in_hand(env) -> np.ndarray:
    """The object's position in the left hand's frame, per world."""
    from datagen.sim.rotations import quat_rotate_inverse

    s = env.sim.state()
    return quat_rotate_inverse(s.xquat[:, 2], s.xpos[:, 1] - s.xpos[:, 2])


def test_weld_holds_a_1_kg_object_in_the_hands_for_a_second(parts):
    env = _env(parts, n=1)
    env.reset_to(np.array([0]), np.array([0]))  # the reference's start: standing
    held = _object_in_hand(env)
    drift = 0.0
    for _ in range(50):
        _, _, done, _ = env.step(torch.zeros(1, 29))
        assert not done.any()
        drift = max(drift, float(np.linalg.norm(_object_in_hand(env) - held)))
    assert drift < 0.01, drift
    assert not env.dropped.any() and env.sim.eq_active(env.scene.weld_ids).all()
    assert 0.0 < env.last_metrics["grip_load"][0] < 0.5  # a real, light load
    env.close()


def test_grip_lets_go_of_a_heavy_object_and_other_worlds_carry_on(parts):
    """World 1 at 40 kg (about 200 N a hand once the soft welds have taken the
    load) drops it after the grace period and restarts; world 0 (1 kg) steps
    exactly as in an env where both worlds carry 1 kg."""
    from learning.carry_env import GRIP_GRACE_STEPS

    heavy, light = _env(parts), _env(parts)
    heavy.reset_to(np.array([0, 0]), np.array([0, 0]), masses=np.array([1.0, 40.0]))
    light.reset_to(np.array([0, 0]), np.array([0, 0]))
    assert heavy.sim.model_of(1).body_mass[heavy.scene.object_body] == 40.0
    assert heavy.sim.model_of(0).body_mass[heavy.scene.object_body] == 1.0
    # Past the grace period, physics alone (no reset): the heavy world's grip lets go.
    heavy.episode_length_buf[:] = GRIP_GRACE_STEPS
    for _ in range(30):
        heavy.physics(heavy.base_targets)
        if heavy.dropped[1]:
            break
    welds = heavy.scene.weld_ids
    assert heavy.dropped.tolist() == [False, True]
    assert not heavy.sim.eq_active(welds)[1].all() and heavy.sim.eq_active(welds)[0].all()
    assert heavy.grip_load[1].max() > 1.0 > heavy.grip_load[0].max()
    # Stepped alike, the heavy world ends by a drop and is reset; world 0 is untouched.
    heavy.reset_to(np.array([0, 0]), np.array([0, 0]), masses=np.array([1.0, 40.0]))
    ends = []
    for _ in range(GRIP_GRACE_STEPS + 30):
        _, _, done, _ = heavy.step(torch.zeros(2, 29))
        light.step(torch.zeros(2, 29))
        ends.append(done.numpy().copy())
        np.testing.assert_array_equal(heavy.state["joint_pos"][0], light.state["joint_pos"][0])
        np.testing.assert_array_equal(heavy.state["object_pose"][0],
                                      light.state["object_pose"][0])
    ends = np.array(ends)
    assert not ends[:, 0].any() and ends[:, 1].any()
    assert int(np.argmax(ends[:, 1])) >= GRIP_GRACE_STEPS  # never during the grace period
    (ep,) = heavy.ended_episodes
    assert ep["dropped"] and ep["failed"] and ep["mass"] == 40.0
    # Reset at the env's own mass, the world holds again.
    assert heavy.mass[1] == 1.0 and heavy.sim.eq_active(heavy.scene.weld_ids)[1].all()
    heavy.close()
    light.close()


def test_grip_checks_on_the_backend_threads_step_as_checks_between_passes(parts):
    """The native backend's per-world grip checks (on its threads, between physics
    steps) give the trajectories of stepping every world and checking them all
    in between: weak grips and random residuals, so hands let go and worlds reset."""
    from learning.grasp import GripStrength

    motions, build = parts
    envs = []
    for world_checks in (True, False):
        from learning.carry_env import CarryEnv, env_config

        env = CarryEnv(motions, build, env_config(
            num_envs=3, threads=2, grip=GripStrength(force=40.0, torque=4.0),
            curriculum={"start": 2.0}))
        env._world_checks = world_checks
        envs.append(env)
    rng = np.random.default_rng(3)
    for _ in range(40):
        a = torch.as_tensor(rng.normal(0.0, 0.5, (3, 29)), dtype=torch.float32)
        (obs_a, rew_a, done_a, _), (obs_b, rew_b, done_b, _) = (e.step(a) for e in envs)
        np.testing.assert_array_equal(obs_a["critic"].numpy(), obs_b["critic"].numpy())
        np.testing.assert_array_equal(rew_a.numpy(), rew_b.numpy())
        np.testing.assert_array_equal(done_a.numpy(), done_b.numpy())
        np.testing.assert_array_equal(envs[0].grip_load, envs[1].grip_load)
        np.testing.assert_array_equal(envs[0].sim.state().qpos, envs[1].sim.state().qpos)
    ended = envs[0].ended_episodes
    assert ended == envs[1].ended_episodes
    assert any(ep["dropped"] for ep in ended)
    for e in envs:
        e.close()


def test_ended_episodes_are_bounded(parts):
    from learning.carry_env import ENDED_KEPT

    env = _env(parts, n=4, max_path_error=1e-6, eval_mass=None)  # every step ends every episode
    for _ in range(ENDED_KEPT // 4 + 5):
        _, _, done, extras = env.step(torch.zeros(4, 29))
        assert done.all()
    eps = env.ended_episodes
    assert len(eps) == ENDED_KEPT and all(e["off_path"] for e in eps)
    assert extras["log"]["/carry/off_path_rate"] == 1.0
    env.close()


def test_an_ended_steps_metrics_hold_its_poses_from_before_the_reset(parts):
    env = _env(parts, n=2)
    for _ in range(30):  # off the reset pose
        env.step(torch.zeros(2, 29))
    env.limits = dataclasses.replace(env.limits, max_path_error=1e-6)  # this step ends both
    _, _, done, _ = env.step(torch.zeros(2, 29))
    assert done.all()
    m = env.last_metrics
    after = env.state
    # The reset moved both worlds back to a reference start; the metrics kept
    # where the step left them.
    assert not np.allclose(m["object_quat"], after["object_pose"][:, 3:7])
    np.testing.assert_allclose(np.linalg.norm(m["object_quat"], axis=1), 1.0, atol=1e-9)
    env.close()


def test_reset_to_refuses_a_batch_of_the_wrong_size(parts):
    env = _env(parts)
    with pytest.raises(ValueError, match="one motion, start and mass per world"):
        env.reset_to(np.array([0]), np.array([0]))
    env.close()


def test_bench_carry_reports_stage3_ratios_against_bare_physics(short_dataset):
    from learning.bench_train import bench_carry

    doc = bench_carry(dataset=short_dataset, envs=4, threads=1, iterations=1, seconds=0.3,
                      profile=True)
    assert doc["carry_bare_mj_step_env_steps_per_s"] > 0
    # The profile's parts share the timed iterations' wall time among them.
    shares = doc["carry_profile_shares"]
    assert shares["total_s"] > 0
    assert sum(v for k, v in shares.items() if k != "total_s") == pytest.approx(1.0)
    for part in ("physics", "PPO update", "residual policy inference", "observation terms",
                 "reward and termination terms", "locomotion-prior inference (onnxruntime)"):
        assert shares[part] > 0, part
    assert 0 < doc["carry_rollout_vs_bare"] and 0 < doc["carry_train_vs_bare"]
    # A PPO iteration is a rollout plus an update: never faster than rollouts alone.
    assert doc["carry_train_env_steps_per_s"] <= doc["carry_rollout_env_steps_per_s"] * 1.5


def test_bench_carry_over_two_objects_steps_each_scene(frame_dataset3, tube_dataset3):
    from learning.bench_train import bench_carry

    doc = bench_carry(dataset=[frame_dataset3, tube_dataset3], envs=4, threads=2, iterations=1,
                      seconds=0.3, profile=True)
    assert doc["carry_objects"] == ["scaffold_frame", "scaffold_tube"]
    assert doc["carry_bare_mj_step_env_steps_per_s"] > 0 and doc["carry_train_vs_bare"] > 0
    # The objects' worlds step in the env's one joint pass: physics is charged to it.
    assert doc["carry_profile_shares"]["physics"] > 0.0
