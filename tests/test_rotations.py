"""The rotation toolkit against scipy's Rotation and MuJoCo's mju_* on random
rotations, batched and single, and the Figure-2 angles on a known pose."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from datagen.sim import rotations as rot
from datagen.sim.figure2 import object_angles

N = 300


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def _same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-12) -> None:
    """q and −q are one rotation: compare up to each row's sign."""
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, sign * b, atol=atol)


@pytest.fixture
def q() -> np.ndarray:
    return _unit(np.random.default_rng(0), N)


@pytest.fixture
def q2() -> np.ndarray:
    return _unit(np.random.default_rng(1), N)


@pytest.fixture
def v() -> np.ndarray:
    return np.random.default_rng(2).normal(size=(N, 3))


def test_quat_mul_matches_mujoco_and_scipy(q, q2):
    got = rot.quat_mul(q, q2)
    for i in range(N):
        want = np.empty(4)
        mujoco.mju_mulQuat(want, q[i], q2[i])
        np.testing.assert_array_equal(got[i], want)  # batch and MuJoCo: the same bits
        np.testing.assert_array_equal(rot.quat_mul(q[i], q2[i]), want)
    _same_rotation(got, _wxyz(_scipy(q) * _scipy(q2)))


def test_quat_mul_broadcasts_over_leading_axes(q, q2):
    a, b = q.reshape(10, 30, 4), q2.reshape(10, 30, 4)
    np.testing.assert_array_equal(rot.quat_mul(a, b), rot.quat_mul(q, q2).reshape(10, 30, 4))
    one = rot.quat_mul(a, q2[0])
    assert one.shape == (10, 30, 4)
    np.testing.assert_array_equal(one[3, 4], rot.quat_mul(a[3, 4], q2[0]))


def test_quat_conj_is_the_inverse(q):
    ident = rot.quat_mul(q, rot.quat_conj(q))
    np.testing.assert_allclose(ident, np.broadcast_to([1.0, 0, 0, 0], ident.shape), atol=1e-15)
    _same_rotation(rot.quat_conj(q), _wxyz(_scipy(q).inv()))
    before = q.copy()
    rot.quat_conj(q)
    np.testing.assert_array_equal(q, before)  # a copy, not in place


def test_quat_rotate_matches_mujoco_and_scipy(q, v):
    got = rot.quat_rotate(q, v)
    np.testing.assert_allclose(got, _scipy(q).apply(v), atol=1e-12)
    for i in range(N):
        want = np.empty(3)
        mujoco.mju_rotVecQuat(want, v[i], q[i])
        np.testing.assert_array_equal(rot.quat_rotate(q[i], v[i]), want)
        np.testing.assert_allclose(got[i], want, atol=1e-12)
    np.testing.assert_allclose(rot.quat_rotate_inverse(q, v), _scipy(q).inv().apply(v),
                               atol=1e-12)
    np.testing.assert_allclose(rot.quat_rotate_inverse(q, got), v, atol=1e-12)


def test_quat_rotate_broadcasts(q, v):
    got = rot.quat_rotate(q.reshape(3, 100, 4), v[0])  # one vector, many rotations
    assert got.shape == (3, 100, 3)
    np.testing.assert_allclose(got.reshape(N, 3), _scipy(q).apply(v[0]), atol=1e-12)


def test_quat_to_mat_matches_mujoco_and_scipy(q):
    got = rot.quat_to_mat(q)
    np.testing.assert_allclose(got, _scipy(q).as_matrix(), atol=1e-12)
    for i in range(0, N, 7):
        want = np.empty(9)
        mujoco.mju_quat2Mat(want, q[i])
        np.testing.assert_allclose(got[i], want.reshape(3, 3), atol=1e-12)
    # Not unit: normalized first.
    np.testing.assert_allclose(rot.quat_to_mat(3.0 * q), got, atol=1e-12)
    assert rot.quat_to_mat(q.reshape(6, 50, 4)).shape == (6, 50, 3, 3)


