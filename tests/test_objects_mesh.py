"""User meshes: formats, units, repairs, refusals, grasps, CoACD and the caches."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_objects_helpers import FAST_COACD, u_shape

from objects import ObjectError, build_object, load_build
from objects.build import auto_shell_thickness
from objects.meshes import face_slabs, is_closed, thicken


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


def _coverage(hulls, points):
    best = np.full(len(points), np.inf)
    for h in hulls:
        d = points @ h.face_normals.T - np.einsum("ij,ij->i", h.face_normals, h.triangles[:, 0])
        best = np.minimum(best, np.clip(d.max(axis=1), 0, None))
    return best


GRASPS = {
    "left": {"pos": [0, 0.2, 0], "quat": [1, 0, 0, 0]},
    "right": {"pos": [0, -0.2, 0], "quat": [1, 0, 0, 0]},
}


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply", ".off", ".glb"])
def test_every_format_builds(tmp_path, suffix):
    mesh = u_shape()
    if suffix == ".glb":  # glTF is +Y up: store it that way, haul turns it Z up
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    grasps = GRASPS
    if suffix == ".glb":  # grasps are in file coordinates too: object +y is file -z
        grasps = {"left": {"pos": [0, 0, -0.2]}, "right": {"pos": [0, 0, 0.2]}}
    path = tmp_path / f"bracket{suffix}"
    mesh.export(path)
    b = build_object(path, mass=1.5, grasps=grasps, coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert b.grasp_frames["left"][0][1] == pytest.approx(0.2)
    np.testing.assert_allclose(np.sort(b.extents), np.sort([0.04, 0.6, 0.35]), atol=1e-6)
    np.testing.assert_allclose(b.extents, [0.04, 0.6, 0.35], atol=1e-6)
    assert b.mass == 1.5 and b.meta["collision"]["method"] == "coacd"
    assert b.meta["collision"]["coacd"]["threshold"] == 0.05


@settings(
    max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(w=st.floats(0.4, 0.9), h=st.floats(0.15, 0.5), bar=st.floats(0.02, 0.07))
# A thin bar the cut-down search of FAST_COACD (60 MCTS iterations) bulged by +10.9 %;
# the build's own CoACD settings fit it to +5.0 %.
@example(w=0.5808704231722318, h=0.33263911756121645, bar=0.0210197559588767)
def test_coacd_hulls_cover_surface_and_volume(tmp_path, w, h, bar):
    """CoACD with threshold 0.05, at the build's own settings, on a box-like non-convex
    solid: every sampled surface point is within 2 mm of the hull union, and the summed
    hull volume is within -1 %/+10 % of the mesh volume (hulls may overlap and bulge by up
    to the concavity threshold, never shrink much below the solid)."""
    path = tmp_path / "u.obj"
    u_shape(w, h, bar).export(path)
    b = build_object(path, mass=1.0, grasps=GRASPS, out_dir=tmp_path / "b", use_cache=False)
    pts, _ = trimesh.sample.sample_surface(b.visual_mesh, 3000, seed=2)
    assert _coverage(b.hulls, pts).max() < 0.002
    err = b.meta["collision"]["volume_error"]
    assert -0.01 < err < 0.10
    assert b.meta["collision"]["hull_count"] >= 2


def test_mm_mesh_is_refused_with_a_units_hint_and_accepted_with_units(tmp_path):
    m = u_shape(0.6, 1.7, 0.04)  # a 1.7 m frame...
    m.apply_scale(1000.0)  # ...saved in millimetres
    path = tmp_path / "frame.stl"
    m.export(path)
    with pytest.raises(ObjectError, match="--units mm") as err:
        build_object(path, mass=2.0, out_dir=tmp_path / "out")
    assert "1700" in str(err.value)
    assert not (tmp_path / "out").exists()
    b = build_object(
        path, mass=2.0, units="mm", params={"scale": 0.5}, coacd=FAST_COACD, out_dir=tmp_path / "ok"
    )
    assert b.extents.max() == pytest.approx(0.85, rel=1e-6)
    assert any("merged" in r for r in b.meta["mesh"]["repairs"])  # STL is unindexed


def test_repairs_are_reported(tmp_path):
    m = u_shape()
    faces = m.faces.copy()
    faces[:5] = faces[:5, ::-1]  # flipped normals
    faces = faces[1:]  # and a small hole (one missing triangle)
    broken = trimesh.Trimesh(
        m.vertices[faces.ravel()], np.arange(faces.size).reshape(-1, 3), process=False
    )  # unmerged vertices
    path = tmp_path / "broken.obj"
    broken.export(path)
    b = build_object(path, mass=1.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "b")
    text = " ".join(b.meta["mesh"]["repairs"])
    assert "merged" in text and "winding" in text and "filled" in text
    assert b.meta["visual"]["volume"] == pytest.approx(m.volume, rel=1e-6)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("", "empty"),
        ("v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n", "non-finite"),
        ("this is not a mesh \x00\x01", "mesh"),
    ],
)
def test_unusable_files_are_refused(tmp_path, content, needle):
    path = tmp_path / "bad.obj"
    path.write_text(content)
    with pytest.raises(ObjectError, match=needle):
        build_object(path, mass=1.0, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_unreadable_binary_and_missing_file(tmp_path):
    path = tmp_path / "bad.glb"
    path.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(ObjectError, match="bad.glb"):
        build_object(path, mass=1.0)
    with pytest.raises(ObjectError, match="does not exist"):
        build_object(tmp_path / "nothere.obj", mass=1.0)


def test_flat_mesh_becomes_a_shell(tmp_path):
    sheet = trimesh.Trimesh(
        [[0, -0.3, -0.2], [0, 0.3, -0.2], [0, 0.3, 0.2], [0, -0.3, 0.2]], [[0, 1, 2], [0, 2, 3]]
    )
    path = tmp_path / "sheet.ply"
    sheet.export(path)
    # No thickness given: an automatic shell, 1 % of the largest extent (6 mm here).
    auto = build_object(path, mass=1.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "a")
    t = auto_shell_thickness(0.6)
    assert t == pytest.approx(0.006)
    assert auto.meta["visual"]["volume"] == pytest.approx(0.6 * 0.4 * t, rel=1e-6)
    assert any("automatic" in r for r in auto.meta["mesh"]["repairs"])
    b = build_object(
        path,
        mass=1.0,
        params={"thickness": 0.01},
        grasps=GRASPS,
        coacd=FAST_COACD,
        out_dir=tmp_path / "b",
    )
    assert b.meta["visual"]["volume"] == pytest.approx(0.6 * 0.4 * 0.01, rel=1e-6)


def test_non_manifold_surface_becomes_face_slabs(tmp_path):
    # Three 0.5 x 0.3 fins on one shared edge: no single offset direction exists.
    fins = []
    for ang in (0.0, 2.0, 4.0):
        d = np.array([np.cos(ang), np.sin(ang), 0.0]) * 0.3
        fins.append(trimesh.Trimesh([[0, 0, -0.25], [0, 0, 0.25], d + [0, 0, 0.25],
                                     d + [0, 0, -0.25]], [[0, 1, 2], [0, 2, 3]]))
    surface = trimesh.util.concatenate(fins)
    surface.merge_vertices()
    assert not thicken(surface, 0.01).is_watertight
    slabs = face_slabs(surface, 0.01)
    assert is_closed(slabs) and slabs.volume == pytest.approx(3 * 0.5 * 0.3 * 0.01, rel=1e-6)
    path = tmp_path / "fins.obj"
    surface.export(path)
    b = build_object(path, mass=1.0, params={"thickness": 0.01}, grasps=GRASPS,
                     coacd=FAST_COACD, out_dir=tmp_path / "b", allow_loose_hulls=True)
    assert any("non-manifold" in r for r in b.meta["mesh"]["repairs"])
    assert b.meta["visual"]["volume"] == pytest.approx(3 * 0.5 * 0.3 * 0.01, rel=1e-3)


def test_thicken_makes_a_closed_shell():
    box = trimesh.creation.box((1, 1, 1))
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)
    shell = thicken(open_box, 0.02)
    assert shell.is_watertight and shell.volume > 0


def test_face_limit_and_simplify(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.2)  # 20480 faces
    path = tmp_path / "ball.obj"
    sphere.export(path)
    with pytest.raises(ObjectError, match="--simplify"):
        build_object(path, mass=1.0, max_faces=5000, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()
    b = build_object(
        path, mass=1.0, max_faces=5000, simplify=True, coacd=FAST_COACD, out_dir=tmp_path / "b",
        grasps=GRASPS,  # a ball offers no bar or rim to plan a grasp on
    )
    assert b.meta["visual"]["faces"] <= 5000
    assert b.meta["visual"]["volume"] == pytest.approx(sphere.volume, rel=0.03)
    assert any("simplified" in r for r in b.meta["mesh"]["repairs"])


def test_grasps_from_sidecar_and_units(tmp_path):
    m = u_shape()
    m.apply_scale(100.0)  # centimetres
    path = tmp_path / "bracket.obj"
    m.export(path)
    side = {"left": {"pos": [0, 20, 17.5]}, "right": {"pos": [0, -20, 17.5]}}
    (tmp_path / "bracket.grasps.json").write_text(json.dumps(side))
    b = build_object(path, mass=1.0, units="cm", coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert b.meta["grasp_source"] == "sidecar bracket.grasps.json"
    # file (cm, bbox centre at z=17.5 cm) -> object frame (m, origin at the bbox centre)
    np.testing.assert_allclose(b.grasp_frames["left"][0], [0, 0.2, 0], atol=1e-9)
    np.testing.assert_allclose(b.grasp_frames["right"][1], [1, 0, 0, 0], atol=1e-9)


def test_automatic_grasps_are_planned_and_recorded(tmp_path):
    path = tmp_path / "bar.obj"
    trimesh.creation.box((0.04, 0.8, 0.05)).export(path)
    b = build_object(path, mass=1.0, coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert b.meta["grasp_source"] == "planned"
    plan = b.meta["grasp_plan"]
    assert plan["chosen"]["kind"] == "bar" and plan["runner_up"] is not None
    assert b.meta["carry_pose"]["source"] == "planned"
    (pl, _), (pr, _) = b.grasp_frames["left"], b.grasp_frames["right"]
    assert pl[1] > 0 > pr[1] and np.linalg.norm(pl - pr) == pytest.approx(0.42, abs=0.02)


def test_grasps_with_left_on_the_right_are_refused(tmp_path):
    path = tmp_path / "bar.obj"
    trimesh.creation.box((0.04, 0.8, 0.05)).export(path)
    swapped = {"left": GRASPS["right"], "right": GRASPS["left"]}
    with pytest.raises(ObjectError, match="larger y"):
        build_object(path, mass=1.0, grasps=swapped, coacd=FAST_COACD, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_mesh_without_mass_is_refused(tmp_path):
    path = tmp_path / "bar.obj"
    trimesh.creation.box((0.04, 0.8, 0.05)).export(path)
    with pytest.raises(ObjectError, match="--mass"):
        build_object(path, coacd=FAST_COACD, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_caches_hit_on_rebuild_and_miss_on_change(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "fresh"))
    # catalog: whole-build cache
    a = build_object("ladder")
    assert not a.cache_hit and str(a.dir).startswith(str(tmp_path / "fresh"))
    again = build_object("ladder")
    assert again.cache_hit and again.dir == a.dir and again.build_hash == a.build_hash
    changed = build_object("ladder", params={"rungs": 9})
    assert not changed.cache_hit and changed.build_hash != a.build_hash
    # mesh: CoACD cache is shared across build folders, keyed by mesh + CoACD parameters
    path = tmp_path / "u.obj"
    u_shape().export(path)
    m1 = build_object(path, mass=1.0, grasps=GRASPS, coacd=FAST_COACD)
    assert not m1.meta["collision"]["coacd_cache_hit"]
    assert list((tmp_path / "fresh" / "coacd").glob("*.npz"))
    m2 = build_object(path, mass=2.0, grasps=GRASPS, coacd=FAST_COACD)  # new build, same hulls
    assert not m2.cache_hit and m2.meta["collision"]["coacd_cache_hit"]
    assert m2.meta["collision"]["hull_count"] == m1.meta["collision"]["hull_count"]
    m3 = build_object(path, mass=2.0, grasps=GRASPS, coacd=FAST_COACD)
    assert m3.cache_hit
    m4 = build_object(path, mass=2.0, grasps=GRASPS, coacd=FAST_COACD | {"threshold": 0.1})
    assert not m4.cache_hit and not m4.meta["collision"]["coacd_cache_hit"]
    assert load_build(m4.dir).build_hash == m4.build_hash


def test_bad_coacd_parameters(tmp_path):
    path = tmp_path / "u.obj"
    u_shape().export(path)
    with pytest.raises(ObjectError, match="auto, on, off"):
        build_object(path, mass=1.0, coacd={"preprocess_mode": "fast"})
    with pytest.raises(ObjectError, match="0.01 <= threshold <= 1.0"):
        build_object(path, mass=1.0, coacd={"threshold": 5})
    with pytest.raises(ObjectError, match="mm, cm, m"):
        build_object(path, mass=1.0, units="inch")


def _bar(a, b, width: float) -> trimesh.Trimesh:
    """A square bar ``width`` thick from point ``a`` to point ``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    T = trimesh.geometry.align_vectors([0, 0, 1], (b - a) / length)
    T[:3, 3] = (a + b) / 2
    return trimesh.creation.box((width, width, length), transform=T)


