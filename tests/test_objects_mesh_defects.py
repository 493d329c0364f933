"""Mesh-pipeline refusals and limits found by building real meshes from outside haul."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh
from test_objects_helpers import FAST_COACD, u_shape

from objects import ObjectError, build_object
from objects.decompose import limit_hull_vertices

GRASPS = {
    "left": {"pos": [0, 0.2, 0], "quat": [1, 0, 0, 0]},
    "right": {"pos": [0, -0.2, 0], "quat": [1, 0, 0, 0]},
}


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


def test_mesh_empty_after_repair_is_one_clear_error(tmp_path):
    path = tmp_path / "sliver.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # one zero-area triangle
    with pytest.raises(ObjectError, match="empty after repair: all 1 of its faces"):
        build_object(path, mass=1.0, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_truncated_binary_stl_says_truncated(tmp_path):
    box = trimesh.creation.box((0.4, 0.3, 0.2))
    path = tmp_path / "box.stl"
    box.export(path)
    data = path.read_bytes()
    assert struct.unpack("<I", data[80:84])[0] == 12
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[: 84 + 50 * 5 + 7])
    with pytest.raises(ObjectError, match="truncated: its header declares 12 triangles"):
        build_object(cut, mass=1.0, out_dir=tmp_path / "out")
    head_only = tmp_path / "head.stl"
    head_only.write_bytes(data[:40])
    with pytest.raises(ObjectError, match="truncated"):
        build_object(head_only, mass=1.0, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_ascii_stl_is_not_mistaken_for_truncated(tmp_path):
    box = trimesh.creation.box((0.4, 0.3, 0.2))
    path = tmp_path / "box.stl"
    path.write_bytes(trimesh.exchange.stl.export_stl_ascii(box).encode())
    b = build_object(path, mass=1.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert b.meta["visual"]["volume"] == pytest.approx(0.024, rel=1e-6)


def test_size_is_checked_after_scale(tmp_path):
    path = tmp_path / "fitting.obj"
    trimesh.creation.box((0.1, 0.05, 0.05)).export(path)  # 10 cm: plausible on its own
    with pytest.raises(ObjectError, match=r"implausibly small.*scale=0.1"):
        build_object(path, {"scale": 0.1}, mass=1.0, grasps=GRASPS, out_dir=tmp_path / "o")
    big = tmp_path / "big.obj"
    u_shape(0.6, 1.7, 0.04).apply_scale(8.0).export(big)  # 13.6 m: plausible on its own
    with pytest.raises(ObjectError, match=r"implausibly large.*scale=2"):
        build_object(big, {"scale": 2.0}, mass=1.0, grasps=GRASPS, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def _open_bowl() -> trimesh.Trimesh:
    """A hemispherical shell with no wall thickness, open at the top: concave and open."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    keep = sphere.triangles_center[:, 2] < 0.0
    bowl = sphere.copy()
    bowl.update_faces(keep)
    bowl.remove_unreferenced_vertices()
    return bowl


def test_loose_hulls_are_refused_unless_allowed(tmp_path):
    # Closing the bowl's rim gives a thin lens-shaped solid; CoACD's hulls of an
    # open bowl filled by repair are far larger than the little material it holds.
    bowl = _open_bowl()
    path = tmp_path / "bowl.obj"
    bowl.export(path)
    params = {"thickness": 0.004}
    b = build_object(path, params, mass=1.0, grasps=GRASPS, coacd=FAST_COACD,
                     out_dir=tmp_path / "b", allow_loose_hulls=True)
    err = b.meta["collision"]["volume_error"]
    if err <= 2.0:
        pytest.skip(f"CoACD fitted this shell within {err:+.0%}; no loose hulls to refuse")
    assert any("off the mesh's" in n for n in b.meta["notes"])
    with pytest.raises(ObjectError, match=r"collision hulls' volume is \+\d+% off"):
        build_object(path, params, mass=1.0, grasps=GRASPS, coacd=FAST_COACD,
                     out_dir=tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


def test_hull_volume_check_thresholds(tmp_path):
    from objects.build import _check_hull_volume

    notes: list[str] = []
    _check_hull_volume("m.obj", 0.10, {"thickness": 0.0}, notes, allow_loose=False)
    assert notes == []
    _check_hull_volume("m.obj", 0.94, {"thickness": 0.0}, notes, allow_loose=False)
    assert len(notes) == 1 and "+94%" in notes[0] and "--param thickness=T" in notes[0]
    with pytest.raises(ObjectError, match=r"\+1573%.*--param thickness=T"):
        _check_hull_volume("m.obj", 15.73, {"thickness": 0.0}, notes, allow_loose=False)
    _check_hull_volume("m.obj", 15.73, {"thickness": 0.0}, notes, allow_loose=True)
    assert len(notes) == 2


def test_hull_vertex_limit_keeps_the_hull_inside_and_close():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    hull = trimesh.Trimesh(pts * [0.5, 0.2, 0.1], process=True).convex_hull
    assert len(hull.vertices) > 256
    small = limit_hull_vertices(hull, 256)
    assert len(small.vertices) <= 256 and small.is_watertight
    assert small.volume <= hull.volume * (1 + 1e-9)
    assert small.volume > 0.93 * hull.volume
    # Every kept vertex is one of the original hull's (so the result lies inside it).
    d = np.min(np.linalg.norm(small.vertices[:, None] - hull.vertices[None], axis=2), axis=1)
    assert d.max() < 1e-12
    assert limit_hull_vertices(small, 256) is small


def test_built_hulls_respect_the_vertex_limit(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.25)  # 10k vertices, convex
    path = tmp_path / "ball.obj"
    sphere.export(path)
    b = build_object(path, mass=1.0, grasps=GRASPS, coacd={**FAST_COACD, "max_ch_vertex": 64},
                     out_dir=tmp_path / "b")
    assert max(b.meta["collision"]["hull_vertices"]) <= 64


def test_double_sided_surface_keeps_one_side(tmp_path):
    # Scene exporters write thin parts with every triangle twice, once each way;
    # cancelling the pairs would leave nothing.
    box = trimesh.creation.box((0.5, 0.6, 0.04))
    two = trimesh.Trimesh(box.vertices, np.vstack([box.faces, box.faces[:, ::-1]]), process=False)
    path = tmp_path / "panel.obj"
    two.export(path)
    b = build_object(path, mass=1.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert b.meta["visual"]["volume"] == pytest.approx(box.volume, rel=1e-6)
    assert b.meta["visual"]["faces"] == len(box.faces)
