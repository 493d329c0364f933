"""MJCF/USD exports, add_to_spec, build folders and the command line."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import trimesh
from test_objects_helpers import u_shape

from datagen.cli import main as haul_main
from objects import ObjectError, add_to_spec, build_object, catalog_names, load_build
from objects.export import read_usd_summary
from objects.geometry import matrix_from_quat


def main(argv: list[str]) -> int:
    """``haul objects ...``; the leading ``objects`` may be left out."""
    return haul_main(argv if argv[0] == "objects" else ["objects", *argv])


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


@pytest.mark.parametrize("name", catalog_names())
def test_usd_schema_and_mass_match_mjcf(name):
    from pxr import Usd, UsdPhysics

    b = build_object(name)
    s = read_usd_summary(b.usd_path)
    assert s["up_axis"] == "Z" and s["meters_per_unit"] == 1.0 and s["kilograms_per_unit"] == 1.0
    assert s["default_prim"] == f"/{name}"
    assert s["rigid_bodies"] == [f"/{name}"]  # on the root and only there
    assert len(s["collision_meshes"]) == len(b.hulls)
    assert all(c["approximation"] == "convexHull" for c in s["collision_meshes"])
    assert s["visual_is_mesh"] and not s["visual_has_collision"]
    stage = Usd.Stage.Open(str(b.usd_path))
    for p in stage.Traverse():
        if p.HasAPI(UsdPhysics.CollisionAPI):
            assert p.HasAPI(UsdPhysics.MeshCollisionAPI)

    model = mujoco.MjModel.from_xml_path(str(b.mjcf_path))
    assert s["mass"] == pytest.approx(model.body_mass[1], rel=1e-6)
    np.testing.assert_allclose(s["com"], model.body_ipos[1], atol=1e-6)
    np.testing.assert_allclose(s["diagonal_inertia"], model.body_inertia[1], rtol=1e-5)

    # the same full inertia tensor, whatever the principal-axis ordering
    def full(q, d):
        r = matrix_from_quat(q)
        return r @ np.diag(d) @ r.T

    i_usd = full(s["principal_axes_wxyz"], s["diagonal_inertia"])
    i_mj = full(model.body_iquat[1], model.body_inertia[1])
    np.testing.assert_allclose(i_usd, i_mj, rtol=1e-4, atol=1e-7 * np.abs(i_mj).max())
    np.testing.assert_allclose(i_mj, b.inertia, rtol=1e-4, atol=1e-7 * np.abs(i_mj).max())
    assert model.site(f"{name}/grasp_left").pos[1] > 0


def test_mjcf_attaches_into_another_spec(tmp_path):
    b = build_object("scaffold_frame", out_dir=tmp_path / "frame")
    host = mujoco.MjSpec()
    host.meshdir = str(tmp_path / "elsewhere")
    host.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
    frame = host.worldbody.add_frame(pos=[0, 0, 1])
    host.attach(mujoco.MjSpec.from_file(str(b.mjcf_path)), frame=frame, prefix="obj/")
    model = host.compile()
    assert model.body("obj/scaffold_frame").mass == pytest.approx(b.mass)


def test_add_to_spec_contract(tmp_path):
    b = build_object("pipe_with_fitting", out_dir=tmp_path / "pipe")
    spec = mujoco.MjSpec()
    spec.meshdir = "/nonexistent/meshdir"  # like the G1 MJCF setting its own meshdir
    body = add_to_spec(spec, b, name="load", pos=(0, 0, 1), mass=2 * b.mass)
    add_to_spec(spec, b, name="load2", freejoint=False, contype=4, conaffinity=2)
    assert body.name == "load"
    model = spec.compile()
    bid = model.body("load").id
    assert model.body_mass[bid] == pytest.approx(2 * b.mass)
    np.testing.assert_allclose(model.body_ipos[bid], b.com, atol=1e-9)
    i_mj = matrix_from_quat(model.body_iquat[bid]) @ np.diag(model.body_inertia[bid])
    i_mj = i_mj @ matrix_from_quat(model.body_iquat[bid]).T
    np.testing.assert_allclose(i_mj, 2 * b.inertia, rtol=1e-5, atol=1e-9)
    assert model.jnt_type[model.body_jntadr[bid]] == mujoco.mjtJoint.mjJNT_FREE
    assert model.body_jntnum[model.body("load2").id] == 0
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != bid:
            continue
        gname = model.geom(g).name
        if gname == "load/visual":
            assert (model.geom_contype[g], model.geom_conaffinity[g], model.geom_group[g]) == (
                0,
                0,
                2,
            )
        else:
            assert gname.startswith("load/hull_") and model.geom_group[g] == 3
    assert model.site("load/grasp_left").pos[1] > 0 > model.site("load/grasp_right").pos[1]
    assert model.mesh("load2/visual") is not None
    with pytest.raises(ObjectError, match="already has a body"):
        add_to_spec(spec, b, name="load")


def test_load_build_roundtrip_and_validation(tmp_path):
    b = build_object("ladder", out_dir=tmp_path / "ladder")
    again = load_build(b.dir)
    assert again.build_hash == b.build_hash and again.mass == b.mass
    np.testing.assert_allclose(again.inertia, b.inertia)
    assert len(again.hulls) == 10 and again.visual_mesh.is_watertight
    meta = json.loads((b.dir / "meta.json").read_text())
    for key in ("build_hash", "collision", "versions", "params", "principal_axes"):
        assert key in meta
    assert meta["versions"]["mujoco"] == mujoco.__version__
    with pytest.raises(ObjectError, match="no meta.json"):
        load_build(tmp_path)
    (b.dir / "hulls" / "hull_003.obj").unlink()
    with pytest.raises(ObjectError, match="incomplete"):
        load_build(b.dir)


def test_out_dir_that_is_not_a_build_is_refused(tmp_path):
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.txt").write_text("keep me")
    with pytest.raises(ObjectError, match="not a haul build folder"):
        build_object("ladder", out_dir=tmp_path / "precious")


def test_failed_write_leaves_no_build_folder(tmp_path, monkeypatch):
    import objects.build as build_mod

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(build_mod, "write_usd", boom)
    with pytest.raises(RuntimeError):
        build_object("ladder", out_dir=tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------- CLI


def test_cli_list_json_is_one_document(capsys):
    assert main(["objects", "list", "--json"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    assert [k["name"] for k in doc["kinds"]] == catalog_names()


def test_cli_build_and_show_json(tmp_path, capsys):
    out_dir = tmp_path / "tube"
    rc = main(
        [
            "objects",
            "build",
            "scaffold_tube",
            "--param",
            "length=1.5",
            "scale=0.4",
            "--mass",
            "1.2",
            "--out",
            str(out_dir),
            "--json",
        ]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["mass"] == 1.2 and doc["params"]["length"] == 1.5 and doc["dir"] == str(out_dir)
    assert main(["show", str(out_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["build_hash"] == doc["build_hash"]
    assert main(["show", "ladder", "--json"]) == 0
    assert "EN 131" in json.loads(capsys.readouterr().out)["doc"]


def test_cli_mesh_build_json_keeps_stdout_clean(tmp_path, capfd):
    path = tmp_path / "u.obj"
    u_shape().export(path)
    rc = main(
        [
            "build",
            str(path),
            "--mass",
            "1",
            "--out",
            str(tmp_path / "b"),
            "--json",
            "--grasp",
            "left=0,0.2,0",
            "--grasp",
            "right=0,-0.2,0",
            "--threshold",
            "0.08",
        ]
    )
    assert rc == 0
    out = capfd.readouterr().out  # fd-level: CoACD's native logging must not reach stdout
    doc = json.loads(out)
    assert doc["hull_count"] >= 2 and doc["grasp_source"] == "given"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["build", "nope"], "valid catalog names"),
        (["build", "ladder", "--param", "rungs=0"], "2 <= rungs <= 30"),
        (["build", "ladder", "--param", "rungs"], "key=value"),
        (["build", "ladder", "--mass", "-3"], "0 < mass"),
        (["build", "missing.obj", "--mass", "1"], "does not exist"),
        (["build", "ladder", "--grasp", "left=1,2"], "left=X,Y,Z"),
        (["build", "ladder", "--grasp", "left=0,0.2,0"], "right grasp is missing"),
        (["build", "ladder", "--extra-mass", "1@0,0"], "three finite numbers"),
        (["show", "nowhere"], "neither a build folder nor a catalog name"),
    ],
)
def test_cli_errors_are_one_line_on_stderr(argv, needle, tmp_path, capsys):
    rc = main([*argv, "--out", str(tmp_path / "o")] if argv[0] == "build" else argv)
    cap = capsys.readouterr()
    assert rc == 2 and cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("haul: ") and needle in lines[0]
    assert not (tmp_path / "o").exists()


def test_cli_units_error(tmp_path, capsys):
    m = trimesh.creation.box((40, 600, 350))
    path = tmp_path / "big.stl"
    m.export(path)
    assert main(["build", str(path), "--mass", "1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--units mm" in err and not (tmp_path / "o").exists()
