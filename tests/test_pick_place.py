"""Pick-and-place's closed loop: the alignment, early stops, rack heights, the schedule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagen.demos.align import AlignConfig, Aligner, heading_error
from datagen.demos.episode import PHASE_ID, Schedule, phase_times
from datagen.demos.generate import run_attempt
from datagen.demos.path import approach
from datagen.demos.recipe import MIN_RACK_HEIGHT, RecipeError, load_recipe, parse_recipe

ROOT = Path(__file__).resolve().parent.parent


def test_alignment_converges_from_a_30cm_20deg_offset_on_flat_ground():
    from datagen.sim.carry_arms import carry_arm_targets, walk_step
    from datagen.sim.locomotion import LocomotionPolicy
    from datagen.sim.policy_config import builtin_policy
    from datagen.sim.rig import CONTROL_DT, RigBuilder, RigConfig
    from datagen.sim.rotations import wrap_angle, yaw_of

    cfg = builtin_policy("ppo")
    rig = RigBuilder(RigConfig(kp=cfg.kp, kd=cfg.kd)).compile()
    d = rig.make_data()
    loco = LocomotionPolicy(cfg, num_envs=1, arm_mask=True)
    arms = carry_arm_targets()
    rig.reset(d, pos=(-0.3, 0.0, 0.76), yaw=np.radians(20.0))
    for _ in range(50):
        walk_step(rig, d, loco, arm_targets=arms)
    aligner = Aligner(dt=CONTROL_DT)
    status = "moving"
    while status not in ("done", "timeout"):
        root = rig.root_pose(d)
        yaw = float(yaw_of(root[3:7]))
        gait = None if loco.standing[0] else float(loco.phase[0, 0])
        cmd, status = aligner.step(heading_error(-root[:2], yaw), float(wrap_angle(-yaw)),
                                   gait_phase=gait)
        loco.set_command(cmd)
        walk_step(rig, d, loco, arm_targets=arms)
    root = rig.root_pose(d)
    assert status == "done"
    err = float(np.linalg.norm(root[:2]))
    yaw_err = abs(float(yaw_of(root[3:7])))
    assert err <= AlignConfig().accept_tol, err
    assert yaw_err <= AlignConfig().accept_yaw, np.degrees(yaw_err)
    assert root[2] > 0.6  # standing


def test_a_failed_grasp_ends_the_attempt_at_the_close(tmp_path):
    # A reach far too short for the hands to arrive: they close off the grasps.
    text = load_recipe(ROOT / "datasets" / "scaffold_frame_pick_place.toml").source.replace(
        'mode = "pick-and-place"', 'mode = "pick-and-place"\nreach = 0.1')
    info = run_attempt(text, "pp", 0, str(tmp_path))
    assert not info["accepted"]
    assert [r.split()[0] for r in info["reasons"]] == ["grasp_offset"], info["reasons"]
    assert info["rejected_phases"] == {"grasp_offset": "close"}
    # It ended in the close: no carry, and nothing written.
    assert info["phases"][-1]["phase"] == "close"
    assert info["duration_s"] < 15.0
    assert not any(tmp_path.iterdir())


def test_a_rack_below_the_reach_is_refused_with_the_figure():
    base = "[object]\nkind = 'scaffold_frame'\n[task]\nmode = 'pick-and-place'\n"
    with pytest.raises(RecipeError, match=f"below {MIN_RACK_HEIGHT} m"):
        parse_recipe(base + "pick_height = [0.5, 0.8]\n", name="low")
    ok = parse_recipe(base + f"place_height = [{MIN_RACK_HEIGHT}, 0.8]\n", name="ok")
    assert ok.task.place_height == (MIN_RACK_HEIGHT, 0.8)


def test_approach_ends_at_rest_on_the_goal_and_the_schedule_splices_it():
    ref = approach((0.0, 0.0, 0.0), (0.4, -0.1, 0.3), speed=0.25, dt=0.02)
    np.testing.assert_allclose(ref.pose[-1], [0.4, -0.1, 0.3], atol=1e-9)
    assert np.abs(ref.velocity[-1]).max() < 1e-6
    # Integrating the heading-frame velocity gives the poses back.
    yaw = ref.pose[:, 2]
    vx = np.cos(yaw) * ref.velocity[:, 0] - np.sin(yaw) * ref.velocity[:, 1]
    assert np.sum(vx) * 0.02 == pytest.approx(0.4, abs=0.01)
    ids = np.array([PHASE_ID["settle"]] * 3 + [PHASE_ID["approach"]] * 5 + [PHASE_ID["align"]])
    sched = Schedule(np.zeros((9, 3)), np.zeros((9, 3)), ids)
    sched.splice(3, sched.run_end(3), ref)
    assert len(sched) == 3 + len(ref.t) + 1
    sched.extend(len(sched) - 1, 4)
    times = phase_times(sched.phase)
    assert [t["phase"] for t in times] == ["settle", "approach", "align"]
    assert times[2]["end_s"] - times[2]["start_s"] == pytest.approx(5 * 0.02)


def test_the_viewer_timeline_shows_the_phases():
    from web.app import phase_runs, phase_timeline
    from web.episode_store import Episode

    meta = {"phases": [{"phase": "settle", "start_s": 0.0, "end_s": 1.0},
                       {"phase": "align", "start_s": 1.0, "end_s": 1.5}]}
    ep = Episode(0, 50.0, {"observation.root_pose": np.zeros((75, 7))}, meta)
    runs = phase_runs(ep)
    assert runs == [("settle", 0, 50), ("align", 50, 75)]
    assert phase_timeline(runs, 60, 50.0) == "settle 0.0 s · **▶ align 1.0 s**"
    # A dataset without phase times: the recorded ids, by number.
    ids = np.array([0] * 3 + [10] * 2, float)[:, None]
    old = Episode(0, 50.0, {"observation.root_pose": np.zeros((5, 7)),
                            "observation.task_phase": ids})
    assert phase_runs(old) == [("phase 0", 0, 3), ("phase 10", 3, 5)]


def test_the_summary_gives_acceptance_placement_and_rejections_per_phase():
    from datagen.dataset.validate import placement_accuracy
    from datagen.demos.generate import Summary, rejections_by_phase

    infos = [{"accepted": True, "gates": {"place_error": e}} for e in (0.01, 0.02, 0.03, 0.10)]
    infos += [{"accepted": False, "rejected_phases": {"grasp_offset": "close"}},
              {"accepted": False, "rejected_phases": {"grasp_offset": "close",
                                                      "mean_foot_slide": ""}}]
    p = placement_accuracy(infos)
    assert p["episodes"] == 4
    assert p["mean"] == pytest.approx(0.04) and p["median"] == pytest.approx(0.025)
    assert p["p95"] == pytest.approx(np.percentile([0.01, 0.02, 0.03, 0.10], 95))
    by_phase = rejections_by_phase(infos)
    assert by_phase == {"grasp_offset@close": 2, "mean_foot_slide": 1}
    s = Summary(out="x", accepted=4, rejected=2, reasons={"grasp_offset": 2}, frames=10,
                sim_s=1.0, wall_s=1.0, workers=1, by_phase=by_phase, placement=p)
    text = s.text()
    assert "(67 % of attempts accepted)" in text
    assert "placement error: mean 4.0 cm, median 2.5 cm" in text
    assert "rejected 2x by phase: grasp_offset@close" in text
    assert s.to_dict()["acceptance_rate"] == pytest.approx(4 / 6)
