"""``haul eval --lerobot``: a LeRobot policy acting in haul's carry scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen.cli.main import main

STARTS = [0, 37, 120]  # frames of the first episode the scene is reset to


def _dataset_frames(dataset: Path, frames: list[int]) -> dict[str, np.ndarray]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("haul/short", root=dataset)
    rows = [ds.hf_dataset[i] for i in frames]
    return {k: np.stack([np.asarray(r[k]) for r in rows])
            for k in ("observation.state", "observation.environment_state", "episode_index")}


def test_live_features_of_a_replayed_episode_equal_the_recorded_ones(frame_dataset3):
    """The scene put in recorded states gives the policy the features the dataset holds."""
    from learning.carry_env import CarryEnv, CarryEnvConfig
    from learning.lerobot_actor import STATE_KEYS, live_features
    from learning.motion import load_motions
    from learning.train import dataset_build

    motions = load_motions(frame_dataset3, episodes=[0])
    env = CarryEnv(motions, dataset_build(frame_dataset3),
                   CarryEnvConfig(num_envs=len(STARTS), randomize=False, residual=False),
                   eval_mass=1.0)
    try:
        env.reset_to(np.zeros(len(STARTS), dtype=int), np.array(STARTS))
        closed = env.sim.eq_active(env.scene.weld_ids).all(axis=1)
        live = live_features({k: env.state[k] for k in STATE_KEYS}, closed)
    finally:
        env.close()
    rec = _dataset_frames(frame_dataset3, STARTS)
    assert (rec["episode_index"] == 0).all()
    np.testing.assert_allclose(live["observation.state"], rec["observation.state"], atol=1e-6)
    # Object position, orientation, velocities in the heading frame, and the grip.
    np.testing.assert_allclose(live["observation.environment_state"],
                               rec["observation.environment_state"], atol=1e-5)
    assert live["observation.environment_state"][:, -1].tolist() == [1.0] * len(STARTS)


def test_heading_smoother_follows_the_recorded_follow_camera():
    """Step by step, the live follow camera turns as the recorded one does,
    across the ±π wrap of the yaw."""
    from datagen.demos.render import _smoothed_heading
    from datagen.sim.rotations import yaw_quat
    from learning.lerobot_actor import HeadingSmoother

    t = np.arange(400) * 0.02
    yaws = np.stack([2.5 + 0.9 * t, -0.3 * t + 0.2 * np.sin(3 * t)], axis=1)  # two worlds
    quats = yaw_quat(yaws.reshape(-1)).reshape(len(t), 2, 4)
    live = HeadingSmoother(2)
    got = np.stack([live.update(q) for q in quats])
    for e in range(2):
        np.testing.assert_allclose(got[:, e], _smoothed_heading(quats[:, e], 50.0), atol=1e-9)
    assert got[-1, 0] > np.pi  # unwrapped past the wrap, not jumped back


def test_policy_inputs_haul_cannot_provide_are_listed():
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig

    from learning.lerobot_actor import LeRobotPolicyError, policy_inputs

    def config(**inputs):
        return ACTConfig(input_features={k: PolicyFeature(t, s) for k, (t, s) in inputs.items()},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (29,))})

    ok = policy_inputs(config(**{
        "observation.state": (FeatureType.STATE, (29,)),
        "observation.effort": (FeatureType.STATE, (29,)),  # recorded, not read by ACT
        "observation.environment_state": (FeatureType.ENV, (14,)),
        "observation.images.head": (FeatureType.VISUAL, (3, 96, 128))}))
    assert ok.state == {"observation.state": 29, "observation.environment_state": 14}
    assert ok.images == {"observation.images.head": (3, 96, 128)}
    with pytest.raises(LeRobotPolicyError) as exc:
        policy_inputs(config(**{"observation.state": (FeatureType.STATE, (12,)),
                                "observation.environment_state": (FeatureType.ENV, (13,))}))
    msg = str(exc.value)
    assert "observation.state [12]" in msg and "observation.environment_state [13]" in msg
    assert "observation.state [29]" in msg  # and what haul does provide


def test_haul_eval_lerobot_refuses_what_is_not_a_policy(capsys, tmp_path, frame_dataset3):
    (tmp_path / "run").mkdir()
    assert main(["eval", "--lerobot", str(tmp_path / "run"), "--dataset",
                 str(frame_dataset3)]) != 0
    assert "is not a LeRobot policy" in capsys.readouterr().err
    assert main(["eval", "base", "--lerobot", str(tmp_path / "run"), "--dataset",
                 str(frame_dataset3)]) != 0
    assert "one of the two" in capsys.readouterr().err
    assert list((tmp_path / "run").iterdir()) == []


@pytest.mark.slow
def test_haul_eval_lerobot_rolls_out_a_trained_act(capsys, tmp_path, frame_dataset3):
    """A tiny ACT trained by lerobot-train on a haul dataset, evaluated closed
    loop: the table's fields, and the joint targets applied are the policy's."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from test_lerobot_train import _lerobot_train

    chunk = 10
    _lerobot_train(frame_dataset3, tmp_path / "act", "--policy.type=act",
                   f"--policy.chunk_size={chunk}", f"--policy.n_action_steps={chunk}",
                   "--policy.dim_model=32", "--policy.dim_feedforward=64", "--policy.n_heads=2",
                   "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", steps=2)
    out, rollouts = tmp_path / "eval", tmp_path / "rollouts"
    assert main(["eval", "--lerobot", str(tmp_path / "act"), "--dataset", str(frame_dataset3),
                 "--masses", "1,3", "--episodes", "1", "--seconds", "1", "--out", str(out),
                 "--rollouts", str(rollouts), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["kind"] == "lerobot" and doc["policy_type"] == "act" and doc["iterations"] == 2
    assert doc["inputs"] == ["observation.environment_state", "observation.state"]
    for mass in ("1.0", "3.0"):
        row = doc["masses"][mass]
        assert row["trials"] == 1 and 0 < row["avg_length_s"] <= 1.0 + 1e-9
        assert sum(row["ends"].values()) == 1
        for k in ("success_rate", "completion_rate", "on_path_rate", "anchor_pos_error_m",
                  "joint_pos_error_rad", "object_rot_error_rad"):
            assert np.isfinite(row[k])
    table = (out / "table.md").read_text()
    assert "LeRobot act (act), 2 steps" in table and "| 3.0 |" in table

    # The first chunk of actions comes from the trial's first observation: the
    # reference frame it starts at, which the dataset holds.
    ep, start_s = doc["trial_starts_s"][0]
    ref = LeRobotDataset("haul/short", root=frame_dataset3)
    lo = int(ref.meta.episodes[ep]["dataset_from_index"]) + int(round(start_s * 50))
    frame = ref.hf_dataset[lo]
    model = tmp_path / "act" / "checkpoints" / "last" / "pretrained_model"
    policy = ACTPolicy.from_pretrained(model)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model))
    batch = {k: torch.as_tensor(np.asarray(frame[k]))[None]
             for k in ("observation.state", "observation.environment_state")}
    with torch.no_grad():
        expected = np.stack([post(policy.select_action(pre(dict(batch))))[0].numpy()
                             for _ in range(chunk)])
    applied = np.stack([np.asarray(r["action"]) for r in
                        LeRobotDataset("haul/rollouts", root=rollouts).hf_dataset
                        .select(range(chunk))])
    np.testing.assert_allclose(applied, expected, atol=1e-4)
    assert np.abs(np.diff(expected, axis=0)).max() > 1e-4  # a chunk, not one repeated target


