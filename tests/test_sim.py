"""The simulator: its truth is self-consistent, and its UDP stream decodes back to it."""

from __future__ import annotations

import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.marg import estimate_orientation, sim
from hanim_tools.marg.calibration import loads
from hanim_tools.marg.frames import Decoder

BIN = Path(sys.executable).parent


def test_still_sensor_reads_gravity_and_field():
    rec = sim.simulate(sim.builtin_motion("still"), duration=1.0, model=sim.SensorModel(mount="none"))
    # At rest and unmounted, every sensor is the segment, and the segment is the X3D world: facing north.
    np.testing.assert_allclose(rec.q_sensor[0, 0], quat.Q_ENU_FROM_X3D, atol=1e-12)
    np.testing.assert_allclose(rec.gyr, 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(rec.acc, axis=2), 9.80665, atol=1e-6)
    up = quat.rotate(rec.q_sensor, rec.acc)
    np.testing.assert_allclose(up[..., 2], 9.80665, atol=1e-6)
    field = quat.rotate(rec.q_sensor, rec.mag)
    np.testing.assert_allclose(field[0, 0], [0, 50 * np.cos(np.deg2rad(60)), -50 * np.sin(np.deg2rad(60))], atol=1e-9)


def test_gyro_integrates_to_the_true_orientation():
    rec = sim.simulate(sim.builtin_motion("fast"), duration=3.0, rate_hz=200.0)
    q = rec.q_sensor[0, 11].copy()
    for i in range(1, len(rec.t)):  # midpoint rule on the body rates
        w = 0.5 * (rec.gyr[i - 1, 11] + rec.gyr[i, 11])
        q = quat.multiply(q, quat.from_rotvec(w / rec.rate_hz))
    assert np.degrees(quat.angle_between(q, rec.q_sensor[-1, 11])) < 0.5


def test_arm_raise_is_90_degrees_about_minus_x():
    rec = sim.simulate(sim.builtin_motion("arm-raise"), duration=8.0)
    i = int(4.0 * rec.rate_hz)  # held up
    expect = quat.from_axis_angle([-1.0, 0.0, 0.0], np.pi / 2)
    assert quat.angle_between(rec.q_local[i, 9], expect) < 1e-9
    assert quat.angle_between(rec.q_local[0, 9], quat.identity()) < 1e-9
    # The forearm, carried along, now points forward (+Z in the X3D world).
    np.testing.assert_allclose(quat.rotate(rec.q_segment[i, 10], [0, -1, 0]), [0, 0, 1], atol=1e-9)


def test_motion_from_arrays():
    t = np.linspace(0, 2, 21)
    q = quat.from_axis_angle([0, 0, 1], t)
    m = sim.motion_from_file({"t": t, "joints": {"l_elbow": q}}, "m.json")
    rec = sim.simulate(m, duration=2.0)
    k = int(1.0 * rec.rate_hz)
    assert quat.angle_between(rec.q_local[k, 10], quat.from_axis_angle([0, 0, 1], 1.0)) < 1e-6
    with pytest.raises(Exception, match="unknown joint"):
        sim.motion_from_file({"t": t, "joints": {"tail": q}}, "m.json")


def test_datagrams_have_the_adapter_size():
    rec = sim.simulate(sim.builtin_motion("still"), duration=0.5)
    sizes = {len(d) for _, grams in sim.udp_datagrams(rec, "frame", 200) for _, d in grams}
    assert sizes == {200}
    dec = Decoder()
    got = [s for _, grams in sim.udp_datagrams(rec, "sensor", 42) for _, d in grams for s in dec.feed(d)]
    assert len(got) == 50 * 15 and dec.stats.lost == 0


def _free_base_port(n: int) -> tuple[int, list[socket.socket]]:
    for base in range(41000, 60000, 97):
        socks = []
        try:
            for j in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)  # before its bind: a port in use must not leave this socket open (a ResourceWarning)
                s.bind(("127.0.0.1", base + j))
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            return base, socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no free ports")


@pytest.mark.parametrize("layout", ["sensor", "frame"])
def test_end_to_end_on_loopback(tmp_path, layout):
    """hanim-sim streams raw datagrams; decoding, calibration and estimation give the truth back."""
    base, socks = _free_base_port(15 if layout == "sensor" else 1)
    truth, calfile = tmp_path / "truth.npz", tmp_path / "cal.json"
    proc = subprocess.Popen([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--out", str(truth),
                             "--calibration-out", str(calfile), "--port", str(base), "--layout", layout,
                             "--speed", "4"])
    dec = Decoder()
    samples: dict[int, list] = {}
    sel = selectors.DefaultSelector()
    for s in socks:
        sel.register(s, selectors.EVENT_READ)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            events = sel.select(timeout=0.5)
            if not events and proc.poll() is not None:
                break  # the sender is done and everything queued has been read
            for key, _ in events:
                for smp in dec.feed(key.fileobj.recv(4096)):
                    samples.setdefault(smp.sensor, []).append(smp)
    finally:
        sel.close()
        proc.wait(timeout=60)
        for s in socks:
            s.close()
    assert proc.returncode == 0
    with np.load(truth) as t:
        q_true = t["q_sensor"]
    cal = loads(calfile.read_text())
    n = len(q_true)
    assert n == 800 and set(samples) == set(range(15))
    assert dec.stats.crc_errors == 0
    for j in (9, 10, 11, 0):  # the raised arm and the still pelvis
        rows = samples[j]
        assert len(rows) >= n - 2  # everything arrives on loopback (a partial last packet may wait)
        counts = np.array([r.counts for r in rows])
        idx = np.array([r.counter for r in rows])
        g, a, m = cal[j].apply(counts)
        q = estimate_orientation(g, a, m, rate_hz=100.0)
        err = np.degrees(quat.angle_between(q, q_true[idx, j]))[100:]
        assert np.sqrt(np.mean(err**2)) < 3.0, (j, np.sqrt(np.mean(err**2)))
        assert err.max() < 8.0
