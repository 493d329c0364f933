"""Planned grasps checked on the rig, and a user mesh with no grasp given generating an
accepted demonstration end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from datagen.demos.generate import generate
from datagen.demos.recipe import parse_recipe
from datagen.sim.carry_plan import check_candidate, gait_poses, plan_build


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


def _pipe(tmp_path):
    """A 60 mm pipe, 1.4 m long along the file's z, saved in millimetres."""
    path = tmp_path / "pipe.stl"
    trimesh.creation.annulus(r_min=22, r_max=30, height=1400, sections=24).export(path)
    return path


def test_gait_poses_cover_walking_turning_and_side_stepping():
    poses = gait_poses()
    assert len(poses) > 40
    heights = np.array([p.root_height for p in poses])
    assert 0.6 < heights.min() and heights.max() < 0.85
    legs = np.array([p.joints[:12] for p in poses])
    assert np.ptp(legs, axis=0).max() > 0.3  # the legs really swing


def test_rig_check_sees_an_object_pushed_into_the_body(tmp_path):
    b = plan_build(_pipe(tmp_path), units="mm", mass=3.0, out_dir=tmp_path / "b")
    checks = b.meta["grasp_plan"]["rig_checks"]
    chosen = b.meta["grasp_plan"]["choice"]
    assert checks[chosen]["passed"] and checks[chosen]["max_penetration"] <= 0.005
    cand = dict(b.meta["grasp_plan"]["candidates"][chosen])
    # Turned so the pipe points straight at the robot, 0.3 m ahead: it runs
    # through the torso.
    rot = np.asarray(cand["rotation"])
    swap = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    cand |= {"rotation": (swap @ rot).tolist(), "left": [0.2, 0.0, 0.0],
             "right": [0.2, -0.0, 0.0], "hands": [0.30, 0.0, 0.92]}
    bad = check_candidate(b, cand, index=99)
    assert not bad["passed"] and bad["max_penetration"] > 0.05
    assert "into the robot" in bad["reason"]


def test_a_mesh_with_no_grasp_generates_an_accepted_episode(tmp_path):
    path = _pipe(tmp_path)
    recipe = parse_recipe(f"""
episodes = 1
seed = 3
max_seconds = 40.0

[object]
mesh = "{path}"
units = "mm"
mass = 3.0

[task]
mode = "start-grasped"
settle = 0.5
end_stand = 0.5

[path]
mode = "segments"
segments = [
  {{type = "walk", distance = 0.8, speed = 0.4}},
  {{type = "turn", angle_deg = 40, rate = 0.5}},
  {{type = "side", distance = 0.2, speed = 0.2}},
]
""", name="pipe")
    summary = generate(recipe, out=tmp_path / "out", workers=1, progress=False)
    assert summary.accepted == 1, summary.to_dict()
    ep = json.loads((tmp_path / "out" / "meta" / "haul_episodes.jsonl").read_text().splitlines()[0])
    assert ep["gates"]["max_object_robot_penetration"] <= 0.01
    assert ep["gates"]["max_ik_error"] < 0.04
    build = json.loads((tmp_path / "out" / "meta" / "objects" / ep["build_hash"] / "meta.json")
                       .read_text()) if (tmp_path / "out" / "meta" / "objects").is_dir() else None
    if build is not None:
        assert build["grasp_source"] == "planned"
