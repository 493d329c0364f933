"""The carrying policy's object descriptor against analytic figures of a box and a tube."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from learning.descriptor import DESCRIPTOR_NAMES, build_descriptor, describe_object
from learning.errors import LearningError
from objects import build_object


def test_box_held_off_centre_has_the_parallel_axis_inertia():
    m, a, b, c = 3.0, 0.1, 0.6, 0.2  # x, y, z sides (m)
    i_com = m / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    d = describe_object(extents=(a, b, c), mass=m, com=(0, 0, 0), inertia_com=i_com,
                        grasp_left=(0, 0.25, 0.1), grasp_right=(0, -0.15, 0.1))
    r = np.array([0.0, -0.05, -0.1])  # the CoM seen from the grasp midpoint
    np.testing.assert_allclose(d.com, r)
    assert d.hand_separation == pytest.approx(0.40)
    expected = i_com + m * (r @ r * np.eye(3) - np.outer(r, r))
    np.testing.assert_allclose(d.inertia, expected, atol=1e-12)
    assert d.inertia[1, 2] == pytest.approx(-m * 0.05 * 0.1)  # a product of inertia appears
    v = d.vector()
    assert v.shape == (len(DESCRIPTOR_NAMES),) and v.dtype == np.float32
    named = dict(zip(DESCRIPTOR_NAMES, v.tolist(), strict=True))
    assert named["mass"] == pytest.approx(3.0) and named["extent_y"] == pytest.approx(0.6)
    assert named["inertia_xx"] == pytest.approx(expected[0, 0], rel=1e-6)


def test_tube_build_matches_the_hollow_cylinder_formulas(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))
    b = build_object("scaffold_tube", params={"length": 1.2, "od": 0.06, "wall": 0.005})
    s = float(b.meta["params"].get("scale", 1.0))
    length, ro = 1.2 * s, 0.03 * s
    ri = ro - 0.005 * s
    for mass in (None, 4.0):
        d = build_descriptor(b, mass=mass)
        m = float(b.mass) if mass is None else mass
        axial = m / 2 * (ro**2 + ri**2)
        across = m / 12 * (3 * (ro**2 + ri**2) + length**2)
        # Grasps symmetric about the CoM: about the midpoint is about the CoM.
        np.testing.assert_allclose(d.com, 0.0, atol=1e-9)
        assert d.inertia[1, 1] == pytest.approx(axial, rel=0.03)
        assert d.inertia[0, 0] == pytest.approx(across, rel=0.01)
        assert d.inertia[2, 2] == pytest.approx(across, rel=0.01)
        assert d.extents[1] == pytest.approx(length, rel=1e-6)
        assert d.mass == pytest.approx(m)


def test_mesh_box_build_agrees_with_the_formula(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "box.obj"
    trimesh.creation.box((0.1, 0.6, 0.2)).export(path)
    grasps = {"left": {"pos": [0, 0.25, 0.1]}, "right": {"pos": [0, -0.15, 0.1]}}
    b = build_object(path, mass=3.0, grasps=grasps, out_dir=tmp_path / "b",
                     coacd={"mcts_iterations": 60, "mcts_nodes": 15})
    d = build_descriptor(b)
    ref = describe_object(extents=(0.1, 0.6, 0.2), mass=3.0, com=(0, 0, 0),
                          inertia_com=3.0 / 12 * np.diag([0.4, 0.05, 0.37]),
                          grasp_left=(0, 0.25, 0.1), grasp_right=(0, -0.15, 0.1))
    np.testing.assert_allclose(d.vector(), ref.vector(), rtol=1e-4, atol=1e-6)


def test_bad_figures_are_refused():
    with pytest.raises(LearningError, match="mass must be positive"):
        describe_object(extents=(1, 1, 1), mass=0.0, com=(0, 0, 0), inertia_com=np.eye(3),
                        grasp_left=(0, 0.2, 0), grasp_right=(0, -0.2, 0))
    with pytest.raises(LearningError, match="3x3"):
        describe_object(extents=(1, 1, 1), mass=1.0, com=(0, 0, 0), inertia_com=np.eye(2),
                        grasp_left=(0, 0.2, 0), grasp_right=(0, -0.2, 0))


def test_static_grip_load_of_a_tub_held_by_its_near_rim():
    from learning.descriptor import static_grip_load

    # Centre of mass 0.5 m ahead of the hands: each wrist holds m g 0.25.
    d = describe_object(extents=(1, 1, 0.5), mass=3.0, com=(0.5, 0, -0.2),
                        inertia_com=np.eye(3) * 0.1, grasp_left=(0, 0.2, 0),
                        grasp_right=(0, -0.2, 0))
    load = static_grip_load(d, force=100.0, torque=10.0)
    assert load.limited_by == "torque"
    assert load.torque_per_kg == pytest.approx(9.81 * 0.25)
    assert load.max_mass == pytest.approx(10.0 / (9.81 * 0.25))
    assert load.explain(3.0, force=100, torque=10) == ""
    assert "N m at each wrist" in load.explain(5.0, force=100, torque=10)
    # Centred below the hands: only the weight, split evenly, limits.
    d = describe_object(extents=(1, 1, 0.5), mass=3.0, com=(0, 0, -0.3),
                        inertia_com=np.eye(3) * 0.1, grasp_left=(0, 0.2, 0),
                        grasp_right=(0, -0.2, 0))
    load = static_grip_load(d, force=100.0, torque=10.0)
    assert load.limited_by == "force" and load.max_mass == pytest.approx(100 / (9.81 * 0.5))
    # Off to one side by a quarter of the separation: that hand takes 3/4.
    d = describe_object(extents=(1, 1, 0.5), mass=3.0, com=(0, 0.1, 0),
                        inertia_com=np.eye(3) * 0.1, grasp_left=(0, 0.2, 0),
                        grasp_right=(0, -0.2, 0))
    assert static_grip_load(d, force=100, torque=10).force_per_kg == pytest.approx(9.81 * 0.75)
