"""Evaluation trials and policy rollouts saved as haul datasets."""

from __future__ import annotations

import numpy as np
import pytest


def test_trial_starts_cycle_references_then_later_starts():
    from learning.evaluate import trial_starts

    # 70 s and 40 s references: later starts leave more than 31 s.
    assert trial_starts([3500, 2000], 5) == [(0, 0), (1, 0), (0, 500), (1, 500 % 451), (0, 1000)]
    assert trial_starts([1000], 2) == [(0, 0), (0, 0)]  # too short for a later start


@pytest.fixture(scope="module")
def ds3(short_recipe_text, tmp_path_factory):
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe

    ds = tmp_path_factory.mktemp("rollouts") / "ds3"
    text = short_recipe_text.replace("episodes = 2", "episodes = 3")
    generate(parse_recipe(text, name="short3"), out=ds, workers=1, progress=False)
    return ds


def test_eval_saves_rollouts_as_a_haul_dataset_lerobot_loads(ds3, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from datagen.dataset.reader import read_jsonl
    from datagen.dataset.validate import validate
    from learning.evaluate import evaluate

    out = tmp_path / "roll"
    res = evaluate(None, dataset=ds3, masses=[1.0, 3.0], episodes=2, max_s=1.5, rollouts=out)
    rows = read_jsonl(out / "meta" / "haul_episodes.jsonl")
    assert [(r["mass"], r["reference_episode"]) for r in rows] == [
        (1.0, 1), (1.0, 2), (3.0, 1), (3.0, 2)]
    ds = LeRobotDataset("haul/rollouts", root=out)
    assert ds.num_episodes == 4
    for r in rows:
        assert r["frames"] == round(r["carried_s"] / 0.02)
        assert r["kind"] == "base" and r["simulated_mass"] == r["mass"]
    # The first recorded frame is the reference's state at the trial's start.
    import pandas as pd

    ref = pd.concat(pd.read_parquet(f) for f in sorted((ds3 / "data").rglob("*.parquet")))
    roll = pd.concat(pd.read_parquet(f) for f in sorted((out / "data").rglob("*.parquet")))
    r0 = ref[(ref.episode_index == 1) & (ref.frame_index == 0)].iloc[0]
    o0 = roll[(roll.episode_index == 0) & (roll.frame_index == 0)].iloc[0]
    np.testing.assert_allclose(o0["observation.state"], r0["observation.state"], atol=1e-6)
    report = validate(out)
    assert report["ok"], [c for c in report["checks"] if c["status"] == "fail"]
    assert res["rollouts"] == str(out.resolve())
    assert (out / "meta" / "objects").is_dir()


def test_viewer_compares_a_rollout_with_the_reference_it_tracked(ds3, tmp_path):
    from learning.evaluate import evaluate
    from web.app import Viewer
    from web.episode_store import EpisodeStore

    out = tmp_path / "roll"
    # Two trials on the two held-out references (episodes 1 and 2) from their start.
    evaluate(None, dataset=ds3, masses=[1.0], episodes=2, max_s=1.0, rollouts=out)
    v = Viewer(EpisodeStore(out), compare=EpisodeStore(ds3), port=0)
    try:
        v.load_episode(1)  # the rollout of reference episode 2
        v.set_frame(0)
        gpos, _ = v.ghost_robot.poses()
        pos, _ = v.robot.poses()
        # At frame 0 the rollout is the reference's own start state: the ghost
        # (reference episode 2, not episode 1) coincides with the robot.
        np.testing.assert_allclose(gpos, pos, atol=1e-5)
    finally:
        v.close()


def test_eval_pools_the_held_out_references_of_several_datasets(ds3, tmp_path):
    import shutil

    from learning.evaluate import evaluate
    from learning.train import TrainError

    twin = tmp_path / "twin"
    shutil.copytree(ds3, twin)
    one = evaluate(None, dataset=ds3, masses=[3.0], episodes=2, max_s=1.5)
    both = evaluate(None, dataset=[ds3, twin], masses=[3.0], episodes=4, max_s=1.5)
    assert both["held_out_episodes"] == {str(ds3.resolve()): [1, 2], str(twin.resolve()): [1, 2]}
    rows = both["masses"]["3.0"]["trial_results"]
    assert [(r["reference_dataset"], r["reference_episode"]) for r in rows] == [
        (str(ds3), 1), (str(ds3), 2), (str(twin), 1), (str(twin), 2)]
    assert both["trial_datasets"] == [str(ds3), str(ds3), str(twin), str(twin)]
    # The twin's references are the same motions: its trials repeat the first
    # dataset's exactly, and those are the single-dataset evaluation's.
    alone = [(r["reference_episode"], r["carried_s"]) for r in one["masses"]["3.0"]["trial_results"]]
    assert [(r["reference_episode"], r["carried_s"]) for r in rows[:2]] == alone
    assert [(r["reference_episode"], r["carried_s"]) for r in rows[2:]] == alone
    assert "reference_dataset" not in one["masses"]["3.0"]["trial_results"][0]
    # Run three trials at a time instead of four: the same trials, the same outcomes.
    split = evaluate(None, dataset=[ds3, twin], masses=[3.0], episodes=4, max_s=1.5, batch=3)
    assert split["trial_batch"] == 3 and both["trial_batch"] == 4
    assert split["masses"]["3.0"]["trial_results"] == rows
    for key in ("anchor_pos_error_m", "joint_pos_error_rad", "object_rot_error_rad"):
        np.testing.assert_allclose(split["masses"]["3.0"][key], both["masses"]["3.0"][key],
                                   rtol=1e-6)
    with pytest.raises(TrainError, match="at least 1 trial"):
        evaluate(None, dataset=ds3, masses=[1.0], episodes=2, batch=0)
    with pytest.raises(TrainError, match="one reference dataset"):
        evaluate(None, dataset=[ds3, twin], masses=[1.0], episodes=2, rollouts=tmp_path / "r")
    # Another object's references cannot be pooled with these.
    (obj,) = (twin / "meta" / "objects").iterdir()
    obj.rename(obj.with_name("0" * 16))
    with pytest.raises(TrainError, match="evaluate one object at a time"):
        evaluate(None, dataset=[ds3, twin], masses=[1.0], episodes=2, max_s=0.5)
