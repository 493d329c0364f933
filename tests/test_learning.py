"""Stage 3: terms, grasp strength, curriculum, success metric, and a tiny run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from datagen.sim.rotations import yaw_quat
from learning import terms
from learning.carry_env import CurriculumConfig, MassCurriculum
from learning.evaluate import (
    END_CAUSES,
    PATH_BOUND_M,
    breaking_mass,
    checkpoint_budget,
    end_cause,
    is_success,
    table,
)
from learning.grasp import GraspMonitor, GripStrength
from learning.run_record import RunRecord

ROOT = Path(__file__).resolve().parent.parent


def test_gaussian_kernel_values():
    np.testing.assert_allclose(terms.gaussian(np.zeros(3), 0.5), 1.0)
    np.testing.assert_allclose(terms.gaussian(np.array([0.5]), 0.5), np.exp(-1.0))


def test_object_tracking_reward_is_analytic():
    r0 = terms.object_tracking(np.zeros(1), np.zeros(1), lam_p=10, lam_w=0.5, lam_theta=3)
    np.testing.assert_allclose(r0, 1.5)
    r = terms.object_tracking(np.array([0.1]), np.array([0.3]), lam_p=10, lam_w=0.5,
                              lam_theta=2)
    np.testing.assert_allclose(r, np.exp(-1.0) + 0.5 * np.exp(-0.6))


def test_action_rate_and_joint_limits():
    a = np.array([[1.0, 2.0]])
    np.testing.assert_allclose(terms.action_rate(a, np.zeros((1, 2))), 5.0)
    q = np.array([[0.5, -2.0, 0.0]])
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([0.2, 1.0, 1.0])
    np.testing.assert_allclose(terms.joint_limit_violation(q, lo, hi), 0.3 + 1.0)


def test_relative_object_errors_ignore_global_drift():
    root = np.array([[0.0, 0.0, 0.76, 1, 0, 0, 0]])
    obj = np.array([[0.4, 0.0, 0.9, 1, 0, 0, 0]])
    # The same carry, 2 m away and turned 90°: no relative error.
    q = yaw_quat(np.pi / 2)
    root2 = np.array([[2.0, 0.0, 0.76, *q]])
    obj2 = np.array([[2.0, 0.4, 0.9, *q]])
    e_p, e_r = terms.relative_object_errors(root, obj, root2, obj2)
    np.testing.assert_allclose(e_p, 0.0, atol=1e-9)
    np.testing.assert_allclose(e_r, 0.0, atol=1e-6)
    obj3 = obj2.copy()
    obj3[0, 2] -= 0.1  # sagged 10 cm
    e_p, _ = terms.relative_object_errors(root, obj, root2, obj3)
    np.testing.assert_allclose(e_p, 0.1, atol=1e-9)


def _hanging(mass: float):
    xml = f"""<mujoco><option timestep="0.005"/><worldbody>
      <body name="hand" pos="0 0 1" mocap="true"><geom size="0.02" contype="0" conaffinity="0"/>
      </body>
      <body name="load" pos="0 0 0.9"><freejoint/><geom size="0.05" mass="{mass}"
        contype="0" conaffinity="0"/></body></worldbody>
      <equality><weld name="g" body1="hand" body2="load"/></equality></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


@pytest.mark.parametrize("mass, holds", [(5.0, True), (15.0, False)])
def test_grasp_releases_above_its_strength(mass, holds):
    m, d = _hanging(mass)  # weight 49 N (holds) or 147 N (beyond 100 N)
    mon = GraspMonitor(np.array([0]), GripStrength(force=100.0, torque=10.0))
    for _ in range(400):
        mujoco.mj_step(m, d)
        mon.check(m, d)
    assert bool(d.eq_active[0]) is holds
    if not holds:
        assert d.qpos[2] < 0.5  # it fell


