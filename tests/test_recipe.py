"""Recipes: strict parsing with errors that name the key."""

from __future__ import annotations

import pytest

from datagen.demos.recipe import RecipeError, load_recipe, parse_recipe


def test_default_recipes_parse():
    r = load_recipe()
    assert r.name == "scaffold_frame_carry"
    assert r.object.kind == "scaffold_frame"
    assert 60 <= r.path.random.duration[0] <= r.path.random.duration[1] <= 120
    assert set(r.video.cameras) == {"head", "follow"}
    assert (r.video.width, r.video.height) == (224, 224)
    pp = load_recipe("datasets/scaffold_frame_pick_place.toml")
    assert pp.task.mode == "pick-and-place"


@pytest.mark.parametrize(
    "text, match",
    [
        ("colour = 'red'", "unknown recipe key colour"),
        ("[task]\nmode = 'juggle'", "task.mode 'juggle' is not one of start-grasped"),
        ("[object]\nmass = -1", "object.mass must be > 0"),
        ("[carry]\nhands = [2.0, 0, 0.9]", "carry.hands"),
        ("[path]\nmode = 'segments'", "needs at least one"),
        ("[path]\nmode = 'segments'\nsegments = [{type = 'fly'}]", "unknown path segment type"),
        ("[gates]\nmax_ik_errr = 1.0", "unknown recipe key gates.max_ik_errr"),
        ("[randomize]\nfloor_friction = [1.2, 0.8]", "randomize.floor_friction"),
        ("episodes = 'many'", "episodes must be an integer"),
        ("this is not toml", "not valid TOML"),
    ],
)
def test_bad_recipes_name_the_key(text, match):
    with pytest.raises(RecipeError, match=match):
        parse_recipe(text, name="bad")


def test_every_recipe_the_project_ships_parses():
    from pathlib import Path

    shipped = sorted(Path("datasets").glob("*.toml"))
    assert len(shipped) >= 10
    for path in shipped:
        assert load_recipe(path).name == path.stem


MINIMAL = "[object]\nkind = 'scaffold_frame'\n[task]\nmode = 'start-grasped'"


@pytest.mark.parametrize("name", ["scaffold_frame_carry_0.40m", "a-b_c.2"])
def test_recipe_names_follow_hugging_face_repo_names(name):
    assert parse_recipe(MINIMAL, name=name).name == name


@pytest.mark.parametrize("name", ["two words", "a..b", "a--b", ".hidden", "end-", "x" * 97, ""])
def test_recipe_names_hugging_face_refuses_are_refused(name):
    with pytest.raises(RecipeError, match="recipe name .* must be letters, digits"):
        parse_recipe(MINIMAL, name=name)


def test_missing_recipe_lists_choices(tmp_path):
    with pytest.raises(RecipeError, match="scaffold_frame_carry.toml"):
        load_recipe(tmp_path / "nope.toml")


def test_segments_in_degrees(short_recipe_text):
    r = parse_recipe(short_recipe_text, name="s")
    turn = r.path.segments[1]
    assert turn.type == "turn" and turn.angle == pytest.approx(0.785398, rel=1e-5)


def test_left_out_keys_take_the_default_recipes_values():
    import dataclasses

    full = load_recipe()
    short = parse_recipe('[object]\nkind = "scaffold_frame"\nmass_range = [2.0, 5.0]\n'
                         '[task]\nmode = "start-grasped"\n', name=full.name)
    # The carry pose, left out in both, is the object build's planned one.
    assert short.carry.hands is None and full.carry.hands is None
    # And the cameras: a recipe asks for them with its own [video] table.
    assert short.video is None and full.video is not None
    full = dataclasses.replace(full, video=None)
    assert dataclasses.replace(short, source="") == dataclasses.replace(full, source="")


@pytest.mark.parametrize("text, missing", [
    ("", r"object.kind \(or object.mesh\) and task.mode"),
    ("[object]\nkind = 'scaffold_frame'", "task.mode"),
    ("[task]\nmode = 'pick-and-place'", "object.kind"),
])
def test_required_keys(text, missing):
    with pytest.raises(RecipeError, match=f"lacks {missing}"):
        parse_recipe(text, name="short")


def test_unknown_object_kind_is_a_recipe_error():
    with pytest.raises(RecipeError, match="object.kind: unknown object 'grand_piano'"):
        parse_recipe("[object]\nkind = 'grand_piano'\n[task]\nmode = 'start-grasped'",
                     name="bad")


def test_a_mesh_is_found_beside_its_recipe(tmp_path, monkeypatch):
    folder = tmp_path / "parts"
    folder.mkdir()
    (folder / "bar.stl").write_bytes(b"")
    (folder / "bar.toml").write_text(
        "[object]\nmesh = 'bar.stl'\nunits = 'mm'\nmass = 2.0\n[task]\nmode = 'start-grasped'\n")
    monkeypatch.chdir(tmp_path)
    r = load_recipe(folder / "bar.toml")
    assert r.object.mesh == str((folder / "bar.stl").resolve())
    # An absolute path and a recipe given as text stay as written.
    text = "[object]\nmesh = '/data/bar.stl'\nmass = 2.0\n[task]\nmode = 'start-grasped'\n"
    (folder / "abs.toml").write_text(text)
    assert load_recipe(folder / "abs.toml").object.mesh == "/data/bar.stl"
    assert parse_recipe(text.replace("/data/", ""), name="t").object.mesh == "bar.stl"
