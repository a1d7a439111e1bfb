"""Estimators: one public function, streaming classes whose update() and update_batch() agree."""

from __future__ import annotations

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.marg import (
    QuestEstimator,
    QuestParams,
    VQFEstimator,
    estimate_orientation,
    make_estimator,
    sim,
)

from .conftest import SHARED


@pytest.fixture(scope="module")
def walk():
    return sim.simulate(sim.builtin_motion("walk"), duration=12.0)


def units(rec, j):
    return rec.calibration[j].apply(rec.counts[:, j])


@pytest.mark.parametrize("name, params", [("quest", None), ("quest", QuestParams(dip_deg=60.0)), ("vqf", None)])
def test_update_and_update_batch_agree(walk, name, params):
    g, a, m = units(walk, 3)
    batch = make_estimator(name, walk.rate_hz, params).update_batch(a, m, g)
    est = make_estimator(name, walk.rate_hz, params)
    single = np.array([est.update(a[i], m[i], g[i]) for i in range(len(a))])
    np.testing.assert_allclose(single, batch, atol=1e-12)
    # Batches in pieces carry the state across.
    est = make_estimator(name, walk.rate_hz, params)
    pieces = np.concatenate([est.update_batch(a[i:i + 97], m[i:i + 97], g[i:i + 97]) for i in range(0, len(a), 97)])
    np.testing.assert_allclose(pieces, batch, atol=1e-12)


def test_quest_still_within_a_degree():
    rec = sim.simulate(sim.builtin_motion("still"), duration=10.0)
    for j in range(15):
        g, a, m = units(rec, j)
        q = estimate_orientation(a, m, rate_hz=100, estimator="quest")
        err = np.degrees(quat.angle_between(q, rec.q_sensor[:, j]))[100:]
        assert np.sqrt(np.mean(err**2)) < 1.0


def test_gyro_aided_default_beats_quest_in_motion(walk):
    rms = {}
    for name in ("quest", "vqf"):
        errs = []
        for j in range(15):
            g, a, m = units(walk, j)
            q = estimate_orientation(a, m, g, rate_hz=100, estimator=name)
            e = np.degrees(quat.angle_between(q, walk.q_sensor[:, j]))[300:]
            errs.append(np.sqrt(np.mean(e**2)))
        rms[name] = np.mean(errs)
    assert rms["vqf"] < 5.0 < 15.0 < rms["quest"]
    assert estimate_orientation.__kwdefaults__["estimator"] == "vqf"


def test_errors_for_bad_input():
    with pytest.raises(ValueError, match="needs gyroscope"):
        estimate_orientation(np.ones((5, 3)), np.ones((5, 3)), rate_hz=100, estimator="vqf")
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_orientation(np.ones((5, 3)), np.ones((5, 3)), rate_hz=100, estimator="kalman")
    with pytest.raises(ValueError, match="same shape|one shape"):
        estimate_orientation(np.ones((5, 3)), np.ones((4, 3)), rate_hz=100, estimator="quest")


def test_broad_trials():
    h5py = pytest.importorskip("h5py")
    path = SHARED / "data" / "broad" / "02_undisturbed_slow_rotation_B.hdf5"
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    with h5py.File(path) as f:
        acc, gyr, mag = f["imu_acc"][:], f["imu_gyr"][:], f["imu_mag"][:]
        opt, move, rate = f["opt_quat"][:], f["movement"][:].astype(bool), float(f.attrs["sampling_rate"])
    ok = move & ~np.isnan(opt).any(axis=1)
    q = estimate_orientation(acc, mag, gyr, rate_hz=rate)
    e = quat.multiply(q[ok], quat.conjugate(opt[ok]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    assert np.sqrt(np.mean(total**2)) < 2.5
    assert isinstance(make_estimator("vqf", rate), VQFEstimator)
    assert isinstance(make_estimator("quest", rate), QuestEstimator)


@pytest.mark.parametrize("name", ["quest", "vqf"])
def test_sensor_bank_matches_one_estimator_per_sensor(walk, name):
    """One bank for all sensors gives what one estimator per sensor gives, in any arrival order."""
    from hanim_tools.marg.bank import SensorBank

    bank = SensorBank(walk.calibration, walk.rate_hz, estimator=name)
    n = 300
    got = np.zeros((n, 15, 4))
    rng = np.random.default_rng(0)
    for i in range(n):
        order = rng.permutation(15)
        # The sensors of one instant arrive in two groups, in random order.
        for part in (order[:7], order[7:]):
            got[i, part] = bank.update(part, walk.counts[i, part])
    for j in (0, 5, 11):
        g, a, m = units(walk, j)
        want = make_estimator(name, walk.rate_hz).update_batch(a[:n], m[:n], g[:n])
        np.testing.assert_allclose(quat.angle_between(got[:, j], want), 0, atol=1e-6)