def _lever(mass: float, lever: float, yaw_deg: float = 0.0):
    """A load held by one weld at a palm point ``lever`` metres from its CoM."""
    xml = f"""<mujoco><option timestep="0.005"/><worldbody>
      <body name="hand" pos="0 0 1" mocap="true"><geom size="0.02" contype="0" conaffinity="0"/>
      </body>
      <body name="load" pos="0.1 0 1" euler="0 0 {yaw_deg}"><freejoint/>
        <site name="palm" pos="-0.1 0 0"/>
        <geom pos="{lever - 0.1} 0 0" size="0.03" mass="{mass}" contype="0" conaffinity="0"/>
      </body></worldbody>
      <equality><weld name="g" body1="hand" body2="load"/></equality></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def test_grip_load_is_the_wrench_over_the_strength_within_a_step():
    m, d = _hanging(5.0)
    mon = GraspMonitor(np.array([0]), GripStrength(force=100.0, torque=10.0))
    for _ in range(400):  # settle: the weld then holds the weight alone
        mujoco.mj_step(m, d)
    mon.begin_step()
    for _ in range(2):
        mujoco.mj_step(m, d)
        mon.check(m, d)
    np.testing.assert_allclose(mon.load[0], 5.0 * 9.81 / 100.0, rtol=1e-2)
    mon.begin_step()
    assert mon.load[0] == 0.0
    # The penalty on it: zero below half the strength, one per hand at the limit.
    np.testing.assert_allclose(
        terms.grip_overload(np.array([[0.4, 0.75], [1.0, 1.0], [0.0, 0.5]]), onset=0.5),
        [0.25, 2.0, 0.0])
    np.testing.assert_allclose(terms.grip_overload(np.array([[0.5]]), onset=0.0), [0.25])


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0])
def test_weld_wrench_is_the_moment_about_the_grip_point(yaw_deg):
    mass, lever = 2.0, 0.3
    m, d = _lever(mass, lever, yaw_deg)
    mon = GraspMonitor(np.array([0]), GripStrength(force=1e3, torque=1e3),
                       grip_sites=np.array([0]))
    for _ in range(1200):  # the soft weld settles with the load tilted ~15°
        mujoco.mj_step(m, d)
    f, t = mon.wrench(m, d, 0)
    np.testing.assert_allclose(f, mass * 9.81, rtol=1e-3)
    # The load tilts under the soft weld; the horizontal lever is then shorter.
    com = d.xipos[m.body("load").id]
    arm = np.linalg.norm((com - d.site_xpos[0])[:2])
    assert 0.8 * lever < arm < lever
    np.testing.assert_allclose(t, mass * 9.81 * arm, rtol=5e-3)


@pytest.mark.parametrize("mass, holds", [(1.2, True), (2.0, False)])
def test_grasp_releases_above_its_torque(mass, holds):
    m, d = _lever(mass, 0.3)  # ≈ 3.3 N·m (holds) or 5.4 N·m at the palm
    mon = GraspMonitor(np.array([0]), GripStrength(force=100.0, torque=5.0),
                       grip_sites=np.array([0]))
    for _ in range(400):
        mujoco.mj_step(m, d)
        mon.check(m, d)
    assert bool(d.eq_active[0]) is holds


def test_curriculum_raises_only_when_its_condition_holds():
    c = MassCurriculum(CurriculumConfig(target_mass=3.0, width=1.0, step=0.5, window=10,
                                        max_failure=0.2))
    for _ in range(10):
        c.record(failed=True)
    assert c.lo == 0.0
    for i in range(10):
        raised = c.record(failed=(i < 1))  # 10 % failed
    assert raised and c.lo == 0.5
    for _ in range(40):
        c.record(failed=False)
    assert c.lo == 2.0 and c.at_target() and c.range == (2.0, 3.0)
    assert [s[1] for s in c.schedule] == [0.0, 0.5, 1.0, 1.5, 2.0]


def test_curriculum_replays_lighter_masses_when_asked():
    rng = np.random.default_rng(0)
    for replay, lo_seen in ((0.0, 2.0), (0.5, 0.05)):
        c = MassCurriculum(CurriculumConfig(target_mass=5.0, start=2.0, replay=replay))
        m = c.sample(rng, 4000)
        assert m.max() <= 3.0 and abs(m.min() - lo_seen) < 0.02
        if replay:
            assert abs(np.mean(m < 2.0) - replay * 2 / 2.95) < 0.03
    with pytest.raises(ValueError):
        CurriculumConfig(replay=1.5)


def test_success_counts_a_drop_at_29_s_as_failure():
    assert not is_success(29.0)
    assert is_success(31.0)
    assert is_success(20.0, completed=True)


def test_end_cause_names_the_first_of_drop_fall_and_object_errors():
    limits = {"max_pos_error": 0.25, "max_rot_error": 1.0}
    ok = {"dropped": False, "fell": False, "pos_error": 0.1, "rot_error": 0.2}
    assert end_cause(timed_out=True, **{**ok, "fell": True}, **limits) == "completed"
    assert end_cause(timed_out=False, **{**ok, "dropped": True, "fell": True},
                     **limits) == "dropped"
    assert end_cause(timed_out=False, **{**ok, "fell": True, "pos_error": 0.3},
                     **limits) == "fell"
    assert end_cause(timed_out=False, **{**ok, "pos_error": 0.3, "rot_error": 1.2},
                     **limits) == "object_position"
    assert end_cause(timed_out=False, **{**ok, "rot_error": 1.2}, **limits) == "object_rotation"
    with pytest.raises(ValueError, match="without a timeout or a termination"):
        end_cause(timed_out=False, **ok, **limits)
    assert set(END_CAUSES) == {"completed", "dropped", "fell", "object_position",
                               "object_rotation"}


def test_an_earlier_checkpoint_reports_its_own_budget_not_the_runs_latest():
    meta = RunRecord(kind="residual", iterations=2180, env_steps=2180 * 48 * 32)
    assert checkpoint_budget(Path("runs/r/model_2170.pt"), meta) == (2170, 2170 * 48 * 32)
    assert checkpoint_budget(Path("runs/r/model_2180.pt"), meta) == (2180, 2180 * 48 * 32)
    assert checkpoint_budget(Path("runs/r/best.pt"), meta) == (2180, 2180 * 48 * 32)


def test_breaking_mass():
    assert breaking_mass({1.0: 1.0, 1.5: 0.75, 2.0: 0.5, 2.5: 0.25}) == 2.0
    assert breaking_mass({1.0: 0.25}) is None


def test_residual_scales_per_joint_group_and_from_a_run_record():
    from datagen.sim import g1
    from learning.carry_env import CarryEnvConfig, recorded_overrides, residual_scale

    scale = residual_scale(CarryEnvConfig(leg_scale=0.1, waist_scale=0.2, arm_scale=0.3))
    np.testing.assert_array_equal(scale[list(g1.LEG_JOINTS)], 0.1)
    np.testing.assert_array_equal(scale[list(g1.WAIST_JOINTS)], 0.2)
    np.testing.assert_array_equal(scale[list(g1.ARM_JOINTS)], 0.3)
    # A record from before the waist had its own scale: the waist used the legs'.
    old = recorded_overrides({"leg_scale": 0.05, "arm_scale": 0.3, "threads": 1,
                              "weld_solref": [0.05, 1.0], "randomize": True})
    assert old == {"leg_scale": 0.05, "arm_scale": 0.3, "waist_scale": 0.05,
                   "weld_solref": (0.05, 1.0), "base_gait": "restart", "path_boost": 0.3}
    assert recorded_overrides({"leg_scale": 0.05, "path_boost": 0.8})["path_boost"] == 0.8
    assert recorded_overrides({"leg_scale": 0.05, "waist_scale": 0.25})["waist_scale"] == 0.25
    with pytest.raises(ValueError, match="scales must be positive"):
        CarryEnvConfig(waist_scale=0.0)


@pytest.fixture(scope="module")
def carry_env_parts(short_dataset):
    from learning.motion import load_motions
    from learning.train import dataset_build

    return load_motions(short_dataset), dataset_build(short_dataset)


def test_zero_residual_reproduces_the_base(carry_env_parts):
    from learning.carry_env import CarryEnv, env_config

    motions, build = carry_env_parts
    cfg = env_config(num_envs=2, randomize=False, threads=1)
    a = CarryEnv(motions, build, cfg, eval_mass=1.0)
    b = CarryEnv(motions, build, cfg, eval_mass=1.0)
    np.testing.assert_array_equal(a.targets_for(np.zeros((2, 29))), a.base_targets)
    for _ in range(25):
        a.step(torch.zeros(2, 29))
        b.physics(b.base_targets)  # the base alone, no policy in the loop
        b.episode_length_buf += 1
        b.update_base()
    np.testing.assert_array_equal(a.state["joint_pos"], b.state["joint_pos"])
    np.testing.assert_array_equal(a.state["object_pose"], b.state["object_pose"])


def test_locomotion_prior_starts_in_the_demonstrations_gait(carry_env_parts):
    """Reset mid-walk, the prior continues the demonstration's step: its first leg
    targets are near the ones the demonstration's policy gave at that frame (they
    differ by the command: Stage 3's path tracker starts afresh, the demonstration's
    had run along the path), and a restarted gait's are far from them."""
    from learning.carry_env import CarryEnv, env_config, recorded_overrides

    motions, build = carry_env_parts
    mo = motions[0]
    cmd = np.linalg.norm(mo.arrays["policy_command"], axis=1)
    t = int(np.argmax(cmd[: int(0.8 * len(cmd))]))
    assert cmd[t] > 0.2 and t > 0  # walking there
    legs = list(range(12))
    err = {}
    for gait in ("continue", "restart"):
        env = CarryEnv(motions, build, env_config(num_envs=2, randomize=False, threads=1,
                                                  base_gait=gait), eval_mass=1.0)
        env.reset_to(np.array([0, 0]), np.array([t, t]))
        err[gait] = float(np.abs(env.base_targets[0, legs] - mo.arrays["action"][t, legs]).max())
    assert err["continue"] < 0.15, err
    assert err["restart"] > 4 * err["continue"], err
    # Runs recorded before the setting existed restarted their gait.
    assert recorded_overrides({"leg_scale": 0.05})["base_gait"] == "restart"
    assert recorded_overrides({}) == {}
    with pytest.raises(ValueError, match="continue, restart"):
        env_config(base_gait="resume")


