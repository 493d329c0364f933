"""Stage-1 generation: episodes, gates, the LeRobot dataset, determinism, crash safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from datagen.dataset.writer import FEATURES, quiet_lerobot
from datagen.demos.generate import GenerateError, generate, run_attempt
from datagen.demos.recipe import GateSpec, parse_recipe

ROOT = Path(__file__).resolve().parent.parent


def _load(path: Path):
    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("haul/test", root=path)


def _data(path: Path) -> pd.DataFrame:
    files = sorted((path / "data").rglob("*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files]).sort_values("index")


def test_dataset_loads_with_schema(short_dataset):
    ds = _load(short_dataset)
    assert ds.num_episodes == 2
    for name, (_, names, _) in FEATURES.items():
        assert name in ds.features, name
        assert ds.features[name]["names"] == names
    assert ds.features["observation.state"]["names"][3] == "left_knee_joint"
    meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
            .read_text().splitlines()]
    df = _data(short_dataset)
    for e in meta:
        frames = df[df["episode_index"] == e["episode_index"]]
        assert len(frames) == e["frames"]
        assert e["frames"] == pytest.approx(e["duration_s"] * 50, abs=1)
        ts = frames["timestamp"].to_numpy()
        np.testing.assert_allclose(np.diff(ts), 0.02, atol=1e-4)
    for col in ("observation.root_pose", "observation.object_pose", "observation.anchor_pose"):
        q = np.stack(df[col].to_numpy())[:, 3:]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    item = ds[10]
    assert item["observation.state"].shape == (29,)
    assert "carry the scaffold frame" in item["task"]
    haul = json.loads((short_dataset / "meta" / "haul.json").read_text())
    assert haul["seed"] == 7 and haul["complete"] and "mujoco" in haul["versions"]


def test_dataloader_iterates(short_dataset):
    import torch

    ds = _load(short_dataset)
    loader = torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=0)
    batch = next(iter(loader))
    assert batch["action"].shape == (64, 29)
    assert torch.isfinite(batch["observation.object_pose"]).all()


def test_carried_object_stays_in_the_hands_and_robot_follows_path(short_dataset):
    meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
            .read_text().splitlines()]
    df = _data(short_dataset)
    for e in meta:
        g = e["gates"]
        assert g["p95_weld_error"] < 0.04 and g["min_pelvis_height"] > 0.55
        fr = df[df["episode_index"] == e["episode_index"]]
        hands = np.stack(fr["observation.hand_poses"].to_numpy())
        obj = np.stack(fr["observation.object_pose"].to_numpy())
        # The grasp midpoint stays within a few cm of its pose in the object.
        mid = (hands[:, :3] + hands[:, 7:10]) / 2
        d = np.linalg.norm(mid - obj[:, :3], axis=1)
        assert d.max() - d.min() < 0.08
        # The robot ends near the end of the planned path (1.2 m, turn, 0.6 m).
        root = np.stack(fr["observation.root_pose"].to_numpy())
        travelled = np.linalg.norm(root[-1, :2] - root[0, :2])
        expect = np.hypot(1.2 + 0.6 * np.cos(np.pi / 4), 0.6 * np.sin(np.pi / 4))
        # The policy over-walks slow commands and stops late; the path tracker
        # pulls it back, to within ~0.3 m after a 0.5 s final stand.
        assert abs(travelled - expect) < 0.35, (travelled, expect)


def test_critical_mass_is_the_carry_lever_not_the_gait_closest_to_an_edge(short_dataset):
    meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
            .read_text().splitlines()]
    df = _data(short_dataset)
    for e in meta:
        fr = df[df["episode_index"] == e["episode_index"]]
        obj = np.stack(fr["observation.object_pose"].to_numpy())
        root = np.stack(fr["observation.root_pose"].to_numpy())
        # A static lever: the object's weight at its reach ahead of the pelvis
        # moves the combined CoM past the soles' front edge (about 0.13 m ahead
        # of the ankles, the pelvis over them) at m = M·e / (reach − e).
        reach = float(np.median(np.linalg.norm(obj[:, :2] - root[:, :2], axis=1)))
        assert len(fr) > 100 and 0.25 < reach < 0.8
        lever = 35.0 * 0.13 / (reach - 0.13)
        # Walking, the capture point leads the CoM, so a carry tips sooner than
        # the standing lever; the frame closest to an edge tips at a gram's worth.
        assert 0.3 * lever < e["critical_mass"] <= lever, (e["critical_mass"], lever)
        assert e["critical_mass_any_frame"] < 0.5 < e["critical_mass"]
        assert 0.3 < e["critical_mass_frames_used"] <= 1.0


def test_action_is_the_applied_pd_target_and_its_divergence_is_recorded(short_dataset):
    from datagen.dataset.reader import open_dataset
    from datagen.sim import g1
    from datagen.sim.policy_config import builtin_policy

    pol = builtin_policy("ppo")
    limit = g1.actuator_constants().effort_limit
    ds = open_dataset(short_dataset)
    keys = ["action", "observation.state", "observation.velocity", "observation.effort"]
    for e in ds.episodes:
        i = int(e["episode_index"])
        a, q, qd, tau = (ds.episode_frames(i, keys)[k].astype(float) for k in keys)
        # The torque of the step after frame k is the PD law on action k and the
        # state that step reached (to within one 5 ms substep of motion): the
        # recorded action is what the actuators were given. In another joint
        # order the error is tens of N·m.
        pd_law = np.clip(pol.kp * (a[:-1] - q[1:]) - pol.kd * qd[1:], -limit, limit)
        err = np.median(np.abs(tau[:-1] - pd_law), axis=0)
        assert err.max() < 1.5, dict(zip(g1.JOINT_NAMES, err.round(2), strict=True))
        he = ds.haul_episode(i)
        div = np.abs(a[:-1] - q[1:]).mean(axis=0)
        recorded = np.array([he["joint_divergence"][j] for j in g1.JOINT_NAMES])
        np.testing.assert_allclose(recorded, div, atol=1e-3)
        assert he["gates"]["max_joint_divergence"] == pytest.approx(recorded.max(), abs=1e-4)
        # The waist pitch carries the forward arms' load on soft PD gains: the
        # worst joint, well under the gate's bound.
        assert g1.JOINT_NAMES[int(np.argmax(div))] == "waist_pitch_joint"
        assert 0.25 < div.max() < GateSpec().max_joint_divergence


def test_same_seed_same_frames(short_recipe_text, tmp_path):
    a = run_attempt(short_recipe_text, "short", 0, str(tmp_path / "a"))
    b = run_attempt(short_recipe_text, "short", 0, str(tmp_path / "b"))
    assert a["accepted"] and b["accepted"]
    da = pd.read_parquet(next((tmp_path / "a").rglob("data/**/*.parquet")))
    db = pd.read_parquet(next((tmp_path / "b").rglob("data/**/*.parquet")))
    for col in ("observation.state", "action", "observation.object_pose"):
        np.testing.assert_array_equal(np.stack(da[col]), np.stack(db[col]))


def test_an_episode_steps_alike_in_a_fresh_worker_and_after_another(short_recipe_text):
    # A worker reuses its last episode's compiled scene; the episode must step
    # exactly as it would in a fresh worker, or a dataset would depend on how
    # its attempts fell to the workers.
    from datagen.demos.episode import EpisodeRunner, plan_episode
    from datagen.demos.generate import _build_for

    recipe = parse_recipe(short_recipe_text, name="short")

    def frames(runner: EpisodeRunner, attempt: int) -> dict:
        state = {"recipe": recipe, "builds": {}}
        ep, build = plan_episode(recipe, attempt, lambda p: _build_for(state, p))
        return runner.run(ep, build).frames

    warm = EpisodeRunner(recipe)
    frames(warm, 0)
    after, fresh = frames(warm, 1), frames(EpisodeRunner(recipe), 1)
    for col in ("joint_pos", "action", "object_pose", "support_margin"):
        np.testing.assert_array_equal(after[col], fresh[col], err_msg=col)


def test_overrides_reach_the_workers(short_recipe_text, tmp_path):
    import dataclasses

    from datagen.demos.episode import episode_seed

    recipe = dataclasses.replace(parse_recipe(short_recipe_text, name="short"), seed=99)
    info = run_attempt(recipe, "short", 0, str(tmp_path))
    assert info["seed"] == episode_seed(99, 0) != episode_seed(7, 0)


def test_workers_match_serial(short_dataset, short_recipe_text, tmp_path):
    out = tmp_path / "par"
    generate(parse_recipe(short_recipe_text, name="short"), out=out, workers=2,
             progress=False)
    a, b = _data(short_dataset), _data(out)
    for col in ("observation.state", "action", "observation.object_pose"):
        np.testing.assert_array_equal(np.stack(a[col]), np.stack(b[col]))


# Slow: tests/test_generate_ray.py checks the same equality on a two-node cluster,
# with a worker killed mid-run; both run with -m slow.
@pytest.mark.slow
def test_ray_matches_serial(short_dataset, short_recipe_text, tmp_path):
    os.environ["RAY_ENABLE_UV_RUN_RUNTIME_ENV"] = "0"
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        s = generate(parse_recipe(short_recipe_text, name="short"), out=out, workers=2,
                     ray_address="local", progress=False)
        assert s.accepted == 2
    finally:
        ray.shutdown()
    a, b = _data(short_dataset), _data(out)
    np.testing.assert_array_equal(np.stack(a["action"]), np.stack(b["action"]))


def test_existing_output_needs_resume(short_dataset, short_recipe_text):
    with pytest.raises(GenerateError, match="pass --resume"):
        generate(parse_recipe(short_recipe_text, name="short"), out=short_dataset,
                 progress=False)


def test_kill_mid_run_leaves_loadable_dataset_and_resume_completes(short_recipe_text, tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text(short_recipe_text.replace("episodes = 2", "episodes = 3"))
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "datagen.cli", "generate", str(recipe), "--out", str(out),
           "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    work = out.parent / f".{out.name}.haul-work" / "shards"
    deadline = time.time() + 240
    # Wait for the first published episode, then kill in the middle of the next.
    while time.time() < deadline and not (out / "meta" / "haul.json").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "meta" / "haul.json").exists(), "no checkpoint was published"
    ds = _load(out)
    assert 1 <= ds.num_episodes < 3
    assert len(list(work.glob("ep_*"))) < 3 or ds.num_episodes < 3
    r = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _load(out).num_episodes == 3
    assert "3 episodes accepted" in r.stdout


def test_penetration_gate_rejects_a_carry_through_the_legs(short_recipe_text, tmp_path):
    low = short_recipe_text.replace("hands = [0.40, 0.0, 0.92]", "hands = [0.15, 0.0, 0.75]")
    info = run_attempt(low, "low", 0, str(tmp_path))
    assert not info["accepted"]
    names = " ".join(info["reasons"])
    assert "max_object_robot_penetration" in names or "object_floor_frames" in names, names
    assert not any(tmp_path.iterdir())


def test_ik_gate_rejects_an_impossible_reach(short_recipe_text, tmp_path):
    far = short_recipe_text.replace("hands = [0.40, 0.0, 0.92]", "hands = [0.6, 0.0, 1.3]")
    info = run_attempt(far, "far", 0, str(tmp_path))
    assert not info["accepted"]
    assert any(r.startswith("max_ik_error") for r in info["reasons"]), info["reasons"]


def test_pick_and_place_puts_the_object_on_the_second_stand(tmp_path):
    from datagen.demos.recipe import load_recipe

    text = load_recipe(ROOT / "datasets" / "scaffold_frame_pick_place.toml").source.replace(
        'mode = "random"', 'mode = "segments"\nsegments = [{type = "walk", distance = 1.0, '
        'speed = 0.4}]')
    accepted = run_attempt(text, "pp", 0, str(tmp_path))
    assert accepted["accepted"], accepted["reasons"]
    g = accepted["gates"]
    # Closed-loop approach and alignment: centimetres, against the 15-cm gate.
    assert g["place_error"] < 0.05
    assert accepted["figures"]["preplace_error"] < 0.03
    assert "set it down on a second stand" in accepted["task"]
    phases = accepted["phases"]
    names = [p["phase"] for p in phases]
    assert names[:4] == ["settle", "approach", "align", "reach"]
    assert names.index("approach_place") < names.index("align_place") < names.index("place")
    starts = [p["start_s"] for p in phases]
    assert all(b > a for a, b in zip(starts, starts[1:], strict=False))
    assert all(p["end_s"] > p["start_s"] for p in phases)
    assert all(a["end_s"] == b["start_s"] for a, b in zip(phases, phases[1:], strict=False))
    assert phases[-1]["end_s"] == pytest.approx(accepted["duration_s"], abs=1e-6)
    df = pd.read_parquet(next(tmp_path.rglob("data/**/*.parquet")))
    closed = np.array([np.ravel(x)[0] for x in df["observation.hand_state"]])
    # Hands open, close for the carry, and open again.
    assert closed[0] == 0 and closed.max() == 1 and closed[-1] == 0
    obj = np.stack(df["observation.object_pose"].to_numpy())
    assert np.linalg.norm(obj[-1, :2] - obj[0, :2]) > 1.0  # it moved to the other stand
