"""A generation whose every attempt fails says what exists: no dataset, and where the
rejections are listed."""

from __future__ import annotations

import pathlib
import re

import pytest

from datagen.demos.generate import GenerateError, generate
from datagen.demos.recipe import parse_recipe

HOPELESS = """
episodes = 1
seed = 4
max_seconds = 20.0

[object]
kind = "scaffold_tube"
mass = 1.0

[task]
mode = "start-grasped"
settle = 0.3
end_stand = 0.3

[path]
mode = "segments"
segments = [{type = "walk", distance = 0.3, speed = 0.3}]

[gates]
max_ik_error = 0.000001
"""


def test_all_attempts_rejected_names_what_exists(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(GenerateError) as err:
        generate(parse_recipe(HOPELESS, name="hopeless"), out=out, workers=1, progress=False)
    msg = str(err.value)
    assert "only 0 of 1 episodes passed" in msg and "max_ik_error" in msg
    assert "no dataset was written" in msg and "rejected.jsonl" in msg
    assert not out.exists()
    listed = re.search(r"listed in (\S+rejected\.jsonl)", msg).group(1)
    assert pathlib.Path(listed).is_file()
