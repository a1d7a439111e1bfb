"""QUEST: exact on noise-free vectors (180° included) and in agreement with ahrs."""

from __future__ import annotations

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.marg.quest import quest, reference_vectors


def observe(q, dip=np.deg2rad(60.0)):
    ra, rm = reference_vectors(dip)
    return quat.rotate(quat.conjugate(q), ra) * 9.81, quat.rotate(quat.conjugate(q), rm) * 48.0


def test_reference_vectors_are_enu():
    up, field = reference_vectors(np.deg2rad(60))
    np.testing.assert_array_equal(up, [0, 0, 1])
    np.testing.assert_allclose(field, [0, 0.5, -np.sqrt(3) / 2])  # north and down


def test_exact_on_random_noise_free_vectors():
    q = quat.normalize(np.random.default_rng(1).normal(size=(20000, 4)))
    acc, mag = observe(q)
    est = quest(acc, mag)
    assert est.shape == (20000, 4)
    assert np.degrees(quat.angle_between(est, q)).max() < 1e-5
    assert np.all(est[:, 0] >= 0)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0.6, 0.8), (0.6, 0, 0.8),
                                  (0.48, 0.6, 0.64), (0.0, -0.6, 0.8)])
@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-7, np.pi - 1e-3, np.pi - 0.05])
def test_exact_at_and_near_180_degrees(axis, angle):
    q = quat.from_axis_angle(np.array(axis, dtype=float), angle)
    acc, mag = observe(q)
    est = quest(acc, mag)
    assert np.degrees(quat.angle_between(est, q)) < 1e-5


def test_single_sample_and_weights_and_dip():
    q = quat.from_axis_angle([0.2, 0.9, 0.1], 0.7)
    acc, mag = observe(q, dip=np.deg2rad(70))
    assert quest(acc, mag, dip_rad=np.deg2rad(70), weights=(0.9, 0.1)).shape == (4,)
    assert quat.angle_between(quest(acc, mag, dip_rad=np.deg2rad(70), weights=(0.9, 0.1)), q) < 1e-7
    # With a wrong dip the two vectors disagree; the heavier weight wins the tilt.
    tilt_err = []
    for w in ((0.99, 0.01), (0.01, 0.99)):
        est = quest(acc, mag, dip_rad=np.deg2rad(50), weights=w)
        tilt_err.append(np.degrees(np.arccos(np.clip(quat.rotate(est, acc / 9.81)[2], -1, 1))))
    assert tilt_err[0] < 0.5 < tilt_err[1]


def test_agrees_with_ahrs_within_a_microradian():
    """ahrs.filters.QUEST, with its conventions stated and converted.

    ahrs takes (acc, mag) like ours, builds B = sum a_i b_i r_i^T with the
    gravity reference (0, 0, 1) and returns scalar-first quaternions (gamma, X),
    which are Hamilton sensor-to-earth orientations, as ours. Its default
    magnetic reference (cos dip, 0, sin dip) points up and along x, which is
    not consistent with an up gravity reference in ENU, so the ENU field
    (0, cos dip, -sin dip) is passed explicitly.
    """
    ahrs = pytest.importorskip("ahrs.filters")
    rng = np.random.default_rng(7)
    q = quat.normalize(rng.normal(size=(300, 4)))
    acc, mag = observe(q)
    acc = acc + rng.normal(0, 0.05, acc.shape)  # noisy, so the two vectors are not consistent
    mag = mag + rng.normal(0, 0.5, mag.shape)
    _, rm = reference_vectors(np.deg2rad(60))
    theirs = ahrs.QUEST(acc=acc, mag=mag, magnetic_dip=rm.copy(), weights=np.array([0.7, 0.3])).Q
    ours = quest(acc, mag, weights=(0.7, 0.3))
    assert quat.angle_between(ours, theirs).max() < 1e-6