def _half_turns() -> np.ndarray:
    """180° turns about x, y, z and a diagonal: mat_to_quat's x, y, z branches."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return Rotation.from_rotvec(np.pi * axes).as_matrix()


def test_mat_to_quat_matches_mujoco_and_scipy(q):
    m = np.concatenate([_scipy(q).as_matrix(), _half_turns(), np.eye(3)[None]])
    got = rot.mat_to_quat(m)
    assert got.shape == (len(m), 4)
    assert np.all(got[:, 0] >= 0)  # the w >= 0 hemisphere
    _same_rotation(got, _wxyz(Rotation.from_matrix(m)))
    np.testing.assert_allclose(rot.quat_to_mat(got), m, atol=1e-12)
    for i in range(len(m)):
        want = np.empty(4)
        mujoco.mju_mat2Quat(want, m[i].reshape(9))
        single = rot.mat_to_quat(m[i])
        assert single[0] >= 0
        _same_rotation(single, want)
        _same_rotation(got[i], single)
    # Each of Shepperd's four branches is exercised by these rows.
    r = m.reshape(-1, 9)
    tr = r[:, 0] + r[:, 4] + r[:, 8]
    assert (tr > 0).any() and (tr <= 0).sum() >= 3
    assert rot.mat_to_quat(m[:300].reshape(3, 100, 3, 3)).shape == (3, 100, 4)
    assert rot.mat_to_quat(np.zeros((0, 3, 3))).shape == (0, 4)


def test_euler_angles_match_scipy(q):
    # scipy's extrinsic "xyz" is R = Rz(yaw) · Ry(pitch) · Rx(roll).
    want = _scipy(q).as_euler("xyz")
    keep = np.abs(want[:, 1]) < np.radians(85)  # away from gimbal lock
    got = rot.quat_to_euler_xyz(q)
    np.testing.assert_allclose(got[keep], want[keep], atol=1e-9)
    np.testing.assert_allclose(rot.yaw_of(q[keep]), want[keep, 2], atol=1e-9)
    back = rot.euler_xyz_to_quat(want)
    _same_rotation(back, q)
    _same_rotation(back, _wxyz(Rotation.from_euler("xyz", want)))
    np.testing.assert_allclose(rot.quat_to_euler_xyz(back)[keep], want[keep], atol=1e-9)
    single = rot.euler_xyz_to_quat(want[5])
    np.testing.assert_allclose(single, back[5], atol=1e-15)
    # One quaternion takes the scalar path; it agrees with the batched one.
    np.testing.assert_allclose([rot.yaw_of(r) for r in q[:50]], rot.yaw_of(q[:50]), atol=1e-15)


def test_yaw_quat_and_heading_quat(q):
    yaw = np.random.default_rng(3).uniform(-np.pi, np.pi, N)
    _same_rotation(rot.yaw_quat(yaw), _wxyz(Rotation.from_euler("z", yaw[:, None])))
    assert rot.yaw_quat(0.3).shape == (4,)
    h = rot.heading_quat(q)
    np.testing.assert_allclose(h[:, 1:3], 0.0)
    np.testing.assert_allclose(rot.yaw_of(h), rot.yaw_of(q), atol=1e-12)
    # What is left after the heading is pitch and roll only: no yaw.
    rest = rot.quat_to_euler_xyz(rot.quat_mul(rot.quat_conj(h), q))
    np.testing.assert_allclose(rest[:, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(rest[:, :2], rot.quat_to_euler_xyz(q)[:, :2], atol=1e-9)


def test_angles_match_scipy_magnitudes(q, q2):
    want = (_scipy(q).inv() * _scipy(q2)).magnitude()
    np.testing.assert_allclose(rot.quat_geodesic(q, q2), want, atol=1e-7)
    np.testing.assert_allclose(rot.quat_angle(q), _scipy(q).magnitude(), atol=1e-7)
    # q and −q: one orientation.
    np.testing.assert_allclose(rot.quat_geodesic(q, -q), 0.0, atol=1e-7)


def test_quat_to_rotvec_matches_scipy_down_to_tiny_angles(q):
    np.testing.assert_allclose(rot.quat_to_rotvec(q), _scipy(q).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(rot.quat_to_rotvec(-q), _scipy(q).as_rotvec(), atol=1e-12)
    small = np.random.default_rng(4).normal(size=(N, 3)) * 1e-9
    qs = _wxyz(Rotation.from_rotvec(small))
    np.testing.assert_allclose(rot.quat_to_rotvec(qs), small, rtol=1e-9, atol=1e-22)
    np.testing.assert_array_equal(rot.quat_to_rotvec(np.array([1.0, 0, 0, 0])), np.zeros(3))


def test_tilt_and_rot6d(q):
    m = _scipy(q).as_matrix()
    np.testing.assert_allclose(rot.tilt_of(q), np.arccos(np.clip(m[:, 2, 2], -1, 1)),
                               atol=1e-7)
    assert rot.tilt_of(rot.yaw_quat(1.2)) == pytest.approx(0.0)
    six = rot.rot6d(q.reshape(30, 10, 4))
    assert six.shape == (30, 10, 6)
    np.testing.assert_allclose(six.reshape(N, 3, 2), m[:, :, :2], atol=1e-12)


def test_wrap_angle():
    a = np.random.default_rng(5).uniform(-20, 20, N)
    w = rot.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert rot.wrap_angle(np.pi) == pytest.approx(-np.pi)


def test_quat_slerp_matches_scipy_on_the_short_path(q, q2):
    t = np.random.default_rng(6).uniform(0, 1, N)
    got = rot.quat_slerp(q, q2, t)
    for i in range(0, N, 10):
        want = Slerp([0.0, 1.0], _scipy(np.stack([q[i], q2[i]])))([t[i]])
        _same_rotation(got[i], _wxyz(want)[0], atol=1e-9)
    # The far hemisphere's twin gives the same rotation.
    _same_rotation(rot.quat_slerp(q, -q2, t), got, atol=1e-12)
    _same_rotation(rot.quat_slerp(q, q2, 0.0), q)
    _same_rotation(rot.quat_slerp(q, q2, 1.0), q2)


def test_figure2_angles_of_a_known_pose():
    """Object yawed 30° from a robot heading 90°, pitched 10°: (0°, 10°, 30°),
    whatever the pelvis's own sway (roll 5°, pitch −7°)."""
    d = np.radians
    pelvis = rot.euler_xyz_to_quat(d([5.0, -7.0, 90.0]))
    obj = rot.euler_xyz_to_quat(d([0.0, 10.0, 120.0]))
    np.testing.assert_allclose(np.degrees(object_angles(pelvis, obj)), [0.0, 10.0, 30.0],
                               atol=1e-9)
    # Batched over time, with the heading turning and the object turning with it.
    headings = np.array([90.0, 0.0, -135.0, 179.0])
    pelvis = rot.euler_xyz_to_quat(d(np.stack([np.full(4, 5.0), np.full(4, -7.0), headings], 1)))
    obj = rot.euler_xyz_to_quat(d(np.stack([np.zeros(4), np.full(4, 10.0), headings + 30], 1)))
    np.testing.assert_allclose(np.degrees(object_angles(pelvis, obj)),
                               np.tile([0.0, 10.0, 30.0], (4, 1)), atol=1e-9)
    # Against the full pelvis orientation the same pose reads differently.
    full = rot.quat_to_euler_xyz(rot.quat_mul(rot.quat_conj(pelvis), obj))
    assert np.abs(np.degrees(full[:, 1]) - 10.0).max() > 3.0
