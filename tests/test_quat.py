"""Quaternion helpers: conventions (w, x, y, z), Hamilton, active rotations."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from hanim_tools import quat

unit_q = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.array(v) / np.linalg.norm(v))


def test_conventions():
    q = quat.from_axis_angle([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quat.rotate(q, [1, 0, 0]), [0, 1, 0], atol=1e-15)  # active, right-handed
    a = quat.from_axis_angle([1, 0, 0], 0.3)
    b = quat.from_axis_angle([0, 1, 0], 0.5)
    v = np.array([0.2, -0.4, 0.9])
    # p ⊗ q applies q first.
    np.testing.assert_allclose(quat.rotate(quat.multiply(a, b), v), quat.rotate(a, quat.rotate(b, v)))


@given(unit_q, unit_q)
def test_matrix_and_multiply_agree(p, q):
    np.testing.assert_allclose(quat.to_matrix(quat.multiply(p, q)), quat.to_matrix(p) @ quat.to_matrix(q), atol=1e-12)
    back = quat.from_matrix(quat.to_matrix(q))
    assert quat.angle_between(back, q) < 1e-6


@given(unit_q)
def test_axis_angle_is_an_sfrotation(q):
    r = quat.to_axis_angle(q)
    assert abs(np.linalg.norm(r[:3]) - 1) < 1e-12 and 0 <= r[3] <= np.pi + 1e-12
    assert quat.angle_between(quat.from_axis_angle(r[:3], r[3]), q) < 1e-6
    assert quat.angle_between(quat.from_rotvec(quat.to_rotvec(q)), q) < 1e-6


def test_identity_sfrotation():
    np.testing.assert_array_equal(quat.to_axis_angle(quat.identity()), [0, 0, 1, 0])


def test_enu_from_x3d():
    # The default humanoid faces +Z, which is north; up is up; its left (+X) is west.
    q = quat.Q_ENU_FROM_X3D
    np.testing.assert_allclose(quat.rotate(q, [0, 0, 1]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(quat.rotate(q, [0, 1, 0]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(quat.rotate(q, [1, 0, 0]), [-1, 0, 0], atol=1e-15)
    r = quat.from_axis_angle([0.3, 0.2, 0.9], 1.1)
    assert quat.angle_between(quat.x3d_from_enu(quat.enu_from_x3d(r)), r) < 1e-7


def test_slerp_ends_and_middle():
    a = quat.identity()
    b = quat.from_axis_angle([0, 1, 0], 1.0)
    assert quat.angle_between(quat.slerp(a, b, 0.0), a) < 1e-7
    assert quat.angle_between(quat.slerp(a, b, 1.0), b) < 1e-7
    assert quat.angle_between(quat.slerp(a, b, 0.5), quat.from_axis_angle([0, 1, 0], 0.5)) < 1e-7


@given(st.lists(unit_q, min_size=1, max_size=8), st.lists(st.floats(-3, 3, allow_nan=False), min_size=3, max_size=3))
def test_every_conversion_agrees_with_scipy(qs, v):
    """quat.py is numpy alone (the conversion path must not import scipy); scipy's Rotation is the oracle."""
    from scipy.spatial.transform import Rotation

    q = np.array(qs)
    r = Rotation.from_quat(q, scalar_first=True)
    np.testing.assert_allclose(quat.rotate(q, v), r.apply(v), atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(q), r.as_matrix(), atol=1e-12)
    assert np.all(quat.angle_between(quat.from_rotvec(quat.to_rotvec(q)), q) < 1e-6)
    np.testing.assert_allclose(quat.from_rotvec(r.as_rotvec()), r.as_quat(scalar_first=True, canonical=True)
                               * np.sign(r.as_quat(scalar_first=True, canonical=True)[:, :1] + 1e-300), atol=1e-12)
    assert np.all(quat.angle_between(quat.from_matrix(r.as_matrix()), q) < 1e-7)
    small = np.array([[1e-10, -2e-10, 3e-11]])
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(small)), small, rtol=1e-6)


def test_continuous_keeps_each_rotation_and_picks_the_nearer_sign():
    """A turn sampled with random signs comes back one sign per step: each row is ± its input, and
    neighbours are in one hemisphere, per joint of a (T, J, 4) array and for a (T, 4) one."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 6.0, 200)
    turn = quat.from_axis_angle(np.broadcast_to([0.3, 1.0, -0.2], (200, 3)) / np.linalg.norm([0.3, 1.0, -0.2]), t)
    signs = rng.choice([-1.0, 1.0], size=(200, 2, 1))
    q = np.stack([turn, quat.conjugate(turn)], axis=1) * signs
    got = quat.continuous(q)
    assert np.allclose(np.abs(np.sum(got * q, axis=-1)), 1.0)  # the same rotations
    assert (np.sum(got[1:] * got[:-1], axis=-1) > 0).all()
    assert not (np.sum(q[1:] * q[:-1], axis=-1) > 0).all()  # the input was not
    one = quat.continuous(q[:, 0])
    assert np.array_equal(one, got[:, 0])
    assert np.array_equal(got[0], q[0])  # the first keeps its sign


def test_cross_and_norm_are_numpys_on_any_shape():
    rng = np.random.default_rng(11)
    a, b = rng.normal(size=(7, 5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(quat.cross(a, b), np.cross(a, b), rtol=0, atol=1e-12)
    np.testing.assert_allclose(quat.norm(a), np.linalg.norm(a, axis=-1), rtol=1e-15, atol=0)
    assert quat.cross([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]).tolist() == [0.0, 0.0, 1.0]
    q = rng.normal(size=(6, 4))  # not unit: to_matrix normalises
    r = quat.to_matrix(q)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    v = rng.normal(size=(6, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, v), quat.rotate(q, v), atol=1e-12)