def _rewards_beside_plain(carry_env_parts, reward: dict, *, mass: float, steps: int):
    """Two envs stepped alike at ``mass``, one with the default reward and one
    with ``reward``'s terms: (env with them, plain rewards, their rewards)."""
    from learning.carry_env import CarryEnv, env_config

    motions, build = carry_env_parts
    plain = CarryEnv(motions, build, env_config(num_envs=2, randomize=False, threads=1),
                     eval_mass=mass)
    other = CarryEnv(motions, build, env_config(num_envs=2, randomize=False, threads=1,
                                                reward=reward), eval_mass=mass)
    for _ in range(steps):
        _, r0, _, _ = plain.step(torch.zeros(2, 29))
        _, r1, _, _ = other.step(torch.zeros(2, 29))
    return other, r0, r1


def test_grip_penalty_enters_the_reward_as_its_weight_times_the_overload(carry_env_parts):
    from learning.carry_env import env_config

    # 15 steps: past the grip's 0.2-s grace after a reset.
    pen, r0, r1 = _rewards_beside_plain(carry_env_parts, {"grip_load": 2.0, "grip_onset": 0.0},
                                        mass=3.0, steps=15)
    load = pen.grip_load
    assert (load > 0.05).all() and (load < 1).all()  # 3 kg held: a real, partial load
    np.testing.assert_allclose((r0 - r1).numpy(), 2.0 * np.sum(load**2, axis=1), rtol=1e-5,
                               atol=1e-6)
    with pytest.raises(ValueError, match="grip_onset"):
        env_config(reward={"grip_onset": 1.0})