def test_overlapping_shells_are_one_solid_with_the_union_volume(tmp_path):
    # A cross of two 0.5 m bars, modelled as two boxes that share a 6-cm cube.
    a, b = trimesh.creation.box((0.5, 0.06, 0.06)), trimesh.creation.box((0.06, 0.5, 0.06))
    path = tmp_path / "cross.obj"
    trimesh.util.concatenate([a, b]).export(path)
    built = build_object(path, mass=2.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "b")
    union = 2 * 0.5 * 0.06 * 0.06 - 0.06**3
    assert built.meta["collision"]["reference_volume"] == pytest.approx(union, rel=1e-6)
    assert built.visual_mesh.body_count == 1 and built.visual_mesh.is_watertight
    assert any("merged its 2 closed shells" in r for r in built.meta["mesh"]["repairs"])
    # The inertia is the cross's, the shared cube counted once: about z, each
    # bar's (m/12)(L² + w²), less the cube's (m/12)(2w²) counted twice.
    rho = 2.0 / union
    bar_izz = rho * 0.5 * 0.06**2 * (0.5**2 + 0.06**2) / 12
    cube_izz = rho * 0.06**3 * (2 * 0.06**2) / 12
    izz = np.linalg.eigvalsh(np.asarray(built.meta["inertia"]))[-1]
    assert izz == pytest.approx(2 * bar_izz - cube_izz, rel=1e-4)