@pytest.mark.slow
def test_live_cameras_show_what_the_dataset_cameras_record(frame_dataset3):
    """Images rendered live, step by step, equal the writer's rendering of the
    same recorded states, in LeRobot's channel-first [0, 1] layout."""
    from datagen.demos.render import build_render_scene, render_episode
    from learning.lerobot_actor import LiveCameras
    from learning.motion import load_motions
    from learning.train import dataset_build

    build = dataset_build(frame_dataset3)
    ref = load_motions(frame_dataset3, episodes=[0])[0].arrays
    frames = slice(0, 60, 12)
    states = {k: np.asarray(ref[k])[frames] for k in ("root_pose", "joint_pos", "object_pose")}
    recorded, _ = render_episode(build_render_scene(build), **states, cameras=("head", "follow"),
                                 width=64, height=48, fps=50.0, data_fps=50.0 / 12)
    keys = {"observation.images.head": (3, 48, 64), "observation.images.follow": (3, 48, 64)}
    cams = LiveCameras(build, keys, n=1, fps=50.0 / 12)
    try:
        for i in range(len(states["root_pose"])):
            live = cams.images({k: v[i:i + 1] for k, v in states.items()})
            for cam in ("head", "follow"):
                img = live[f"observation.images.{cam}"][0]
                assert img.shape == (3, 48, 64) and 0 <= img.min() and img.max() <= 1
                np.testing.assert_array_equal(np.round(img * 255).astype(np.uint8),
                                              np.moveaxis(recorded[cam][i], -1, 0))
    finally:
        cams.close()