def test_anchor_position_term_is_its_weight_times_the_torso_kernel(carry_env_parts):
    from learning.carry_env import env_config

    pulled, r0, r1 = _rewards_beside_plain(
        carry_env_parts, {"anchor_pos_weight": 0.7, "anchor_pos_sigma": 0.05}, mass=1.0, steps=25)
    s, ref = pulled.state, pulled.ref_now
    err = np.linalg.norm(s["anchor_pose"][:, :3] - ref["anchor_pose"][:, :3], axis=1)
    np.testing.assert_allclose(pulled.last_metrics["anchor_pos_error"], err)
    assert (err > 0.005).all()  # the torso has left the reference a little: the kernel bites
    np.testing.assert_allclose((r1 - r0).numpy(), 0.7 * np.exp(-(err / 0.05) ** 2), rtol=1e-5,
                               atol=1e-6)
    with pytest.raises(ValueError, match="anchor_pos_sigma"):
        env_config(reward={"anchor_pos_sigma": 0.0})


def test_path_bound_ends_a_training_episode_as_a_failure(carry_env_parts):
    from learning.carry_env import CarryEnv, env_config

    motions, build = carry_env_parts
    ended = {}
    for bound in (None, 1e-4):
        env = CarryEnv(motions, build, env_config(num_envs=2, randomize=False, threads=1,
                                                  max_path_error=bound), eval_mass=1.0)
        _, _, done, _ = env.step(torch.zeros(2, 29))
        m = env.last_metrics
        assert not (m["fell"] | m["lost"] | m["dropped"]).any()
        ended[bound] = (done.numpy(), m["off_path"], env.ended_episodes)
        env.close()
    done, off, eps = ended[None]
    assert not done.any() and not off.any() and not eps
    # A tenth of a millimetre: one step off the reference is past it.
    done, off, eps = ended[1e-4]
    assert done.all() and off.all()
    assert [(e["failed"], e["off_path"]) for e in eps] == [(True, True)] * 2
    with pytest.raises(ValueError, match="max_path_error"):
        env_config(max_path_error=0.0)


TRACKER = ROOT / "learning" / "checkpoints" / "base" / "policy.onnx"