def test_a_solid_with_a_void_keeps_its_inner_shell(tmp_path):
    inner = trimesh.creation.box((0.2, 0.2, 0.2))
    inner.invert()
    path = tmp_path / "hollow.obj"
    trimesh.util.concatenate([trimesh.creation.box((0.4, 0.4, 0.4)), inner]).export(path)
    built = build_object(path, mass=2.0, grasps=GRASPS, coacd=FAST_COACD, out_dir=tmp_path / "b")
    assert built.meta["collision"]["reference_volume"] == pytest.approx(0.4**3 - 0.2**3)
    assert not any("closed shells" in r for r in built.meta["mesh"]["repairs"])


def test_thin_splayed_bars_are_decomposed_without_remeshing(tmp_path):
    # A sawhorse: CoACD's manifold remeshing (its auto mode runs it on this
    # solid) thickens the 3-4 cm bars and fills the legs' spread, +69 %.
    parts = [trimesh.creation.box((1.0, 0.08, 0.06),
                                  transform=trimesh.transformations.translation_matrix([0, 0, 0.67]))]
    for x in (-0.4, 0.4):
        parts += [_bar([x, s * 0.03, 0.66], [x, s * 0.30, 0.0], 0.04) for s in (-1, 1)]
        parts.append(_bar([x, -0.21, 0.22], [x, 0.21, 0.22], 0.03))
    path = tmp_path / "sawhorse.obj"
    trimesh.util.concatenate(parts).export(path)
    grasps = {"left": {"pos": [0, 0.2, 0.67]}, "right": {"pos": [0, -0.2, 0.67]}}
    built = build_object(path, mass=2.0, grasps=grasps, coacd=FAST_COACD, out_dir=tmp_path / "b")
    col = built.meta["collision"]
    assert col["coacd"]["preprocess_mode"] == "off"
    assert -0.01 < col["volume_error"] < 0.25
    pts, _ = trimesh.sample.sample_surface(built.visual_mesh, 3000, seed=2)
    assert _coverage(built.hulls, pts).max() < 0.002
    assert any("without CoACD's manifold remeshing" in r for r in built.meta["mesh"]["repairs"])
