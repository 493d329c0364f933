"""Capture point, support polygon and critical mass on hand-built states."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.sim import stability as st


def test_capture_point_formula():
    c = np.array([0.1, 0.0, 0.981])
    v = np.array([0.5, -0.2, 0.0])
    xi = st.capture_point(c, v)
    np.testing.assert_allclose(xi, [0.1 + 0.5 / np.sqrt(10.0), -0.2 / np.sqrt(10.0)])


def test_signed_margin_square():
    sq = st._hull(np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]))
    assert st.signed_margin(np.array([0.5, 0.5]), sq) == pytest.approx(0.5)
    assert st.signed_margin(np.array([0.5, 0.1]), sq) == pytest.approx(0.1)
    assert st.signed_margin(np.array([1.5, 0.5]), sq) == pytest.approx(-0.5)
    assert st.signed_margin(np.array([2.0, 2.0]), sq) == pytest.approx(-np.sqrt(2))


def test_support_polygon_uses_feet_in_contact():
    pos = np.array([[0.0, 0.1, 0.04], [0.0, -0.1, 0.04]])
    quat = np.tile([1.0, 0, 0, 0], (2, 1))
    corners = st.foot_corners(pos, quat)
    both = st.support_polygon(corners, np.array([True, True]))
    left = st.support_polygon(corners, np.array([True, False]))
    assert st.signed_margin(np.array([0.0, 0.0]), both) > 0
    assert st.signed_margin(np.array([0.0, 0.0]), left) < 0
    # Left sole spans y 0.074..0.126.
    assert st.signed_margin(np.array([0.0, 0.1]), left) == pytest.approx(0.026)


def test_critical_mass_for_a_static_lever():
    # Robot CoM over the centre of a 0.2 m square; the object 0.5 m ahead at
    # the same height. ξ = c (static) leaves x = 0.1 when m·0.5 / (M + m) > 0.1.
    M = 35.0
    poly = st._hull(np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]))
    n = 3
    m = st.critical_mass(st.frame_critical_masses(
        robot_mass=M, robot_com=np.tile([0.0, 0, 0.7], (n, 1)), robot_com_vel=np.zeros((n, 3)),
        object_com=np.tile([0.5, 0, 0.7], (n, 1)), object_com_vel=np.zeros((n, 3)),
        polygons=[poly] * n, step=0.05,
    ), n)
    expect = 0.1 * M / 0.4  # = 8.75 kg
    assert m[0] == pytest.approx(expect, abs=0.06)
    assert m[1] == 1.0


def _random_feet(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 2, 3)) * 0.1
    pos[:, 1, 1] += 0.2
    q = rng.normal(size=(n, 2, 4))
    q[..., 0] += 3
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    contacts = rng.random((n, 2)) > 0.3
    return rng, st.foot_corners(pos, q), contacts


def test_all_frame_margins_match_one_frame_at_a_time():
    rng, corners, contacts = _random_feet(300)
    polys = [st.support_polygon(corners[i], contacts[i]) for i in range(300)]
    polys[5] = polys[5][:2]  # a degenerate polygon takes the one-frame path
    pts = rng.normal(size=(300, 2)) * 0.15
    one = np.array([st.signed_margin(p, poly) for p, poly in zip(pts, polys, strict=True)])
    both = st.margins(pts, polys)
    np.testing.assert_array_equal(both, one)
    assert (one > 0).any() and (one < 0).any()


def test_critical_mass_matches_a_frame_by_frame_search():
    rng, corners, _ = _random_feet(400, seed=1)
    polys = [st.support_polygon(c, np.array([True, True])) for c in corners]
    rc = rng.normal(size=(400, 3)) * 0.03 + [0.0, 0.1, 0.7]
    rv = rng.normal(size=(400, 3)) * 0.05
    oc = rng.normal(size=(400, 3)) * 0.1 + [0.4, 0.1, 0.9]
    ov = rng.normal(size=(400, 3)) * 0.2
    masses = np.arange(0.0, 30.05, 0.1)
    tips = []  # each balanced frame's first tipping mass
    for i, poly in enumerate(polys):
        c = st.combined_com(35.0, rc[i], masses, oc[i])
        cv = st.combined_com(35.0, rv[i], masses, ov[i])
        m = st.signed_margins(st.capture_point(c, cv), poly)
        if not m[0] >= 0:
            continue
        tips.append(float(masses[np.nonzero(m < 0)[0][0]]) if (m < 0).any() else np.inf)
    frames = dict(robot_mass=35.0, robot_com=rc, robot_com_vel=rv, object_com=oc,
                  object_com_vel=ov, polygons=polys)
    per_frame = st.frame_critical_masses(**frames)
    np.testing.assert_array_equal(per_frame, tips)
    assert 0 < len(tips) < 400 and np.isfinite(min(tips))
    ordered = sorted(tips)
    # The default: the mass that tips half the balanced frames.
    got, used = st.critical_mass(per_frame, 400)
    assert used == len(tips) / 400
    assert got == ordered[int(np.ceil(len(tips) / 2)) - 1]
    assert np.mean(np.array(tips) <= got) >= 0.5 > np.mean(np.array(tips) < got)
    # A share of one frame: the frame closest to tipping.
    assert st.critical_mass(per_frame, 400, share=1 / len(tips))[0] == ordered[0] < got
    with pytest.raises(ValueError, match="share"):
        st.critical_mass(per_frame, 400, share=0.0)


def test_recorded_static_polygons_are_both_soles_every_frame():
    # finish() shares a frame's contact polygon as its static one where both
    # feet (or neither) are down; every frame must still get both soles' hull.
    from types import SimpleNamespace

    from datagen.sim.recorder import EpisodeRecorder

    rng = np.random.default_rng(4)
    n = 40
    rec = EpisodeRecorder(n)
    for k in range(n):
        for f in range(2):
            q = np.array([1.0, 0, 0, rng.uniform(-0.3, 0.3)])
            rec.foot_poses[k, 7 * f:7 * f + 3] = [rng.uniform(-0.1, 0.1), 0.1 - 0.2 * f, 0.04]
            rec.foot_poses[k, 7 * f + 3:7 * f + 7] = q / np.linalg.norm(q)
    rec.contacts[:] = rng.integers(0, 2, (n, 2))
    rec.object_pose[:, 3] = rec.wrist_pose[:, :, 3] = rec.weld_rel[:, :, 3] = 1.0
    rec.robot_com[:, 2] = 0.7
    out = rec.finish(SimpleNamespace(robot_mass=35.0), SimpleNamespace(com=np.zeros(3)),
                     mass=2.0)
    assert {tuple(c) for c in rec.contacts} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    fp = rec.foot_poses.reshape(n, 2, 7)
    corners = st.foot_corners(fp[..., :3], fp[..., 3:])
    for k in range(n):
        np.testing.assert_array_equal(out["_static_polygons"][k],
                                      st.support_polygon(corners[k], np.array([True, True])))
        np.testing.assert_array_equal(out["_polygons"][k],
                                      st.support_polygon(corners[k], rec.contacts[k] > 0))
