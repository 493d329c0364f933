"""The object-conditioned carrying policy: descriptor and privileged observations, the
command residual, and a tiny run over two objects that trains, resumes and evaluates."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learning.descriptor import DESCRIPTOR_NAMES, build_descriptor

ROOT = Path(__file__).resolve().parent.parent
ND = len(DESCRIPTOR_NAMES)


@pytest.fixture(scope="module")
def parts(short_dataset):
    from learning.motion import load_motions
    from learning.train import dataset_build

    return load_motions(short_dataset), dataset_build(short_dataset)


def test_descriptor_reaches_the_actor_and_the_randomisation_only_the_critic(parts):
    from learning.carry_env import CarryEnv, env_config

    motions, build = parts
    plain = CarryEnv(motions, build, env_config(num_envs=2, threads=1, randomize=False),
                     eval_mass=2.0)
    env = CarryEnv(motions, build, env_config(num_envs=4, threads=1, object_obs=True, seed=3))
    obs = env.get_observations()
    assert obs["actor"].shape[1] == plain.get_observations()["actor"].shape[1] + ND
    for e in range(env.num_envs):
        np.testing.assert_allclose(
            obs["actor"][e, -ND:].numpy(),
            build_descriptor(build, mass=max(env.nominal_mass[e], 1e-3)).vector(), rtol=1e-6)
    # True mass within the noise of the nominal, varying between worlds.
    ratios = []
    for _ in range(5):
        env.reset_all()
        ratios += list(env.mass / env.nominal_mass)
    assert 0.85 <= min(ratios) and max(ratios) <= 1.15 and np.ptp(ratios) > 0.01
    # What only the simulation knows changes the critic's view, never the actor's.
    before = env._observe()
    env.mass *= 1.1
    env.friction_mu += 0.2
    env.com_shift += 0.01
    after = env._observe()
    torch.testing.assert_close(before["actor"], after["actor"])
    diff = (after["critic"] - before["critic"]).abs().sum(dim=0)
    assert torch.all(diff[-5:] > 0) and diff[:before["actor"].shape[1]].sum() == 0


def test_command_residual_moves_the_locomotion_command(parts):
    from learning.carry_env import CarryEnv, env_config

    motions, build = parts
    cfg = env_config(num_envs=2, threads=1, randomize=False, command_residual=True)
    a = CarryEnv(motions, build, cfg, eval_mass=1.0)
    b = CarryEnv(motions, build, cfg, eval_mass=1.0)
    assert a.num_actions == 32
    starts = np.array([100, 100])
    a.reset_to(np.zeros(2, int), starts)
    b.reset_to(np.zeros(2, int), starts)
    push = torch.zeros(2, 32)
    push[:, 29] = -1.0  # one unit slower: command_scale[0] m/s
    a.step(torch.zeros(2, 32))
    b.step(push)
    np.testing.assert_allclose(b.command_offset[:, 0], -cfg.command_scale[0])
    delta = b.prior.loco.command - a.prior.loco.command
    assert np.all(delta[:, 0] < -0.05), delta  # the policy's own command went down
    # The actor sees the correction it holds, in action units.
    assert np.allclose(b.get_observations()["actor"][:, -3].numpy(), -1.0)


def test_objects_stepped_in_one_pass_match_each_stepped_alone(frame_dataset3, tube_dataset3):
    """MultiCarryEnv steps every object's worlds in one pass of one thread pool;
    each world must end exactly where its own env's step would have put it."""
    from learning.carry_env import env_config
    from learning.multi_carry import MultiCarryEnv
    from learning.train import object_references

    refs = object_references([frame_dataset3, tube_dataset3])
    objects = [(r.name, r.motions, r.build) for r in refs]

    def make() -> MultiCarryEnv:
        return MultiCarryEnv(objects, env_config(num_envs=6, threads=2, object_obs=True,
                                                 command_residual=True, seed=5))

    joint, alone = make(), make()

    def each_alone() -> None:
        for e in alone.envs:
            e.physics(e.applied_targets)

    alone._physics = each_alone
    gen = torch.Generator().manual_seed(0)
    loads = []
    for _ in range(30):
        act = 0.5 * torch.randn(6, joint.num_actions, generator=gen)
        oj, rj, dj, _ = joint.step(act)
        oa, ra, da, _ = alone.step(act)
        torch.testing.assert_close(oj["critic"], oa["critic"], rtol=0, atol=0)
        torch.testing.assert_close(rj, ra, rtol=0, atol=0)
        assert torch.equal(dj, da)
        for ej, ea in zip(joint.envs, alone.envs, strict=True):
            np.testing.assert_array_equal(ej.grip_load, ea.grip_load)
            loads.append(ej.grip_load.max())
    assert max(loads) > 0  # the grip checks ran on the pool's threads
    for ej, ea in zip(joint.envs, alone.envs, strict=True):
        for dj_, da_ in zip(ej.sim.datas, ea.sim.datas, strict=True):
            np.testing.assert_array_equal(dj_.qpos, da_.qpos)
            np.testing.assert_array_equal(dj_.eq_active, da_.eq_active)
    joint.close()
    alone.close()


