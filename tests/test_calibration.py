"""Calibration: fitted from simulated data with known errors, recovered within stated tolerances."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hanim_tools.cli import calibrate as calibrate_cli
from hanim_tools.cli import sim as sim_cli
from hanim_tools.errors import CalibrationError
from hanim_tools.marg import sim
from hanim_tools.marg.calibration import Calibration, dumps, fit_ellipsoid, fit_sensor, loads


@pytest.fixture(scope="module")
def recording():
    return sim.simulate(sim.builtin_motion("calibration"), model=sim.SensorModel(seed=3))


def test_fit_recovers_the_simulated_errors(recording):
    """Tolerances: bias within 1.5 counts; accelerometer matrix within 1%, magnetometer within 0.2%."""
    for j in range(15):
        fit = fit_sensor(recording.counts[:, j], recording.rate_hz, field_ut=sim.FIELD_UT)
        true = recording.calibration[j]
        for kind, tol in (("acc", 0.01), ("mag", 0.002)):
            f, t = getattr(fit, kind), getattr(true, kind)
            assert np.abs(f.bias - t.bias).max() < 1.5, (j, kind)
            rel = np.abs(f.matrix - t.matrix).max() / np.abs(t.matrix).max()
            assert rel < tol, (j, kind, rel)
        # The gyro bias from the still start includes the simulated extra drift (0.01 rad/s ~ 0.6 count).
        assert np.abs(fit.gyr.bias - true.gyr.bias).max() < 1.5
        # Calibrated still accelerometer reads gravity within 0.5%.
        g, a, _ = fit.apply(recording.counts[:150, j])
        assert abs(np.linalg.norm(a, axis=1).mean() - 9.80665) < 0.05


def test_ellipsoid_fit_exact_on_noise_free_points():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    M_true = np.array([[0.02, 0.001, 0.0], [0.001, 0.021, 0.0005], [0.0, 0.0005, 0.019]])
    b_true = np.array([2040.0, 2061.0, 2030.0])
    counts = (9.8 * d) @ np.linalg.inv(M_true).T + b_true
    tri = fit_ellipsoid(counts, 9.8)
    np.testing.assert_allclose(tri.bias, b_true, atol=1e-6)
    np.testing.assert_allclose(tri.matrix, M_true, rtol=1e-8, atol=1e-14)


def test_fit_needs_spread_orientations():
    flat = np.tile([2048.0, 2048.0, 2100.0], (100, 1)) + np.random.default_rng(1).normal(0, 1, (100, 3))
    with pytest.raises(CalibrationError):
        fit_ellipsoid(flat, 9.8)
    with pytest.raises(CalibrationError, match="at least 9"):
        fit_ellipsoid(np.zeros((3, 3)), 9.8)


def test_file_round_trip_and_defaults(recording):
    cal = Calibration({2: recording.calibration[2], 7: recording.calibration[7]}, created="2026-12-13T00:00:00+00:00")
    text = dumps(cal)
    data = json.loads(text)
    assert data["units"]["acc"] == "m/s^2" and data["units"]["mag"] == "uT" and data["units"]["gyr"] == "rad/s"
    assert data["created"] == "2026-12-13T00:00:00+00:00" and set(data["sensors"]) == {"2", "7"}
    back = loads(text)
    np.testing.assert_array_equal(back[7].acc.matrix, cal[7].acc.matrix)
    assert back[5] is not None and back[5].acc.matrix[0, 0] > 0  # nominal for sensors not in the file


@pytest.mark.parametrize("text, message", [
    ("not json", "not JSON"),
    ('{"format": "other"}', "not a hanim-tools calibration file"),
    ('{"format": "hanim-tools calibration", "version": 2}', "unsupported version"),
    ('{"format": "hanim-tools calibration", "version": 1, "units": {"gyr": "deg/s", "acc": "m/s^2", "mag": "uT"},'
     ' "sensors": {}}', "gyr must be in rad/s"),
    ('{"format": "hanim-tools calibration", "version": 1, "units": {"gyr": "rad/s", "acc": "m/s^2", "mag": "uT"},'
     ' "sensors": {"x": {}}}', "sensor id 'x' is not a number"),
    ('{"format": "hanim-tools calibration", "version": 1, "units": {"gyr": "rad/s", "acc": "m/s^2", "mag": "uT"},'
     ' "sensors": {"1": {"acc": {"bias": [1, 2], "matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}}}}', "sensor 1 acc"),
])
def test_bad_files_are_clear_errors(text, message):
    with pytest.raises(CalibrationError, match=message):
        loads(text, "cal.json")


def test_hanim_calibrate_command(tmp_path, capsys):
    raw = tmp_path / "cal.raw"
    truth = tmp_path / "true.json"
    assert sim_cli.main(["--motion", "calibration", "--no-send", "--raw", str(raw), "--seed", "5",
                         "--calibration-out", str(truth), "--sensors", "0,9"]) == 0
    out = tmp_path / "fit.json"
    assert calibrate_cli.main([str(raw), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "sensor  0:" in printed and "sensor  9:" in printed
    fit, true = loads(out.read_text()), loads(truth.read_text())
    assert set(fit.sensors) == {0, 9}
    for j in (0, 9):
        assert np.abs(fit[j].mag.bias - true[j].mag.bias).max() < 1.5
    assert calibrate_cli.main([str(tmp_path / "none.raw"), "-o", str(out)]) == 2
    (tmp_path / "junk.raw").write_bytes(b"\x00" * 100)
    assert calibrate_cli.main([str(tmp_path / "junk.raw"), "-o", str(out)]) == 2
    assert "no MARG samples found" in capsys.readouterr().err
