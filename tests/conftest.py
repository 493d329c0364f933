"""Shared fixtures: small recipes and a generated dataset reused across tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent

SHORT_CARRY = """
episodes = 2
seed = 7
max_seconds = 60.0

[object]
kind = "scaffold_frame"
mass = 3.0

[carry]
hands = [0.40, 0.0, 0.92]
height_range = [0.0, 0.0]
forward_range = [0.0, 0.0]

[task]
mode = "start-grasped"
settle = 0.5
end_stand = 0.5

[path]
mode = "segments"
segments = [
  {type = "walk", distance = 1.2, speed = 0.4},
  {type = "turn", angle_deg = 45, rate = 0.5},
  {type = "walk", distance = 0.6, speed = 0.3},
]

[randomize]
floor_friction = [0.9, 1.1]
start_yaw_deg = [-30.0, 30.0]
speed_scale = [1.0, 1.0]
"""


@pytest.fixture(scope="session")
def short_recipe_text() -> str:
    return SHORT_CARRY


@pytest.fixture(scope="session")
def short_dataset(tmp_path_factory) -> Path:
    """Two short start-grasped episodes, generated serially through the CLI code."""
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe

    out = tmp_path_factory.mktemp("gen") / "short"
    recipe = parse_recipe(SHORT_CARRY, name="short")
    generate(recipe, out=out, workers=1, progress=False)
    return out


def _three_episodes(tmp_path_factory, name: str, text: str) -> Path:
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe

    out = tmp_path_factory.mktemp("gen3") / name
    generate(parse_recipe(text.replace("episodes = 2", "episodes = 3"), name=name), out=out,
             workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def frame_dataset3(tmp_path_factory) -> Path:
    """Three short scaffold-frame episodes: training holds out the last two."""
    return _three_episodes(tmp_path_factory, "short", SHORT_CARRY)


@pytest.fixture(scope="session")
def tube_dataset3(tmp_path_factory) -> Path:
    """Three short scaffold-tube episodes at the build's planned carry pose."""
    text = (SHORT_CARRY.replace('kind = "scaffold_frame"', 'kind = "scaffold_tube"')
            .replace("hands = [0.40, 0.0, 0.92]\n", "").replace("mass = 3.0", "mass = 1.5"))
    return _three_episodes(tmp_path_factory, "tube", text)