def test_one_env_over_two_objects_matches_an_env_per_object(frame_dataset3, tube_dataset3):
    """One CarryEnv whose worlds simulate two objects' scenes (state, observation,
    reward and base batched over all of them) gives every world exactly what an
    env of its object alone gives it."""
    from learning.carry_env import CarryEnv, env_config
    from learning.multi_carry import objects_env
    from learning.train import object_references

    refs = object_references([frame_dataset3, tube_dataset3])
    objects = [(r.name, r.motions, r.build) for r in refs]
    cfg = env_config(num_envs=6, threads=2, object_obs=True, command_residual=True,
                     randomize=False, seed=5)
    one = CarryEnv(None, None, cfg, objects=objects, eval_mass=3.0)
    assert one.object_of_world() == ["scaffold_frame"] * 3 + ["scaffold_tube"] * 3
    assert isinstance(objects_env(objects, dataclasses.replace(cfg, num_envs=2)), CarryEnv)
    alone = [CarryEnv(r.motions, r.build, dataclasses.replace(cfg, num_envs=3), eval_mass=3.0)
             for r in refs]
    starts = np.array([40, 120, 200])
    masses = np.array([1.0, 3.0, 5.0])
    n_frame = len(refs[0].motions)
    one.reset_to(np.r_[np.zeros(3, int), np.full(3, n_frame)], np.r_[starts, starts],
                 masses=np.r_[masses, masses])
    for env in alone:
        env.reset_to(np.zeros(3, int), starts, masses=masses)
    gen = torch.Generator().manual_seed(0)
    # Until an episode ends: a reset then draws from each env's own generator.
    compared = 0
    for _ in range(25):
        act = 0.2 * torch.randn(6, one.num_actions, generator=gen)
        o1, r1, d1, _ = one.step(act)
        outs = [env.step(act[3 * i:3 * i + 3]) for i, env in enumerate(alone)]
        assert torch.equal(d1, torch.cat([o[2] for o in outs]))
        if d1.any():
            break
        for key in ("actor", "critic"):
            torch.testing.assert_close(o1[key], torch.cat([o[0][key] for o in outs]),
                                       rtol=0, atol=0)
        torch.testing.assert_close(r1, torch.cat([o[1] for o in outs]), rtol=0, atol=0)
        np.testing.assert_array_equal(one.grip_load,
                                      np.concatenate([env.grip_load for env in alone]))
        for e, d in enumerate(one.sim.datas):
            np.testing.assert_array_equal(d.qpos, alone[e // 3].sim.datas[e % 3].qpos)
        compared += 1
    assert compared >= 10
    # Each object's worlds hold their own object: its mass and descriptor.
    assert one.sim.model_of(4).body_mass[one.scene.object_body] == pytest.approx(3.0)
    assert not np.allclose(one.descriptor[0], one.descriptor[3])
    for env in (one, *alone):
        env.close()


def test_worlds_are_shared_by_weight_and_training_masses_capped_at_the_arm_limit(
        frame_dataset3, tube_dataset3):
    from learning.arm_load import reference_arm_load
    from learning.carry_env import CarryEnv, env_config, split_envs
    from learning.errors import LearningError
    from learning.train import object_references

    assert split_envs(42, 7) == [6] * 7
    assert split_envs(10, 3, [1, 1, 2]) == [3, 3, 4]
    assert split_envs(10, 3, [1, 2, 5]) == [2, 3, 5]
    assert split_envs(3, 3, [1, 1, 100]) == [1, 1, 1]
    for total, w in ((42, [8, 8, 6, 6, 5, 5, 4]), (17, [0.3, 2.5, 1.0]), (5, [1, 2])):
        counts = split_envs(total, len(w), w)
        assert sum(counts) == total and min(counts) >= 1
        # Proportional up to one world per object, beyond the one each is given.
        share = 1 + (total - len(w)) * np.asarray(w) / sum(w)
        assert np.all(np.abs(np.asarray(counts) - share) < 1)
    with pytest.raises(ValueError, match="positive"):
        env_config(object_weights=(("scaffold_tube", 0.0),))
    with pytest.raises(ValueError, match="arm_limit_cap"):
        env_config(arm_limit_cap=1.5)
    refs = object_references([frame_dataset3, tube_dataset3])
    objects = [(r.name, r.motions, r.build) for r in refs]
    with pytest.raises(LearningError, match="object descriptor"):
        CarryEnv(None, None, env_config(num_envs=2), objects=objects)
    # The blind fine-tuning baseline trains on the mix without telling objects apart.
    blind = CarryEnv(None, None, env_config(num_envs=2, threads=1, observe_object=False),
                     objects=objects)
    assert blind.object_of_world() == ["scaffold_frame", "scaffold_tube"]
    blind.close()
    with pytest.raises(LearningError, match="ladder.*scaffold_frame, scaffold_tube"):
        CarryEnv(None, None, env_config(num_envs=4, object_obs=True,
                                        object_weights=(("ladder", 2.0),)), objects=objects)
    cfg = env_config(num_envs=8, threads=1, object_obs=True, arm_limit_cap=0.5,
                     object_weights=(("scaffold_tube", 3.0),),
                     curriculum={"target_mass": 30.0, "start": 20.0})
    env = CarryEnv(None, None, cfg, objects=objects)
    try:
        assert env.object_of_world() == ["scaffold_frame"] * 3 + ["scaffold_tube"] * 5
        limits = [reference_arm_load(r.build, r.motions[-1]).max_mass for r in refs]
        np.testing.assert_allclose(env.mass_cap, 0.5 * np.asarray(limits))
        # The curriculum asks for 20-21 kg, past both arms' limits: every world
        # trains at its own object's cap (its true mass within the mass noise).
        np.testing.assert_allclose(env.nominal_mass, env.mass_cap[env.world_object])
        assert np.all(np.abs(env.mass / env.nominal_mass - 1) <= cfg.mass_noise)
        env._reset(np.arange(8), masses=np.full(8, 2.0))
        assert np.all(env.nominal_mass == 2.0)  # asked masses are not capped
    finally:
        env.close()


def _cli(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


# Slow (about 105 s): .ci/run runs it after the default suite.
@pytest.mark.slow
def test_tiny_multi_object_run_trains_resumes_and_evaluates(frame_dataset3, tube_dataset3,
                                                            tmp_path, caplog):
    from learning.train import TrainConfig, TrainError, object_references, train

    both = (frame_dataset3, tube_dataset3)
    with pytest.raises(TrainError, match="--object-obs"):
        train(TrainConfig(kind="residual", dataset=both, out=tmp_path / "blind", envs=4))
    assert not (tmp_path / "blind").exists()
    only = object_references(list(both), only="scaffold_tube")
    assert [r.name for r in only] == ["scaffold_tube"] and len(only[0].motions) == 1
    with pytest.raises(TrainError, match="scaffold_frame, scaffold_tube"):
        object_references(list(both), only="ladder")
    data = ["--dataset", str(frame_dataset3), "--dataset", str(tube_dataset3)]
    run = tmp_path / "run"
    r = _cli("train", "residual", *data, "--object-obs", "--command-residual", "--envs", "4",
             "--iterations", "1", "--threads", "1", "--out", str(run))
    assert r.returncode == 0, r.stderr[-3000:]
    r = _cli("train", "residual", *data, "--iterations", "1", "--envs", "4", "--threads", "1",
             "--out", str(run), "--resume", "--object-weight", "scaffold_tube=3",
             "--arm-limit-cap", "0.9")
    assert r.returncode == 0, r.stderr[-3000:]
    rec = json.loads((run / "haul_run.json").read_text())
    assert rec["env_config"]["object_weights"] == [["scaffold_tube", 3.0]]
    assert [c["change"] for c in rec["schedule_changes"]] == [
        "resumed with object weights even -> {'scaffold_tube': 3.0}",
        "resumed with arm_limit_cap None -> 0.9"]
    r = _cli("train", "residual", *data, "--iterations", "1", "--envs", "4", "--threads", "1",
             "--out", str(tmp_path / "bad"), "--object-obs", "--object-weight", "tube")
    assert r.returncode == 2 and "NAME=W" in r.stderr
    assert rec["iterations"] == 2 and rec["env_config"]["object_obs"] is True
    assert rec["env_config"]["arm_limit_cap"] == 0.9
    assert rec["env_config"]["command_residual"] is True
    assert [o["name"] for o in rec["objects"]] == ["scaffold_frame", "scaffold_tube"]
    out = tmp_path / "eval"
    r = _cli("eval", str(run / "model_2.pt"), *data, "--masses", "1", "--episodes", "2",
             "--seconds", "2", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert list(doc["objects"]) == ["scaffold_frame", "scaffold_tube"]
    rates = [doc["objects"][o]["masses"]["1.0"]["success_rate"] for o in doc["objects"]]
    assert doc["summary"]["masses"]["1.0"]["success_rate"] == pytest.approx(np.mean(rates))
    assert doc["summary"]["masses"]["1.0"]["trials"] == 2 * 2
    md = (out / "table.md").read_text()
    assert "### scaffold_frame" in md and "### scaffold_tube" in md and "all 2 objects" in md
    assert (out / "figure_scaffold_tube.png").is_file()
    # haul generate --policy and haul carry take every trained object, and any
    # other zero-shot (warned): this policy observes the object.
    from learning.carry_goal import object_build
    from learning.heavy_demos import load_carrying_policy

    pol = load_carrying_policy(run / "model_2.pt")
    assert pol.object_conditioned and pol.object_names == ("scaffold_frame", "scaffold_tube")
    tube = object_build("scaffold_tube", mass=3.0)
    assert tube.build_hash in pol.object_builds
    with caplog.at_level(logging.WARNING, logger="learning.heavy_demos"):
        pol.check_object(tube)
        assert not caplog.records
        pol.check_object(object_build("cross_brace", mass=1.2))
    assert "carried zero-shot" in caplog.text and "cross_brace" in caplog.text


def test_worlds_of_several_scenes_need_one_structure_and_the_cpu_backend():
    import mujoco

    from learning.backends import make_backend
    from learning.sim_backend import BackendError

    one = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
    two = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/><geom size='.2' pos='0 0 .3'/>"
        "</body></worldbody></mujoco>")
    other = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='hinge'/><geom size='.1'/></body></worldbody>"
        "</mujoco>")
    kw = {"bodies": np.array([1]), "contact_bodies": np.zeros(0, int), "threads": 1}
    sim = make_backend("cpu", one, 3, scenes=[one, two], world_scene=np.array([0, 1, 1]), **kw)
    assert [sim.model_of(e).ngeom for e in range(3)] == [1, 2, 2]
    sim.close()
    with pytest.raises(BackendError, match="nq 7 vs 1"):
        make_backend("cpu", one, 2, scenes=[one, other], world_scene=np.array([0, 1]), **kw)
    with pytest.raises(BackendError, match="one scene in all its worlds"):
        make_backend("warp-cpu", one, 2, scenes=[one, two], world_scene=np.array([0, 1]), **kw)
