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


SHORT = HOPELESS.replace("max_ik_error = 0.000001", "")


def test_resume_refuses_shards_written_with_other_features(tmp_path):
    import json

    out = tmp_path / "out"
    recipe = parse_recipe(SHORT, name="short")
    assert generate(recipe, out=out, workers=1, progress=False).accepted == 1
    info = next((tmp_path / ".out.haul-work" / "shards").glob("ep_*/meta/info.json"))
    doc = json.loads(info.read_text())
    del doc["features"]["observation.environment_state"]  # as an older haul wrote it
    info.write_text(json.dumps(doc))
    with pytest.raises(GenerateError, match="missing now: observation.environment_state"):
        generate(recipe, out=out, episodes=2, workers=1, progress=False, resume=True)
    assert json.loads((out / "meta" / "haul.json").read_text())["complete"]  # untouched


def test_a_mesh_without_a_grasp_fails_before_any_worker_starts(tmp_path, monkeypatch):
    import trimesh

    from datagen.demos import generate as gen
    from objects.errors import ObjectError

    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))
    pebble = tmp_path / "pebble.obj"
    trimesh.creation.icosphere(radius=0.08).export(pebble)
    recipe = parse_recipe(SHORT.replace('kind = "scaffold_tube"', f'mesh = "{pebble}"'),
                          name="pebble")

    def no_workers(*args, **kwargs):
        raise AssertionError("workers started for an object that cannot be built")

    monkeypatch.setattr(gen, "_Executor", no_workers)
    out = tmp_path / "out"
    with pytest.raises(ObjectError, match="offers no bimanual grasp"):
        generate(recipe, out=out, workers=2, progress=False)
    assert not out.exists() and not gen.work_dir(out).exists()
