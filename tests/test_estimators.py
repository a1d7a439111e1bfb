"""Estimators: one public function, streaming classes whose update() and update_batch() agree."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hanim_tools import quat
from hanim_tools.marg import (
    QuestEstimator,
    QuestParams,
    VQFEstimator,
    estimate_orientation,
    make_estimator,
    sim,
)
from hanim_tools.marg.estimators import valid_samples

from .helpers import SHARED


@pytest.fixture(scope="module")
def walk():
    return sim.simulate(sim.builtin_motion("walk"), duration=12.0)


def units(rec, j):
    return rec.calibration[j].apply(rec.counts[:, j])


@pytest.mark.parametrize("name, params", [("quest", None), ("quest", QuestParams(dip_deg=60.0)), ("vqf", None)])
def test_update_and_update_batch_agree(walk, name, params):
    g, a, m = units(walk, 3)
    batch = make_estimator(name, walk.rate_hz, params).update_batch(g, a, m)
    est = make_estimator(name, walk.rate_hz, params)
    single = np.array([est.update(g[i], a[i], m[i]) for i in range(len(a))])
    np.testing.assert_allclose(single, batch, atol=1e-12)
    # Batches in pieces carry the state across.
    est = make_estimator(name, walk.rate_hz, params)
    pieces = np.concatenate([est.update_batch(g[i:i + 97], a[i:i + 97], m[i:i + 97]) for i in range(0, len(a), 97)])
    np.testing.assert_allclose(pieces, batch, atol=1e-12)


@pytest.mark.parametrize("name", ["quest", "vqf"])
def test_one_filter_over_many_sensors_and_its_state(walk, name):
    """A filter over a leading sensor axis equals one filter per sensor; its state saves, restores, resets."""
    n = 400
    g, a, m = (np.stack([units(walk, j)[k][:n] for j in range(15)], axis=1) for k in range(3))
    many = make_estimator(name, walk.rate_hz, n=15).update_batch(g, a, m)
    for j in (0, 7, 14):
        one = make_estimator(name, walk.rate_hz).update_batch(g[:, j], a[:, j], m[:, j])
        np.testing.assert_allclose(many[:, j], one, atol=1e-12)
    est = make_estimator(name, walk.rate_hz, n=15)
    est.update_batch(g[:200], a[:200], m[:200])
    saved = est.get_state()
    rest = est.update_batch(g[200:], a[200:], m[200:])
    est.set_state(saved)
    np.testing.assert_allclose(est.update_batch(g[200:], a[200:], m[200:]), rest, atol=1e-12)
    np.testing.assert_allclose(rest, many[200:], atol=1e-12)
    est.reset([3])
    np.testing.assert_array_equal(est.quat[3], [1, 0, 0, 0])
    fresh = make_estimator(name, walk.rate_hz).update_batch(g[:50, 3], a[:50, 3], m[:50, 3])
    np.testing.assert_allclose(est.update_batch(g[:50], a[:50], m[:50])[:, 3], fresh, atol=1e-12)


def test_quest_still_within_a_degree():
    rec = sim.simulate(sim.builtin_motion("still"), duration=10.0)
    for j in range(15):
        g, a, m = units(rec, j)
        q = estimate_orientation(None, a, m, rate_hz=100, estimator="quest")
        err = np.degrees(quat.angle_between(q, rec.q_sensor[:, j]))[100:]
        assert np.sqrt(np.mean(err**2)) < 1.0


def test_gyro_aided_default_beats_quest_in_motion(walk):
    rms = {}
    for name in ("quest", "vqf"):
        errs = []
        for j in range(15):
            g, a, m = units(walk, j)
            q = estimate_orientation(g, a, m, rate_hz=100, estimator=name)
            e = np.degrees(quat.angle_between(q, walk.q_sensor[:, j]))[300:]
            errs.append(np.sqrt(np.mean(e**2)))
        rms[name] = np.mean(errs)
    assert rms["vqf"] < 5.0 < 15.0 < rms["quest"]
    assert estimate_orientation.__kwdefaults__["estimator"] == "vqf"


def test_errors_for_bad_input():
    with pytest.raises(ValueError, match="needs gyroscope"):
        estimate_orientation(None, np.ones((5, 3)), np.ones((5, 3)), rate_hz=100, estimator="vqf")
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_orientation(np.ones((5, 3)), np.ones((5, 3)), np.ones((5, 3)), rate_hz=100, estimator="kalman")
    with pytest.raises(ValueError, match="same shape|one shape"):
        estimate_orientation(None, np.ones((5, 3)), np.ones((4, 3)), rate_hz=100, estimator="quest")


def test_broad_trials():
    h5py = pytest.importorskip("h5py")
    path = SHARED / "data" / "broad" / "02_undisturbed_slow_rotation_B.hdf5"
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    with h5py.File(path) as f:
        acc, gyr, mag = f["imu_acc"][:], f["imu_gyr"][:], f["imu_mag"][:]
        opt, move, rate = f["opt_quat"][:], f["movement"][:].astype(bool), float(f.attrs["sampling_rate"])
    ok = move & ~np.isnan(opt).any(axis=1)
    q = estimate_orientation(gyr, acc, mag, rate_hz=rate)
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
        want = make_estimator(name, walk.rate_hz).update_batch(g[:n], a[:n], m[:n])
        np.testing.assert_allclose(quat.angle_between(got[:, j], want), 0, atol=1e-6)


_vec = st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1e-9, 1e300])),
                min_size=3, max_size=3)


@pytest.mark.parametrize("name", ["quest", "vqf"])
@settings(max_examples=60, deadline=None)
@given(samples=st.lists(st.tuples(_vec, _vec, _vec), min_size=1, max_size=12))
def test_no_sample_can_break_an_estimator(walk, name, samples):
    """Random values (NaN, inf, zero, huge) between good samples: the state never takes them, the
    estimate stays finite and unit, and good samples afterwards give what they give without them."""
    g, a, m = units(walk, 2)
    est = make_estimator(name, walk.rate_hz)
    clean = make_estimator(name, walk.rate_hz)
    for i in range(30):
        q = est.update(g[i], a[i], m[i])
        clean.update(g[i], a[i], m[i])
    for gg, aa, mm in samples:
        with np.errstate(all="ignore"):
            ok = bool(valid_samples(np.array(gg), np.array(aa), np.array(mm)))
        out = est.update(np.array(gg), np.array(aa), np.array(mm))
        assert np.isfinite(out).all() and abs(np.linalg.norm(out) - 1) < 1e-6
        if ok:
            clean.update(np.array(gg), np.array(aa), np.array(mm))
    for i in range(30, 60):
        np.testing.assert_allclose(est.update(g[i], a[i], m[i]), clean.update(g[i], a[i], m[i]), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(counts=st.lists(st.lists(st.integers(0, 4095), min_size=9, max_size=9), min_size=15, max_size=15))
def test_the_bank_survives_any_counts(walk, counts):
    """Any raw counts (a zero accelerometer and field among them) into the QUEST bank: finite unit
    quaternions out, degenerate sensors flagged, and the next good sample is taken normally."""
    from hanim_tools.marg.bank import SensorBank

    bank = SensorBank(walk.calibration, walk.rate_hz, estimator="quest")
    bank.update(range(15), walk.counts[0])
    q = bank.update(range(15), np.array(counts))
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    q2 = bank.update(range(15), walk.counts[1])
    assert np.isfinite(q2).all() and not bank.invalid.any()


def test_a_zero_sample_never_enters_quest_state(walk):
    """The finding: one sample with zero accelerometer and magnetometer made QUEST's dip NaN forever."""
    from hanim_tools.marg.bank import SensorBank

    cal = None  # nominal, as in the finding: mid-scale counts (2048) read exactly zero
    bank = SensorBank(cal, walk.rate_hz, estimator="quest")
    for i in range(20):
        bank.update(range(15), walk.counts[i])
    zero = walk.counts[20].copy()
    zero[4, 3:9] = 2048  # acc and mag read exactly zero
    q = bank.update(range(15), zero)
    assert bank.invalid[4] and bank.rejected[4] == 1 and np.isfinite(q).all()
    for i in range(21, 40):
        q = bank.update(range(15), walk.counts[i])
    assert np.isfinite(q).all() and not bank.invalid.any()
    want = SensorBank(cal, walk.rate_hz, estimator="quest")  # the same samples without the zero one
    others = [j for j in range(15) if j != 4]
    for i in range(40):
        w = want.update(others, walk.counts[i, others]) if i == 20 else want.update(range(15), walk.counts[i])
    np.testing.assert_allclose(q, w, atol=1e-9)