def test_finetuned_tracker_starts_at_the_tracker_base(carry_env_parts, tmp_path):
    """Fine-tuning loads the tracker's own actor: before any update it acts as
    the frozen tracker base does (ONNX vs torch, float32)."""
    import dataclasses

    from learning.carry_env import CarryEnv, env_config
    from learning.ppo import PPOConfig, make_runner
    from learning.train import finetune_ppo, kind_config, load_tracker_actor, tracker_actor_state

    motions, build = carry_env_parts
    base_cfg = env_config(num_envs=2, randomize=False, threads=1, base=str(TRACKER))
    tuned_cfg = kind_config("finetune", base_cfg)
    assert tuned_cfg.actor_obs == "tracker" and not tuned_cfg.residual
    a = CarryEnv(motions, build, base_cfg, eval_mass=1.0)  # the tracker base, zero residual
    b = CarryEnv(motions, build, tuned_cfg, eval_mass=1.0)
    assert b.obs["actor"].shape == (2, 163)
    state = tracker_actor_state(TRACKER)
    ppo = finetune_ppo(PPOConfig(), state)
    assert ppo.hidden_dims == (512, 256, 128)
    runner = make_runner(b, ppo, tmp_path, zero_last_layer=False)
    load_tracker_actor(runner, state)
    policy = runner.get_inference_policy()
    for _ in range(10):
        with torch.inference_mode():
            act = policy(b.obs)
        np.testing.assert_allclose(b.targets_for(act.numpy().astype(np.float64)),
                                   a.base_targets, atol=2e-4)
        a.step(torch.zeros(2, 29))
        b.step(act)
    np.testing.assert_allclose(b.state["joint_pos"], a.state["joint_pos"], atol=1e-3)
    with pytest.raises(ValueError, match="tracker"):
        dataclasses.replace(base_cfg, actor_obs="tracker")  # still a residual: refused


def unversioned_copy(checkpoint: Path, dst: Path) -> Path:
    """A copy of a delivered residual checkpoint whose run record (the one it
    carries and its folder's) is written as records were before the waist had
    its own scale: no version and no waist_scale, so the waist ran at leg_scale."""
    state = torch.load(checkpoint, weights_only=False)
    record = state["infos"]["haul_run"]
    record.pop("version", None)
    record["env_config"].pop("waist_scale")
    dst.parent.mkdir(parents=True)
    torch.save(state, dst)
    (dst.parent / "haul_run.json").write_text(json.dumps(record))
    return dst


def test_init_from_keeps_the_policy_in_radians_under_new_scales(carry_env_parts, tmp_path):
    """--init-from with a larger waist scale: the started policy's joint targets
    (mean action × scale) and its noise in radians are those of its parent."""
    from learning.carry_env import CarryEnv, env_config, residual_scale
    from learning.ppo import PPOConfig, make_runner
    from learning.train import init_from

    parent = unversioned_copy(ROOT / "learning" / "checkpoints" / "residual_tracker_3100"
                              / "model_3100.pt", tmp_path / "parent" / "model_3100.pt")
    meta = json.loads((parent.parent / "haul_run.json").read_text())
    assert "waist_scale" not in meta["env_config"]  # recorded before the waist had its own
    motions, build = carry_env_parts
    old_cfg = env_config(num_envs=2, randomize=False, threads=1, base=str(TRACKER),
                         waist_scale=meta["env_config"]["leg_scale"])
    new_cfg = env_config(num_envs=2, randomize=False, threads=1, base=str(TRACKER),
                         waist_scale=0.25)
    a = CarryEnv(motions, build, old_cfg, eval_mass=2.0)
    b = CarryEnv(motions, build, new_cfg, eval_mass=2.0)
    ra = make_runner(a, PPOConfig(), tmp_path / "a", zero_last_layer=False)
    ra.load(str(parent))
    rb = make_runner(b, PPOConfig(), tmp_path / "b", zero_last_layer=False)
    init_from(rb, parent, new_cfg, "residual")
    pa, pb = ra.get_inference_policy(), rb.get_inference_policy()
    ratio = torch.as_tensor(residual_scale(old_cfg) / residual_scale(new_cfg),
                            dtype=torch.float32)
    moved = 0.0
    for _ in range(5):
        with torch.inference_mode():
            act_a, act_b = pa(a.obs), pb(b.obs)
        ta = a.targets_for(act_a.numpy().astype(np.float64))
        np.testing.assert_allclose(b.targets_for(act_b.numpy().astype(np.float64)), ta,
                                   atol=1e-5)
        moved = max(moved, float(np.abs(ta - a.base_targets).max()))
        a.step(act_a)
        b.step(act_a * ratio)  # the same targets, so both scenes stay identical
    assert moved > 0.01  # the parent's residual is not zero: the check has teeth
    std_a = ra.alg.actor.distribution.std_param.detach().numpy() * residual_scale(old_cfg)
    std_b = rb.alg.actor.distribution.std_param.detach().numpy() * residual_scale(new_cfg)
    np.testing.assert_allclose(std_b, std_a, rtol=1e-6)


