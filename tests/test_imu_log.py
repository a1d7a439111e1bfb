"""Logs of commercial IMUs: the generic CSV written from a simulated performer's true sensor signals gives
the truth's joint rotations back; x-io's folder layout (units, missing samples, clocks, the device's own
quaternions in North-West-Up); one-line errors; and the real seven-IMU x-io log of ../shared through the
body, checked against what the log itself holds (each device's own orientation) and the body's
plausibility (knees that bend forward only, feet on the floor while they stand)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.marg import sim
from hanim_tools.marg.imu_log import Q_ENU_FROM_NWU, on_one_clock, parse_generic_csv, parse_xio_csv
from hanim_tools.recording.imu import ImuOptions, device_joints, imu_clip, read_imu_log
from hanim_tools.recording.load import load_clip
from hanim_tools.skeleton import ANDY15_NAMES

from .helpers import BIN, SHARED

XIO = SHARED / "data" / "imu" / "xio_lower_body"
HEADER = "time (ms),sensor,gyro_x (deg/s),gyro_y (deg/s),gyro_z (deg/s),acc_x (g),acc_y (g),acc_z (g),mag_x (uT),mag_y (uT),mag_z (uT)"


def _generic_csv(rec, sensors=range(15), drop_every: int = 0, seed: int = 0) -> str:
    """The simulator's true sensor signals (no noise) as the generic CSV, rows of all sensors shuffled,
    units other than SI (ms, deg/s, g)."""
    rows = []
    for k in sensors:
        for i in range(len(rec.t)):
            if drop_every and i % drop_every == drop_every - 1 and 0 < i < len(rec.t) - 1:
                continue  # a missing sample
            g = np.degrees(rec.gyr[i, k])
            a = rec.acc[i, k] / 9.80665
            m = rec.mag[i, k]
            rows.append(f"{rec.t[i] * 1000:.3f},{ANDY15_NAMES[k]}," + ",".join(f"{v:.6f}" for v in (*g, *a, *m)))
    np.random.default_rng(seed).shuffle(rows)
    return HEADER + "\n" + "\n".join(rows) + "\n"


def _truth(motion="walk", hold=2.0, duration=None):
    return sim.simulate(sim.held(sim.builtin_motion(motion), hold), duration=duration, model=sim.SensorModel(seed=1))


def test_the_generic_csv_of_a_known_motion_gives_its_joint_rotations_back(tmp_path):
    rec = _truth(duration=8.0)
    path = tmp_path / "walk.csv"
    path.write_text(_generic_csv(rec, drop_every=37))
    o = ImuOptions(forward="+z")  # the simulator wears the pelvis sensor facing forward
    clip = load_clip(str(path), imu=o)
    report = o.report
    assert report.rate == 100 and report.shared_clock
    assert set(report.joints.values()) == set(ANDY15_NAMES)
    r = int(round(report.reset_at * 100))
    assert r < 200  # in the two standing seconds
    truth = rec.q_local[r:r + clip.frames]
    err = np.degrees(quat.angle_between(clip.rotations, truth))
    assert np.sqrt(np.mean(err ** 2)) < 2.0, np.sqrt(np.mean(err ** 2))
    # the body walks: the root went most of the way the truth's did
    went = np.linalg.norm(clip.translation[-1, [0, 2]])
    truth_went = np.linalg.norm(rec.positions[r + clip.frames - 1, 0, [0, 2]] - rec.positions[r, 0, [0, 2]])
    assert abs(went - truth_went) < 0.1 * truth_went


def test_a_sparse_set_of_devices_drives_its_joints_and_the_rest_follow(tmp_path):
    rec = _truth(duration=6.0)
    legs = [ANDY15_NAMES.index(n) for n in ("HumanoidRoot", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle")]
    path = tmp_path / "legs.csv"
    path.write_text(_generic_csv(rec, sensors=legs))
    o = ImuOptions(forward="+z")
    clip = load_clip(str(path), imu=o)
    r = int(round(o.report.reset_at * 100))
    truth = rec.q_local[r:r + clip.frames]
    for k in legs:
        err = np.degrees(quat.angle_between(clip.rotations[:, k], truth[:, k]))
        assert np.sqrt(np.mean(err ** 2)) < 2.0, ANDY15_NAMES[k]


def _xio_device(folder, name, serial, t_us, gyr_dps, acc_g, mag, q_nwu=None):
    d = folder / f"{name} {serial} (UDP)"
    d.mkdir()
    rows = "\n".join(f"{t},{','.join(f'{v:.6f}' for v in (*g, *a))}" for t, g, a in zip(t_us, gyr_dps, acc_g))
    (d / "Inertial.csv").write_text("Timestamp (us),Gyroscope X (deg/s),Gyroscope Y (deg/s),Gyroscope Z (deg/s),"
                                    "Accelerometer X (g),Accelerometer Y (g),Accelerometer Z (g)\n" + rows + "\n")
    (d / "Magnetometer.csv").write_text("Timestamp (us),X (a.u.),Y (a.u.),Z (a.u.)\n" + "\n".join(
        f"{t},{m[0]:.6f},{m[1]:.6f},{m[2]:.6f}" for t, m in zip(t_us[::2], mag[::2])) + "\n")
    if q_nwu is not None:
        (d / "Quaternion.csv").write_text("Timestamp (us),W,X,Y,Z\n" + "\n".join(
            f"{t},{','.join(f'{v:.6f}' for v in q)}" for t, q in zip(t_us, q_nwu)) + "\n")
    return d


def test_the_xio_layout_units_clocks_and_its_north_west_up_quaternions(tmp_path):
    rec = _truth("arm-raise", hold=2.0, duration=5.0)
    t = rec.t
    # two devices on unrelated clocks (1000 s apart): each taken from its own start
    for name, k, start in (("Pelvis", 0, 5_000_000), ("Left Upper Arm", 9, 1_005_000_000)):
        t_us = (start + t[::2] * 1e6).astype(np.int64)  # 50 Hz
        q_nwu = quat.multiply(quat.conjugate(Q_ENU_FROM_NWU), rec.q_sensor[::2, k])
        _xio_device(tmp_path, name, "64F0EDBF" if k == 0 else "64F61CC4", t_us, np.degrees(rec.gyr[::2, k]),
                    rec.acc[::2, k] / 9.80665, rec.mag[::2, k] / 50.0, q_nwu)
    logged = read_imu_log(tmp_path)
    assert [d.name for d in logged.devices] == ["Left Upper Arm", "Pelvis"]
    assert device_joints(logged) == [ANDY15_NAMES.index("l_shoulder"), 0]
    clock = on_one_clock(logged)
    assert not clock.shared and clock.rate == 50
    # units: deg/s -> rad/s, g -> m/s^2
    np.testing.assert_allclose(clock.gyr[10, 1], rec.gyr[20, 0], atol=1e-5)
    np.testing.assert_allclose(clock.acc[10, 1], rec.acc[20, 0], atol=1e-4)
    # the device's own quaternions, North-West-Up in the file, come out ENU: the simulator's orientation
    assert np.degrees(quat.angle_between(clock.own[10, 1], rec.q_sensor[20, 0])) < 1e-3
    # a sensor map puts a device elsewhere; two devices on one joint are refused
    assert device_joints(logged, {"Left Upper Arm": "r_shoulder"})[0] == ANDY15_NAMES.index("r_shoulder")
    with pytest.raises(HanimError, match="both on HumanoidRoot"):
        device_joints(logged, {"Left Upper Arm": "HumanoidRoot"})


def test_bad_logs_are_one_line_naming_the_file_and_row(tmp_path):
    with pytest.raises(HanimError, match=r"^a.csv:3: 'x' is not a number$"):
        parse_xio_csv("Timestamp (us),X (a.u.),Y (a.u.),Z (a.u.)\n1,2,3,4\n2,x,3,4\n", "magnetometer", "a.csv")
    with pytest.raises(HanimError, match=r"gyroscope in 'rpm'"):
        parse_xio_csv("Timestamp (us),G (rpm),G,G,A (g),A,A\n1,1,1,1,1,1,1\n", "inertial", "a.csv")
    with pytest.raises(HanimError, match=r"^b.csv: the header must name mag_x, mag_y and mag_z too"):
        parse_generic_csv("time (s),sensor,gyro_x (rad/s),gyro_y (rad/s),gyro_z (rad/s),acc_x (g),acc_y (g),"
                          "acc_z (g)\n", "b.csv")
    with pytest.raises(HanimError, match=r"^b.csv:2: 3 values where the header names 11$"):
        parse_generic_csv(HEADER + "\n1,pelvis,2\n", "b.csv")
    with pytest.raises(HanimError, match=r"^b.csv:2: a value that is not a finite number$"):
        parse_generic_csv(HEADER + "\n1,pelvis,nan,0,0,0,0,1,20,0,-40\n", "b.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "\n1,pelvis,0,0,0,0,0,1,20,0\n")
    r = subprocess.run([str(BIN / "hanim-export"), str(bad), "-o", str(tmp_path / "x.bvh")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and r.stderr.strip() == "hanim-export: error: bad.csv:2: 10 values where the header names 11"


@pytest.mark.skipif(not XIO.exists(), reason=f"{XIO} is absent (it comes with ../shared, beside the checkout)")
def test_the_real_xio_log_through_the_body_against_what_it_holds(tmp_path):
    o = ImuOptions()
    clip = imu_clip(XIO, o)
    rep = o.report
    assert rep.shared_clock and rep.rate == 50 and 0.5 < rep.reset_at < 2.0  # the standing start
    assert len(rep.joints) == 7 and rep.joints["pelvis"] == "HumanoidRoot" and rep.joints["Left Foot"] == "l_ankle"
    # each device's turn since the reset against its own AHRS's: VQF and x-io's filter agree within a few
    # degrees (a magnetometer near the floor sets their headings apart, which the reset removes)
    agree = sorted(rep.own_rms.values())
    assert len(agree) == 7 and agree[len(agree) // 2] < 4.0 and agree[-1] < 15.0, rep.own_rms
    assert max(rep.inclination_apart.values()) < 3.0
    # deep knee bends, bending forward only
    for side in "lr":
        lo, hi = rep.knee_flexion[side]
        assert lo > -10.0 and hi > 90.0, (side, lo, hi)
    assert rep.stance_height[0] < 0.02
    # every export and the replay's frames take it
    out = tmp_path / "xio.glb"
    r = subprocess.run([str(BIN / "hanim-export"), str(XIO), "-o", str(out), "--report"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "Left Upper Leg -> l_hip" in r.stdout and out.stat().st_size > 10_000
    assert clip.frames > 800 and clip.rate == 50
