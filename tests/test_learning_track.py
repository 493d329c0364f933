"""Stage 2: tracking terms, the tracker observation, the tracking env, the tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from datagen.sim import g1
from datagen.sim.rotations import quat_mul, quat_rotate, yaw_quat
from learning import terms

ID = np.array([1.0, 0.0, 0.0, 0.0])


# -- terms on hand-built states ---------------------------------------------------------
def test_exp_sq_is_one_at_zero_error_and_known_elsewhere():
    assert terms.exp_sq(np.zeros(3), 0.3).tolist() == [1.0, 1.0, 1.0]
    np.testing.assert_allclose(terms.exp_sq(np.array([0.09]), 0.3), np.exp(-1.0))
    np.testing.assert_allclose(terms.exp_sq(np.array([0.04]), 0.4), np.exp(-0.25))


def test_mean_squared_errors_over_bodies():
    a = np.zeros((1, 2, 3))
    b = np.zeros((1, 2, 3))
    b[0, 0] = [0.3, 0.4, 0.0]  # 0.25 m²; body 1 exact
    np.testing.assert_allclose(terms.mean_sq_distance(a, b), [0.125])
    q = np.tile(ID, (1, 2, 1))
    half = np.array([np.cos(0.25), np.sin(0.25), 0, 0])  # 0.5 rad about x
    qr = q.copy()
    qr[0, 1] = half
    np.testing.assert_allclose(terms.mean_sq_angle(q, qr), [0.125])


def test_aligned_reference_is_identity_when_anchors_coincide():
    rng = np.random.default_rng(0)
    ap, aq = rng.normal(size=(3, 3)), np.tile(ID, (3, 1))
    bp, bq = rng.normal(size=(3, 5, 3)), np.tile(ID, (3, 5, 1))
    pos, quat = terms.align_reference_bodies(ap, aq, ap, aq, bp, bq)
    np.testing.assert_allclose(pos, bp, atol=1e-12)
    np.testing.assert_allclose(quat, bq, atol=1e-12)


def test_aligned_reference_follows_the_robot_anchor_in_xy_and_yaw_only():
    ref_anchor = np.array([[1.0, 2.0, 0.9]])
    ref_q = np.array([yaw_quat(0.3)])
    body = ref_anchor[:, None] + np.array([[[0.5, 0.0, -0.4]]])
    robot_anchor = np.array([[-3.0, 0.5, 0.7]])
    robot_q = np.array([yaw_quat(0.3 + np.pi / 2)])
    pos, quat = terms.align_reference_bodies(robot_anchor, robot_q, ref_anchor, ref_q, body,
                                             np.array([[ref_q[0]]]))
    # The offset turns by +90° about z; the height stays the reference's.
    expected = np.array([-3.0, 0.5, 0.9]) + quat_rotate(yaw_quat(np.pi / 2),
                                                        np.array([0.5, 0.0, -0.4]))
    np.testing.assert_allclose(pos[0, 0], expected, atol=1e-12)
    np.testing.assert_allclose(np.abs(quat[0, 0] @ robot_q[0]), 1.0, atol=1e-12)


def test_tilt_deviation_and_undesired_contacts():
    tilt = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # 90° roll
    np.testing.assert_allclose(terms.tilt_deviation(ID[None], tilt[None]), [1.0], atol=1e-12)
    np.testing.assert_allclose(terms.tilt_deviation(ID[None], yaw_quat(1.0)[None]), [0.0],
                               atol=1e-12)
    c = np.array([[True, False, True], [False, False, False]])
    assert terms.undesired_contacts(c).tolist() == [2.0, 0.0]


# -- the tracker observation --------------------------------------------------------------
def _inputs(n=1, **kw):
    from datagen.sim.tracking_policy import TrackerInputs

    base = dict(root_quat=np.tile(ID, (n, 1)), root_lin_vel=np.zeros((n, 3)),
                root_ang_vel=np.zeros((n, 3)), joint_pos=np.tile(g1.DEFAULT_JOINT_POS, (n, 1)),
                joint_vel=np.zeros((n, 29)), anchor_pos=np.tile([0, 0, 1.0], (n, 1)),
                anchor_quat=np.tile(ID, (n, 1)),
                ref_joint_pos=np.tile(g1.DEFAULT_JOINT_POS, (n, 1)),
                ref_joint_vel=np.zeros((n, 29)), ref_anchor_pos=np.tile([0, 0, 1.0], (n, 1)),
                ref_anchor_quat=np.tile(ID, (n, 1)))
    base.update(kw)
    return TrackerInputs(**base)


def test_tracker_observation_layout_and_known_values():
    from datagen.sim.tracking_policy import (
        TRACKER_OBS_DIM,
        TRACKER_OBS_LAYOUT,
        observation_terms,
        tracker_observation,
    )

    assert TRACKER_OBS_DIM == 163
    t = observation_terms(_inputs(), np.zeros((1, 29)))
    assert [k for k, _ in TRACKER_OBS_LAYOUT] == list(t)
    np.testing.assert_allclose(t["ref_anchor_pos"], [[0, 0, 0]])
    np.testing.assert_allclose(t["ref_anchor_rot6d"], [[1, 0, 0, 1, 0, 0]])
    np.testing.assert_allclose(t["projected_gravity"], [[0, 0, -1]])
    # The reference torso 1 m ahead of a robot turned +90°: it is 1 m to the robot's right.
    q = yaw_quat(np.pi / 2)[None]
    t = observation_terms(_inputs(anchor_quat=q, ref_anchor_pos=np.array([[1.0, 0, 1.0]])),
                          np.zeros((1, 29)))
    np.testing.assert_allclose(t["ref_anchor_pos"], [[0, -1, 0]], atol=1e-12)
    assert tracker_observation(_inputs(n=3), np.zeros((3, 29))).shape == (3, 163)


# -- motions ----------------------------------------------------------------------------
def test_angular_velocity_of_a_constant_rate_rotation():
    from learning.motion import angular_velocity

    t = np.arange(50) / 50
    q = quat_mul(yaw_quat(0.7 * t), np.array([np.cos(0.2), np.sin(0.2), 0, 0]))
    w = angular_velocity(q, 50)
    np.testing.assert_allclose(w[1:-1], np.tile([0, 0, 0.7], (48, 1)), atol=1e-9)


@pytest.fixture(scope="module")
def motions(short_dataset):
    from learning.motion import load_motions

    return load_motions(short_dataset)


def test_body_kinematics_velocities_match_finite_differences(motions):
    from datagen.sim.kinematics import body_poses
    from learning.track_env import TRACKED_BODIES

    mo = motions[0]
    mo.add_body_kinematics(TRACKED_BODIES)
    k = 60
    pos, _ = body_poses(mo.arrays["root_pose"][k - 1:k + 2], mo.arrays["joint_pos"][k - 1:k + 2],
                        bodies=list(TRACKED_BODIES))
    np.testing.assert_allclose(mo.arrays["body_pos"][k], pos[1])
    np.testing.assert_allclose(mo.arrays["body_lin_vel"][k], (pos[2] - pos[0]) * 25, atol=1e-9)
    # The anchor in the motion library is the torso the dataset recorded.
    a = TRACKED_BODIES.index(g1.ANCHOR_BODY)
    np.testing.assert_allclose(mo.arrays["body_pos"][:, a], mo.arrays["anchor_pose"][:, :3],
                               atol=1e-6)


def test_resampling_a_100_fps_dataset_to_the_control_rate(short_dataset, tmp_path):
    import shutil

    from learning.motion import load_motions

    src = tmp_path / "fast"
    shutil.copytree(short_dataset, src)
    info = json.loads((src / "meta" / "info.json").read_text())
    info["fps"] = 100
    (src / "meta" / "info.json").write_text(json.dumps(info))
    slow = load_motions(short_dataset)[0]
    fast = load_motions(src)[0]
    # Read as 100 fps, the same frames last half as long: every other one is kept.
    assert fast.length == (slow.length - 1) // 2 + 1
    np.testing.assert_allclose(fast.arrays["joint_pos"], slow.arrays["joint_pos"][::2],
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(fast.arrays["root_pose"][:, 3:], axis=1), 1.0)


# -- the environment ------------------------------------------------------------------
@pytest.fixture(scope="module")
def env(motions):
    from learning.track_env import TrackEnv, track_config

    e = TrackEnv(motions, track_config(num_envs=3, threads=1), evaluate=True)
    yield e
    e.close()


def test_reference_at_t_is_what_the_dataset_holds(env, short_dataset):
    frames = pd.concat(pd.read_parquet(f) for f in sorted((short_dataset / "data")
                                                           .rglob("*.parquet")))
    env.reset(np.arange(3), motion_ids=np.array([0, 1, 1]), starts=np.array([0, 10, 40]))
    for _ in range(7):
        env.step(torch.zeros(3, 29))
    ref = env.ref()
    for e, (ep, t) in enumerate([(0, 7), (1, 17), (1, 47)]):
        row = frames[(frames.episode_index == env.motions[ep].episode_index)
                     & (frames.frame_index == t)].iloc[0]
        np.testing.assert_allclose(ref["joint_pos"][e], row["observation.state"], atol=1e-6)
        np.testing.assert_allclose(ref["root_pose"][e], row["observation.root_pose"], atol=1e-6)


def test_reset_puts_the_robot_on_the_reference_and_rewards_are_near_max(env):
    env.reset(np.arange(3), motion_ids=np.array([0, 0, 1]), starts=np.array([5, 50, 20]))
    env.obs = env._observe()
    st, ref = env.state, env.ref_now
    np.testing.assert_allclose(st["joint_pos"], ref["joint_pos"], atol=1e-9)
    np.testing.assert_allclose(st["body_pos"], ref["body_pos"], atol=1e-6)
    parts = env.reward_terms(st, ref, np.zeros((3, 29)), np.zeros((3, 29)))
    rc = env.cfg.reward
    for name in ("anchor_pos", "anchor_ori", "body_pos", "body_ori"):
        np.testing.assert_allclose(parts[name], getattr(rc, name)[0], rtol=1e-6)
    assert not any(v.any() for v in env.terminations(st, ref).values())
    obs = env.get_observations()["actor"].numpy()
    np.testing.assert_allclose(obs[:, 58:61], 0.0, atol=1e-5)  # ref torso at the robot's


def test_env_terminates_on_a_fall_and_resets(env):
    env.reset(np.arange(3), motion_ids=np.array([0, 0, 0]), starts=np.array([5, 5, 5]))
    s = env.sim.state()
    qpos, qvel = s.qpos.copy(), s.qvel.copy()
    qpos[1, 2] -= 0.4  # env 1: the pelvis (and torso) 0.4 m below the reference
    ctrl = np.zeros((3, env.rig.model.nu))
    ctrl[:, env.rig.ctrl_idx] = qpos[:, env.rig.qpos_adr]
    env.sim.reset(np.arange(3), qpos, qvel, ctrl)
    _, rew, done, extras = env.step(torch.zeros(3, 29))
    assert done.tolist() == [False, True, False]
    assert not extras["time_outs"][1]
    assert env.episode_length_buf.tolist() == [1, 0, 1]
    assert torch.isfinite(rew).all()
    assert env.recent_episodes(1) == [{"length_s": 0.02, "fell": True}]


def test_episode_times_out_at_the_reference_end(env):
    mo = env.motions[0]
    env.reset(np.arange(3), motion_ids=np.zeros(3, dtype=int),
              starts=np.full(3, mo.length - 3))
    dones = []
    for _ in range(2):
        _, _, d, ex = env.step(torch.zeros(3, 29))
        dones.append((d.tolist(), ex["time_outs"].tolist()))
    assert dones[-1] == ([True] * 3, [True] * 3)


def test_randomized_fields_reach_each_world(motions):
    from learning.track_env import TrackEnv, track_config

    e = TrackEnv(motions, track_config(num_envs=4, threads=2, seed=3))
    try:
        mus = [e.sim.model_of(i).geom_friction[e.foot_geoms[0], 0] for i in range(4)]
        np.testing.assert_allclose(mus, e.friction)
        assert len(set(np.round(mus, 6))) == 4
        lo, hi = e.cfg.dr.foot_friction
        assert all(lo <= m <= hi for m in mus)
    finally:
        e.close()


def test_config_errors_name_the_valid_choices():
    from learning.backends import make_backend
    from learning.sim_backend import BackendError
    from learning.track_env import TrackEnvError, track_config

    with pytest.raises(TrackEnvError, match="valid terms"):
        track_config(noise={"joint_psi": 0.1})
    with pytest.raises(BackendError, match="cpu, cuda, warp-cpu"):
        make_backend("tpu", None, 1, bodies=np.array([1]), contact_bodies=np.array([1]))


# -- the tiny run, export, and the rig replaying the export ------------------------------
def _three_episode_dataset(short_recipe_text, tmp_path) -> Path:
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe

    ds = tmp_path / "ds3"
    text = short_recipe_text.replace("episodes = 2", "episodes = 3")
    generate(parse_recipe(text, name="short3"), out=ds, workers=1, progress=False)
    return ds


@pytest.fixture(scope="module")
def ds3(short_recipe_text, tmp_path_factory) -> Path:
    return _three_episode_dataset(short_recipe_text, tmp_path_factory.mktemp("ds3"))


def test_tiny_base_run_trains_resumes_exports_and_replays(ds3, tmp_path):
    from datagen.sim.tracking_policy import TrackingPolicy
    from learning.motion import load_motions
    from learning.replay import replay
    from learning.train_base import TrainBaseError, train_base

    ds = ds3
    out = tmp_path / "run"
    lines: list[str] = []
    meta = train_base(datasets=[ds], out=out, iterations=2, envs=4, threads=1,
                      warm_start_iterations=2, progress=lines.append)
    assert (out / "model_2.pt").is_file() and (out / "policy.onnx").is_file()
    # The cloned actor is checkpointed, and the critic warm-up leaves it untouched.
    w0 = torch.load(out / "model_0.pt", weights_only=False)["actor_state_dict"]
    w2 = torch.load(out / "model_2.pt", weights_only=False)["actor_state_dict"]
    for k in w0:
        if "normalizer" not in k:
            assert torch.equal(w0[k], w2[k]), k
    assert meta.iterations == 2 and meta.extra["warm_start"]["iterations"] == 2
    assert any(x.startswith("iteration 2 ") and "env-steps/s" in x for x in lines)
    assert meta.held_out_episodes == {str(ds.resolve()): [1, 2]}
    with pytest.raises(TrainBaseError, match="--resume"):
        train_base(datasets=[ds], out=out, iterations=1, envs=4, threads=1)
    meta2 = train_base(datasets=[ds], out=out, iterations=1, envs=4, threads=1, resume=True,
                       progress=lines.append)
    assert meta2.iterations == 3 and (out / "model_3.pt").is_file()
    assert meta2.env_steps == meta.env_steps + 24 * 4
    assert len(meta2.extra["curve"]) == 2
    pol = TrackingPolicy(out / "policy.onnx")
    assert pol.meta["iterations"] == "3"
    mo = load_motions(ds, episodes=[2])[0]
    res, rec = replay(pol, mo, seconds=0.5, record=True)
    assert 0 < res.seconds <= 0.5 and np.isfinite(res.anchor_pos_error)
    assert rec["action"].shape == (int(res.seconds * 50), 29)
    # The exported graph equals the trained actor (normalizer included).
    from learning.ppo import make_runner
    from learning.track_env import TrackEnv, track_config
    from learning.train_base import base_ppo_config

    env = TrackEnv(load_motions(ds, episodes=[0]), track_config(num_envs=2, threads=1))
    runner = make_runner(env, base_ppo_config(), tmp_path / "chk", zero_last_layer=False)
    runner.load(str(out / "model_3.pt"))
    obs = env.get_observations()
    with torch.no_grad():
        want = runner.alg.get_policy()(obs).numpy()
    np.testing.assert_allclose(pol.infer(obs["actor"].numpy()), want, atol=1e-4)
    env.close()
    assert (out / "curves.png").stat().st_size > 1000
    # The tracker as Stage 3's frozen base: a zero residual replays it exactly.
    from learning.carry_env import CarryEnv, env_config
    from learning.train import dataset_build, resolve_base

    base = resolve_base(str(out))
    assert base.endswith("policy.onnx")
    motions, build = load_motions(ds, episodes=[0]), dataset_build(ds)
    cfg = env_config(num_envs=2, randomize=False, threads=1, base=base)
    a = CarryEnv(motions, build, cfg, eval_mass=1.0)
    b = CarryEnv(motions, build, cfg, eval_mass=1.0)
    for _ in range(10):
        a.step(torch.zeros(2, 29))
        b.physics(b.base_targets)
        b.episode_length_buf += 1
        b.update_base()
    np.testing.assert_array_equal(a.state["joint_pos"], b.state["joint_pos"])
    assert a.tracker_base is not None and a.tracker_base.path == Path(base)


def test_residual_training_refuses_a_base_that_is_not_a_tracker(tmp_path):
    from learning.train import TrainError, resolve_base

    with pytest.raises(TrainError, match="use loco"):
        resolve_base(str(tmp_path / "missing.onnx"))


def test_rig_refuses_an_onnx_that_is_not_a_haul_tracker(tmp_path):
    from datagen.sim.policy_config import builtin_policy
    from datagen.sim.tracking_policy import TrackingPolicy, TrackingPolicyError

    with pytest.raises(TrackingPolicyError, match="not a haul tracker"):
        TrackingPolicy(builtin_policy("ppo").onnx_path)
    bad = tmp_path / "junk.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(TrackingPolicyError, match="not a readable ONNX"):
        TrackingPolicy(bad)


def test_cli_rig_track_reports_a_bad_policy(tmp_path, short_dataset, capsys):
    from datagen.cli import main

    assert main(["rig", "track", str(tmp_path / "none.onnx"), "--dataset",
                 str(short_dataset)]) == 2
    assert "no tracker ONNX" in capsys.readouterr().err


def test_bench_train_reports_ratios_against_bare_physics():
    from learning.bench_train import bench_train

    doc = bench_train(envs=4, threads=1, iterations=1, seconds=0.3)
    assert doc["bare_mj_step_env_steps_per_s"] > 0
    assert 0 < doc["train_vs_bare"] and 0 < doc["rollout_vs_bare"]
    assert doc["train_env_steps_per_s"] <= doc["rollout_env_steps_per_s"] * 1.5


def test_cli_train_base_and_eval_report_bad_inputs(tmp_path, capsys):
    from datagen.cli import main

    assert main(["train", "base", "--dataset", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "r")]) == 2
    assert "not a haul dataset" in capsys.readouterr().err
    assert main(["train", "base", "--dataset", str(tmp_path), "--resume", str(tmp_path / "a"),
                 "--out", str(tmp_path / "b")]) == 2
    assert "different runs" in capsys.readouterr().err
    assert main(["train", "base", "--dataset", str(tmp_path), "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "cuda" in err or "not a haul dataset" in err