# Slow (about 105 s): .ci/run runs it after the default suite.
@pytest.mark.slow
def test_tiny_residual_run_trains_resumes_and_evaluates(frame_dataset3, tmp_path, capsys):
    # Training holds out the last 2 episodes for evaluation, so it has 3.
    ds = frame_dataset3
    run = tmp_path / "run"
    base = [sys.executable, "-m", "datagen.cli", "train", "residual", "--dataset", str(ds),
            "--envs", "4", "--iterations", "2", "--out", str(run)]
    r = subprocess.run(base + ["--waist-scale", "0.2", "--mass-replay", "0.4",
                               "--path-boost", "0.6"], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (run / "model_2.pt").is_file()
    # A resume cannot change the residual's scale, its base's path correction,
    # its base or its kind; left out, the recorded ones hold.
    tracker = str(ROOT / "learning" / "checkpoints" / "base" / "policy.onnx")
    # Refusals come before any simulation, so they run in this process.
    from datagen.cli.main import main

    args = base[3:]
    for flag, value in (("--waist-scale", "0.3"), ("--path-boost", "0.3"), ("--base", tracker)):
        assert main(args + ["--resume", flag, value]) == 2
        err = capsys.readouterr().err
        assert flag[2:].replace("-", "_") in err, err[-3000:]
    as_scratch = [a if a != "residual" else "scratch" for a in args]
    assert main(as_scratch + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "holds a residual run" in err, err[-3000:]
    assert not (run / "model_4.pt").exists()
    r = subprocess.run(base + ["--resume", "--episode-s", "3", "--curriculum-failure", "0.3",
                               "--grip-penalty", "0.5", "--anchor-pos-weight", "0.25",
                               "--max-path-error", "1.5", "--envs", "2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((run / "haul_run.json").read_text())
    assert meta["iterations"] == 4 and (run / "model_4.pt").is_file()
    assert meta["env_steps"] == 2 * 48 * 4 + 2 * 48 * 2  # 4 envs, then 2
    assert meta["env_config"]["waist_scale"] == 0.2
    assert meta["env_config"]["path_boost"] == 0.6
    assert meta["env_config"]["episode_s"] == 3.0
    assert meta["env_config"]["curriculum"]["max_failure"] == 0.3
    assert meta["env_config"]["curriculum"]["replay"] == 0.4  # kept: not asked to change
    assert meta["env_config"]["reward"]["grip_load"] == 0.5
    assert meta["env_config"]["reward"]["anchor_pos_weight"] == 0.25
    changes = [c["change"] for c in meta["schedule_changes"]]
    assert len(changes) == 6 and all(c["iteration"] == 2 for c in meta["schedule_changes"])
    assert "episodes of 3.0 s" in changes[0] and "max_path_error None -> 1.5 m" in changes[1]
    assert changes[2] == "resumed with 2 envs (were 4)"
    assert "grip_load 0.0 -> 0.5" in changes[3] and "anchor_pos_weight 0.0 -> 0.25" in changes[4]
    assert "max_failure 0.2 -> 0.3" in changes[5]
    assert meta["env_config"]["max_path_error"] == 1.5
    assert sorted(p.name for p in run.glob("model_*.pt")) == ["model_2.pt", "model_4.pt"]
    # Each checkpoint carries the run's record as of itself.
    first = RunRecord.of_checkpoint(run / "model_2.pt")
    assert first.iterations == 2 and first.env_config["episode_s"] == 10.0
    assert RunRecord.of_checkpoint(run / "model_4.pt").to_dict() == meta
    out = tmp_path / "eval"
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "eval", str(run / "model_4.pt"),
                        "--dataset", str(ds), "--masses", "1,2", "--episodes", "2",
                        "--seconds", "4", "--out", str(out), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert set(doc["masses"]) == {"1.0", "2.0"}
    # The JSON and the markdown table agree.
    md = (out / "table.md").read_text()
    for mass, v in doc["masses"].items():
        row = next(line for line in md.splitlines() if f"| {mass} |" in line)
        assert f"{100 * v['success_rate']:.0f} %" in row
        assert f"{v['avg_length_s']:.2f}" in row
        assert f"| {100 * v['on_path_rate']:.0f} % |" in row
        # On the path: the successes whose torso stayed within the bound.
        on = [t["max_anchor_pos_error_m"] <= PATH_BOUND_M
              and is_success(t["carried_s"], completed=t["end"] == "completed")
              for t in v["trial_results"]]
        assert v["on_path_rate"] == pytest.approx(np.mean(on))
        assert v["on_path_rate"] <= v["success_rate"]
    main_md, ends_md = md.strip().split("\n\n")
    assert table([doc]).strip() == main_md
    # How each trial ended: the counts add up, the causes are the evaluator's.
    for mass, v in doc["masses"].items():
        assert sum(v["ends"].values()) == v["trials"] == len(v["trial_results"])
        assert v["ends"]["completed"] == round(v["completion_rate"] * v["trials"])
        row = next(line for line in ends_md.splitlines() if f"| {mass} |" in line)
        assert row.split("|")[3].strip() == str(v["ends"]["completed"])
    assert (out / "figure.png").stat().st_size > 1000
    # haul report puts several evaluations in one table and one figure.
    rep = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "report", str(out), str(out),
                        "--out", str(rep), "--mass", "2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    main_md, ends_md = (rep / "table.md").read_text().strip().split("\n\n")
    for part in (main_md, ends_md):
        rows = [line for line in part.splitlines()
                if line.startswith("| residual (locomotion prior), 4 it |")]
        assert len(rows) == 4
    assert (rep / "figure.png").stat().st_size > (out / "figure.png").stat().st_size
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "report", str(out), "--out",
                        str(rep), "--mass", "4"], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode != 0 and "not evaluated at 4" in r.stderr


# Slow (50 s): .ci/run runs it after the default suite.
@pytest.mark.slow
def test_tiny_tracker_finetune_trains_and_evaluates(frame_dataset3, tmp_path):
    """haul train finetune on a tracker base fine-tunes the tracker's own network
    (163 observations, 512-256-128), critic warm-up first, and haul eval runs it."""
    from learning.train import FINETUNE_CRITIC_WARMUP, FINETUNE_LR

    ds = frame_dataset3
    run = tmp_path / "ft"
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "train", "finetune", "--dataset",
                        str(ds), "--base", str(TRACKER), "--envs", "4", "--iterations", "2",
                        "--threads", "1", "--out", str(run)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((run / "haul_run.json").read_text())
    assert meta["env_config"]["actor_obs"] == "tracker"
    assert meta["ppo"]["hidden_dims"] == [512, 256, 128]
    assert meta["ppo"]["learning_rate"] == FINETUNE_LR
    assert meta["critic_warmup_iterations"] == FINETUNE_CRITIC_WARMUP
    # Both iterations were critic warm-up: the actor is still the tracker's.
    tuned = torch.load(run / "model_2.pt", weights_only=False)["actor_state_dict"]
    tracker = torch.load(TRACKER.parent / "model_200.pt", weights_only=False)["actor_state_dict"]
    for k in ("mlp.0.weight", "mlp.6.bias", "distribution.std_param"):
        torch.testing.assert_close(tuned[k], tracker[k])
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "eval", str(run / "model_2.pt"),
                        "--dataset", str(ds), "--masses", "1", "--episodes", "1",
                        "--seconds", "2", "--json"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["kind"] == "finetune"
    # Without --out the results go under runs/, not into the run folder, so a
    # quick check cannot overwrite a delivered checkpoint's evaluation.
    assert (tmp_path / "runs" / "eval" / "ft-model_2" / "results.json").is_file()
    assert not (run / "eval").exists()



TWO_OBJECTS = """
<mujoco>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="hand_a" pos="0 0 1"/>
    <body name="hand_b" pos="1 0 1"/>
    <body name="a" pos="0.1 0 1"><freejoint/><geom type="box" size="0.1 0.05 0.02" mass="2"/></body>
    <body name="b" pos="1.1 0.2 1"><freejoint/><geom type="box" size="0.2 0.05 0.02" mass="3"/></body>
  </worldbody>
  <equality>
    <weld body1="hand_a" body2="a"/>
    <weld body1="hand_b" body2="b"/>
  </equality>
</mujoco>
"""


@pytest.mark.parametrize("jacobian", ["dense", "sparse"])
def test_weld_wrenches_of_two_objects_are_each_welds_own(jacobian):
    """Welds on two different objects, read in one pass (dense and sparse
    Jacobians), agree with each weld's Jᵀλ taken alone; held still, each
    object's weld force carries its weight."""
    import mujoco

    from learning.grasp import WeldWrenches

    m = mujoco.MjModel.from_xml_string(TWO_OBJECTS)
    m.opt.jacobian = (mujoco.mjtJacobian.mjJAC_DENSE if jacobian == "dense"
                      else mujoco.mjtJacobian.mjJAC_SPARSE)
    d = mujoco.MjData(m)
    for _ in range(400):
        mujoco.mj_step(m, d)
    reader = WeldWrenches(m, np.array([0, 1]))
    about = np.array([[0.0, 0.0, 1.0], [1.0, 0.1, 1.0]])
    got = reader.vectors(d, about)
    for i, body in enumerate((m.body("a").id, m.body("b").id)):
        lam = np.where(d.efc_id[:d.nefc] == i, d.efc_force[:d.nefc], 0.0)
        q = np.zeros(m.nv)
        mujoco.mj_mulJacTVec(m, d, q, lam)
        dof = m.jnt_dofadr[m.body_jntadr[body]]
        f = q[dof:dof + 3]
        t = d.xmat[body].reshape(3, 3) @ q[dof + 3:dof + 6] + np.cross(d.xpos[body] - about[i], f)
        np.testing.assert_allclose(got[i], np.r_[f, t], atol=1e-9)
        assert f[2] == pytest.approx(m.body_subtreemass[body] * 9.81, rel=1e-2)
    mags = reader.magnitudes(d, about)
    np.testing.assert_allclose(mags, np.stack([np.linalg.norm(got[:, :3], axis=1),
                                               np.linalg.norm(got[:, 3:], axis=1)], axis=1))


ONE_OBJECT_TWO_HANDS = """
<mujoco>
  <worldbody>
    <body name="hand_a" pos="-0.2 0 1"/>
    <body name="hand_b" pos="0.3 0.05 1.1"/>
    <body name="box" pos="0.05 0 1" euler="10 20 30"><freejoint/>
      <geom type="box" size="0.3 0.05 0.02" mass="4" pos="0.05 0.01 0"/>
      <site name="grip_a" pos="-0.25 0 0"/><site name="grip_b" pos="0.25 0 0"/>
    </body>
  </worldbody>
  <equality>
    <weld body1="hand_a" body2="box"/>
    <weld body1="hand_b" body2="box"/>
  </equality>
</mujoco>
"""


def test_held_magnitudes_equal_the_array_read_for_each_grip_state():
    """The grip check's scalar read of both hands' wrenches equals ``magnitudes``
    with both welds holding, one, and none (two welds on one object, the
    carry scene's layout)."""
    import mujoco

    from learning.grasp import WeldWrenches

    m = mujoco.MjModel.from_xml_string(ONE_OBJECT_TWO_HANDS)
    d = mujoco.MjData(m)
    reader = WeldWrenches(m, np.array([0, 1]))
    assert reader._rows_known
    sites = np.array([m.site("grip_a").id, m.site("grip_b").id])
    for active in ([1, 1], [0, 1], [1, 0], [0, 0]):
        d.eq_active[:] = active
        for _ in range(50):
            mujoco.mj_step(m, d)
        want = reader.magnitudes(d, d.site_xpos[sites])
        got = reader.held_magnitudes(d, sites, [bool(a) for a in active])
        np.testing.assert_allclose(np.array(got), want, rtol=1e-12, atol=1e-12)
        assert (want[np.array(active) == 0] == 0).all()
        if any(active):
            assert want[np.array(active) == 1, 0].min() > 1.0  # they carry the box


def test_one_worlds_scalar_grip_check_is_the_batched_check():
    """``grip_check_world`` updates counts and loads and lets go exactly as
    ``grip_check`` does, over random wrenches around the grip's strength."""
    from learning.grasp import GripStrength, grip_check, grip_check_world

    strength = GripStrength()
    rng = np.random.default_rng(3)
    over_b, load_b = np.zeros(2, dtype=int), np.zeros(2)
    over_s, load_s = np.zeros(2, dtype=int), np.zeros(2)
    holding = np.ones(2, dtype=bool)
    released = 0
    for _ in range(400):
        w = rng.uniform(0.6, 1.3, (2, 2)) * [strength.force, strength.torque]
        over_b, load, let_go = grip_check(w, holding, over_b, strength)
        load_b = np.maximum(load_b, load)
        got = grip_check_world([tuple(r) for r in w.tolist()], holding.tolist(), over_s,
                               load_s, strength)
        np.testing.assert_array_equal(over_s, over_b)
        np.testing.assert_array_equal(load_s, load_b)
        assert got == np.nonzero(let_go)[0].tolist()
        released += len(got)
        holding &= ~let_go
        if not holding.any():
            holding[:] = True
    assert released > 10
