"""Grasp synthesis on generated shapes and on the catalog: level palm pairs a hand can
wrap, centred on the centre of mass, in a carry pose clear of the body."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from test_objects_helpers import FAST_COACD

from objects import ObjectError, build_object, catalog_names
from objects.grasps import (
    END_OUT,
    HAND_SEPARATION_RANGE,
    LEG_FRONT,
    TORSO_FRONT,
    axis_rotations,
    carry_hands,
    grasp_candidates,
    section_points,
)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HAUL_CACHE_DIR", str(tmp_path / "cache"))


def _centred(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def _l_bracket() -> trimesh.Trimesh:
    long = trimesh.creation.box((0.05, 0.8, 0.05))
    short = trimesh.creation.box((0.05, 0.05, 0.6))
    short.apply_translation((0, 0.375, 0.3))
    return _centred(trimesh.util.concatenate([long, short]))


def test_axis_rotations_are_the_24_proper_ones():
    rots = axis_rotations()
    assert len(rots) == 24 and np.allclose(rots[0], np.eye(3))
    for r in rots:
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    flat = {tuple(r.ravel()) for r in rots}
    assert len(flat) == 24


def test_section_of_a_box_is_its_outline():
    box = trimesh.creation.box((0.3, 1.0, 0.1))
    pts = section_points(box, np.eye(3), 0.2)
    assert np.allclose(pts.min(axis=0), [-0.15, -0.05]) and np.allclose(pts.max(axis=0), [0.15, 0.05])
    # Turned so the box's x is lateral: the section is its y-z outline.
    rot = next(r for r in axis_rotations() if np.allclose(r[1], [1, 0, 0]))
    pts = section_points(box, rot, 0.1)
    assert np.isclose(np.ptp(pts[:, 0]) * np.ptp(pts[:, 1]), 1.0 * 0.1, rtol=1e-6)


def _check(cands, _unused):
    assert cands, "no candidate"
    for g in cands:
        lo, hi = HAND_SEPARATION_RANGE
        assert lo - 0.02 <= g.separation <= hi + 0.06
        assert abs(g.left[2] - g.right[2]) <= 0.03 and abs(g.left[0] - g.right[0]) <= 0.03
    return cands[0]


def test_bar_is_held_around_the_bar_centred_on_the_com():
    bar = trimesh.creation.cylinder(radius=0.02, height=1.5)  # along z: must be turned
    best = _check(grasp_candidates(bar, bar.center_mass)[0], None)
    assert best.kind == "bar"
    assert np.isclose(abs(best.rotation[1, 2]), 1.0)  # the bar's axis becomes lateral
    mid = (best.left + best.right) / 2
    np.testing.assert_allclose(mid, best.rotation @ bar.center_mass, atol=0.01)
    assert abs(best.left[0]) < 0.005 and abs(best.left[2]) < 0.005  # on the bar's axis


def test_panel_is_held_by_a_rim():
    panel = trimesh.creation.box((1.2, 0.6, 0.02))
    best = _check(grasp_candidates(panel, panel.center_mass)[0], None)
    assert best.kind in ("top-edge", "near-edge")
    pts = _centred(panel).vertices @ best.rotation.T
    if best.kind == "top-edge":
        assert np.isclose(best.left[2], pts[:, 2].max() - 0.02, atol=0.005)
    else:
        assert np.isclose(best.left[0], pts[:, 0].min() + 0.02, atol=0.005)


def test_l_bracket_pair_is_on_the_long_arm_near_the_com():
    m = _l_bracket()
    best = _check(grasp_candidates(m, m.center_mass)[0], None)
    assert best.kind == "bar"
    com = best.rotation @ m.center_mass
    mid = (best.left + best.right) / 2
    assert abs(mid[1] - com[1]) < 0.01


def test_off_centre_weight_moves_the_hands_to_the_com(tmp_path):
    pipe = trimesh.creation.cylinder(radius=0.03, height=1.6, sections=24)
    pipe.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    path = tmp_path / "pipe.obj"
    pipe.export(path)
    plain = build_object(path, mass=4.0, coacd=FAST_COACD, out_dir=tmp_path / "plain")
    weighted = build_object(path, mass=4.0, coacd=FAST_COACD, out_dir=tmp_path / "valve",
                            extra_masses=[{"mass": 2.0, "pos": (0.0, 0.6, 0.0), "name": "valve"}])
    for b in (plain, weighted):
        mid = (b.grasp_frames["left"][0] + b.grasp_frames["right"][0]) / 2
        assert abs(mid[1] - b.com[1]) < 0.01, (mid, b.com)
    assert weighted.com[1] > 0.2 and abs(plain.com[1]) < 0.01


def test_short_part_is_squeezed_between_its_end_faces():
    # 0.30 m long: shorter than the smallest hand separation, so only its end faces
    # can take the palms. The ends are offset in height; the palms share a line.
    body = trimesh.creation.box((0.10, 0.30, 0.06))
    lug = trimesh.creation.box((0.10, 0.04, 0.05))
    lug.apply_translation((0.0, 0.13, 0.05))
    part = _centred(trimesh.util.concatenate([body, lug]))
    cands, _ = grasp_candidates(part, part.center_mass)
    best = _check(cands, None)
    assert best.kind == "ends"
    pts = part.vertices @ best.rotation.T
    assert best.left[1] == pytest.approx(pts[:, 1].max() + END_OUT, abs=1e-6)
    assert best.right[1] == pytest.approx(pts[:, 1].min() - END_OUT, abs=1e-6)
    np.testing.assert_allclose(best.left[[0, 2]], best.right[[0, 2]], atol=1e-9)
    assert best.separation == pytest.approx(np.ptp(pts[:, 1]) + 2 * END_OUT, abs=1e-6)


def test_open_tub_is_held_by_its_near_rim():
    # A 0.9 x 0.6 x 0.4 m open-topped tub with 1-cm walls: one section cuts both the
    # near and the far rim; only the near one keeps the tub off the robot.
    t = 0.01
    parts = [trimesh.creation.box((0.9, 0.6, t))]
    parts[0].apply_translation((0, 0, -0.2 + t / 2))
    for (sx, sy), (x, y) in (((t, 0.6), (0.45 - t / 2, 0)), ((t, 0.6), (-0.45 + t / 2, 0)),
                             ((0.9, t), (0, 0.3 - t / 2)), ((0.9, t), (0, -0.3 + t / 2))):
        w = trimesh.creation.box((sx, sy, 0.4))
        w.apply_translation((x, y, 0))
        parts.append(w)
    tub = trimesh.util.concatenate(parts)
    cands, _ = grasp_candidates(tub, tub.center_mass)
    upright = [g for g in cands if np.allclose(g.rotation[2], [0, 0, 1])]
    assert upright, [g.kind for g in cands]
    g = upright[0]
    pts = tub.vertices @ g.rotation.T
    assert g.kind == "top-edge"
    assert g.left[2] == pytest.approx(pts[:, 2].max() - 0.02, abs=0.005)
    assert g.left[0] < pts[:, 0].min() + 0.03  # the near wall, not the far one
    assert g.hands[0] - (g.left[0] - pts[:, 0].min()) >= LEG_FRONT - 1e-6


def test_catalog_kinds_give_level_centred_candidates():
    for name in catalog_names():
        b = build_object(name)
        cands, rejected = grasp_candidates(b.visual_mesh, np.asarray(b.com))
        best = _check(cands, None)
        com = best.rotation @ np.asarray(b.com)
        mid = (best.left + best.right) / 2
        assert abs(mid[1] - com[1]) < 0.03, name
        pose = b.meta["carry_pose"]
        assert pose["source"] == "extents" and pose["hands"] is not None, name


def test_carry_hands_keeps_the_object_off_the_body_and_floor():
    # A 1.2 m frame hanging 0.9 m below its hands, reaching 0.25 m back toward the robot.
    pts = np.array([[-0.25, 0, 0.0], [0.05, 0, -0.9], [0.0, 0.6, 0.3]])
    hands, why = carry_hands(pts, np.zeros(3))
    assert why == ""
    world = pts + hands
    assert world[:, 2].min() >= 0.1 - 1e-9
    assert np.all(world[world[:, 2] > 0.7, 0] >= TORSO_FRONT - 1e-9)
    assert np.all(world[world[:, 2] <= 0.7, 0] >= LEG_FRONT - 1e-9)
    hands, why = carry_hands(np.array([[0, 0, -1.5]]), np.zeros(3))
    assert hands is None and "below the hands" in why


def test_mesh_without_any_grasp_is_one_clear_error(tmp_path):
    path = tmp_path / "pebble.obj"
    trimesh.creation.icosphere(radius=0.08).export(path)
    with pytest.raises(ObjectError, match="offers no bimanual grasp.*too narrow"):
        build_object(path, mass=1.0, coacd=FAST_COACD, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_grasp_choice_out_of_range_lists_the_valid_ones(tmp_path):
    path = tmp_path / "bar.obj"
    trimesh.creation.box((0.04, 0.8, 0.05)).export(path)
    with pytest.raises(ObjectError, match=r"valid choices are 0\.\.\d+"):
        build_object(path, mass=1.0, coacd=FAST_COACD, out_dir=tmp_path / "o", grasp_choice=99)


def test_rotate_turns_the_mesh_before_planning(tmp_path):
    path = tmp_path / "bar.obj"
    trimesh.creation.box((0.04, 0.8, 0.05)).export(path)
    b = build_object(path, mass=1.0, coacd=FAST_COACD, out_dir=tmp_path / "b",
                     rotate=(0.0, 0.0, 90.0))  # the bar now lies along x; planning turns it back
    assert b.meta["grasp_plan"]["chosen"]["orientation"] != "carry x=+x y=+y z=+z"
    assert np.ptp(b.visual_mesh.vertices[:, 1]) == pytest.approx(0.8, abs=1e-6)
