"""Catalog kinds: validation, mass properties, hull coverage, MuJoCo compile and drop test."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from objects import ObjectError, add_to_spec, build_object, catalog_names
from objects import catalog as cat
from objects.geometry import box, tube
from objects.physics import make_extra_mass, mesh_mass_properties

SETTINGS = settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


def test_at_least_six_kinds_with_cited_sources():
    names = catalog_names()
    assert len(names) >= 6
    for required in (
        "scaffold_frame",
        "cross_brace",
        "walk_board",
        "scaffold_tube",
        "ladder",
        "pipe_with_fitting",
    ):
        assert required in names
    for n in names:
        k = cat.get_kind(n)
        assert "Source:" in k.doc and k.full_mass > 0
        assert 1.0 <= k.carry_mass <= 5.0


@pytest.mark.parametrize(
    ("name", "params", "needle"),
    [
        ("scaffold_frame", {"width": -1}, "width"),
        ("scaffold_frame", {"post_wall": 0.03}, "post_wall"),
        ("scaffold_tube", {"wall": 0.03}, "0 < wall < 0.02415"),
        ("scaffold_tube", {"length": "abc"}, "length"),
        ("scaffold_tube", {"scale": 0}, "0.05 < scale <= 2"),
        ("scaffold_tube", {"colour": 1}, "valid parameters: scale, length, od, wall"),
        ("ladder", {"rungs": 1}, "2 <= rungs <= 30"),
        ("ladder", {"rungs": 2.5}, "rungs"),
        ("pipe_with_fitting", {"fitting": "tee"}, "one of valve, flange"),
        ("walk_board", {"thickness": 0.6}, "thickness"),
        ("scaffold_frame", {"diagonal": "maybe"}, "true or false"),
    ],
)
def test_bad_parameters_are_refused_with_their_range(name, params, needle, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ObjectError) as err:
        build_object(name, params=params, out_dir=out)
    assert needle in str(err.value)
    assert not out.exists()


def test_unknown_name_lists_the_catalog():
    with pytest.raises(ObjectError, match="valid catalog names: scaffold_frame"):
        build_object("scafold_frame")


def test_bad_mass_refused(tmp_path):
    with pytest.raises(ObjectError, match="0 < mass <= 100"):
        build_object("scaffold_tube", mass=-1, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------- mass properties


@SETTINGS
@given(
    a=st.floats(0.02, 1.0),
    b=st.floats(0.02, 1.0),
    c=st.floats(0.02, 1.0),
    m=st.floats(0.1, 10.0),
)
def test_box_mass_com_inertia_analytic(a, b, c, m):
    part = box("b", (0.1, -0.2, 0.3), (a, b, c))
    mp = mesh_mass_properties(part.visual, m)
    assert mp.mass == pytest.approx(m)
    np.testing.assert_allclose(mp.com, [0.1, -0.2, 0.3], atol=1e-9)
    expect = m / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(np.diag(mp.inertia), expect, rtol=0.01)


@SETTINGS
@given(od=st.floats(0.01, 0.2), frac=st.floats(0.05, 0.95), length=st.floats(0.2, 2.0))
def test_tube_volume_com_and_inertia_analytic(od, frac, length):
    """Hollow tube: volume (so mass at a density), CoM and inertia within 1 %."""
    r_o = od / 2
    wall = frac * r_o
    r_i = r_o - wall
    part = tube("t", (0, 0, 0), (0, 0, length), od, wall)
    vol = math.pi * (r_o**2 - r_i**2) * length
    assert part.visual.volume == pytest.approx(vol, rel=0.01)
    m = 7850 * vol
    mp = mesh_mass_properties(part.visual, m)
    np.testing.assert_allclose(mp.com, [0, 0, length / 2], atol=1e-9)
    i_axis = m / 2 * (r_o**2 + r_i**2)
    i_perp = m / 12 * (3 * (r_o**2 + r_i**2) + length**2)
    np.testing.assert_allclose(np.diag(mp.inertia), [i_perp, i_perp, i_axis], rtol=0.01)


@SETTINGS
@given(od=st.floats(0.01, 0.3), length=st.floats(0.05, 2.0), m=st.floats(0.1, 10.0))
def test_solid_cylinder_inertia_analytic(od, length, m):
    part = tube("c", (0, -length / 2, 0), (0, length / 2, 0), od)
    mp = mesh_mass_properties(part.visual, m)
    r = od / 2
    i_axis = m * r * r / 2
    i_perp = m / 12 * (3 * r * r + length**2)
    np.testing.assert_allclose(np.diag(mp.inertia), [i_perp, i_axis, i_perp], rtol=0.01)
    assert abs(mp.inertia[0, 1]) < 1e-6 * i_perp


@SETTINGS
@given(
    name=st.sampled_from(["scaffold_tube", "plywood_sheet", "pipe_with_fitting"]),
    em=st.lists(
        st.tuples(st.floats(0.05, 0.5), st.tuples(*[st.floats(-0.3, 0.3)] * 3)),
        min_size=1,
        max_size=3,
    ),
)
def test_extra_masses_move_com_by_arithmetic(name, em):
    base = build_object(name, use_cache=False)
    extras = [make_extra_mass(m, p) for m, p in em]
    total = base.mass + sum(m for m, _ in em)
    b = build_object(name, mass=total, extra_masses=extras, use_cache=False)
    expect = (base.mass * base.com + sum(m * np.array(p) for m, p in em)) / total
    np.testing.assert_allclose(b.com, expect, atol=1e-9)

    # parallel axis: the inertia about the new CoM is the sum of the shifted parts
    def shifted(i, m, d):
        return i + m * (d @ d * np.eye(3) - np.outer(d, d))

    inertia = shifted(base.inertia, base.mass, base.com - expect)
    for m, p in em:
        inertia = inertia + shifted(np.zeros((3, 3)), m, np.array(p) - expect)
    np.testing.assert_allclose(b.inertia, inertia, rtol=1e-6, atol=1e-9)


def test_extra_mass_beyond_total_is_refused():
    with pytest.raises(ObjectError, match="extra masses"):
        build_object("scaffold_tube", mass=1.0, extra_masses=[make_extra_mass(2.0, (0, 0, 0))])


# ----------------------------------------------------------------- hulls


def _coverage_distance(hulls: list[trimesh.Trimesh], points: np.ndarray) -> np.ndarray:
    """Distance outside the union of convex hulls (0 inside), via half-space tests."""
    best = np.full(len(points), np.inf)
    for h in hulls:
        normals = h.face_normals
        offsets = np.einsum("ij,ij->i", normals, h.triangles[:, 0])
        d = points @ normals.T - offsets  # > 0 outside a face plane
        best = np.minimum(best, np.clip(d.max(axis=1), 0, None))
    return best


PARAM_STRATEGIES = {
    "scaffold_frame": st.fixed_dictionaries(
        {
            "scale": st.floats(0.3, 0.7),
            "ledgers": st.integers(2, 5),
            "diagonal": st.booleans(),
            "width": st.floats(0.9, 1.5),
        }
    ),
    "ladder": st.fixed_dictionaries({"rungs": st.integers(2, 12), "scale": st.floats(0.3, 0.6)}),
    "cross_brace": st.fixed_dictionaries(
        {"span": st.floats(1.2, 2.4), "scale": st.floats(0.3, 0.5)}
    ),
    "walk_board": st.fixed_dictionaries(
        {"width": st.floats(0.2, 0.6), "hook_drop": st.floats(0.03, 0.1)}
    ),
    "pipe_with_fitting": st.fixed_dictionaries(
        {"fitting": st.sampled_from(["valve", "flange"]), "length": st.floats(0.8, 2.5)}
    ),
    "scaffold_tube": st.fixed_dictionaries(
        {"length": st.floats(0.8, 3.0), "wall": st.floats(0.001, 0.02)}
    ),
    "plywood_sheet": st.fixed_dictionaries({"thickness": st.floats(0.006, 0.03)}),
}


@SETTINGS
@given(data=st.data())
@pytest.mark.parametrize("name", sorted(PARAM_STRATEGIES))
def test_hulls_cover_surface_and_match_volume(name, data):
    """Sampled surface points lie in the union of hulls (1e-6 m); the hulls' volume equals the
    filled-section envelope (catalog hulls are exact per-part hulls; 1e-6 relative) and is
    never below the true (hollow) mesh volume."""
    params = data.draw(PARAM_STRATEGIES[name])
    b = build_object(name, params=params, use_cache=False)
    pts, _ = trimesh.sample.sample_surface(b.visual_mesh, 3000, seed=1)
    assert _coverage_distance(b.hulls, pts).max() < 1e-6
    col = b.meta["collision"]
    assert abs(col["volume_error"]) < 1e-6
    assert col["hull_volume"] >= b.meta["visual"]["volume"] * (1 - 1e-6)


# ----------------------------------------------------------------- frames, MuJoCo


@pytest.mark.parametrize("name", catalog_names())
def test_default_build_is_g1_sized_with_carry_frame_grasps(name):
    b = build_object(name)
    assert 0.3 <= b.extents.max() <= 1.2
    assert 1.0 <= b.mass <= 5.0
    (pl, ql), (pr, qr) = b.grasp_frames["left"], b.grasp_frames["right"]
    np.testing.assert_allclose(np.linalg.norm(qr), 1, atol=1e-9)
    assert pl[1] > 0 > pr[1]
    assert 0.35 <= np.linalg.norm(pl - pr) <= 0.5
    np.testing.assert_allclose(np.linalg.norm(ql), 1, atol=1e-9)
    lo, hi = b.visual_mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-6)  # origin at the bbox centre
    for p in (pl, pr):  # grasps lie on (or inside) the object
        assert _coverage_distance(b.hulls, p[None])[0] < 0.005


def test_pipe_fitting_makes_an_eccentric_com():
    b = build_object("pipe_with_fitting")
    assert b.com[1] > 0.1 * b.extents[1]
    assert b.grasp_frames["left"][0][1] + b.grasp_frames["right"][0][1] > 0  # hands shifted


@pytest.mark.parametrize("name", catalog_names())
def test_compiles_and_drop_test_comes_to_rest(name):
    b = build_object(name)
    mujoco.MjModel.from_xml_path(str(b.mjcf_path))  # standalone MJCF compiles
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    rot = Rotation.from_euler("xyz", [0.3, 0.2, 0.1])
    x, y, z, w = rot.as_quat()
    lowest = rot.apply(b.visual_mesh.vertices)[:, 2].min()
    body = add_to_spec(spec, b, name="obj", pos=(0, 0, 0.1 - lowest), quat=(w, x, y, z))
    assert body.name == "obj"
    model = spec.compile()
    data = mujoco.MjData(model)
    max_pen = 0.0
    while data.time < 2.0:
        mujoco.mj_step(model, data)
        if data.ncon:
            max_pen = max(max_pen, -float(data.contact.dist[: data.ncon].min()))
        assert np.all(np.isfinite(data.qvel)) and np.abs(data.qvel).max() < 50
    final_pen = -float(data.contact.dist[: data.ncon].min()) if data.ncon else 0.0
    assert data.ncon > 0 and data.qpos[2] < 0.1 - lowest + 0.05  # it fell and touches
    assert final_pen < 0.002  # at rest: < 2 mm
    assert max_pen < 0.05  # during impact (MuJoCo's soft contact, default solref)
    # residual speed of every vertex (free joint: world linear, body-frame angular velocity)
    rmat = data.xmat[body.id].reshape(3, 3)
    omega = data.qvel[3:6]
    speeds = np.linalg.norm(
        data.qvel[:3] + np.cross(omega, b.visual_mesh.vertices) @ rmat.T, axis=1
    )
    assert speeds.max() < 0.02, speeds.max()
