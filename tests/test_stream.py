"""The streaming driver: three layers of data, pose calibration, event output."""

from __future__ import annotations

import io
import json

import numpy as np

from hanim_tools import quat
from hanim_tools.marg import sim
from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN, Frame
from hanim_tools.skeleton import ANDY15
from hanim_tools.stream import EventWriter, PoseSolver


def frame(q, present=None, seq=1):
    present = np.ones(15, bool) if present is None else present
    status = np.where(present, 0, STATUS_NOT_SEEN).astype(np.uint8)
    return Frame(seq, 0, 0, q, status, present)


def test_uncalibrated_sensors_are_taken_as_aligned_and_facing_north():
    rec = sim.simulate(sim.builtin_motion("arm-raise"), duration=8.0, model=sim.SensorModel(mount="none"))
    solver = PoseSolver()
    i = 400  # arm held up
    f = solver.solve(frame(rec.q_sensor[i]))
    assert quat.angle_between(f.local, rec.q_local[i]).max() < 1e-9
    np.testing.assert_allclose(f.world, rec.q_segment[i], atol=1e-9)
    assert not f.calibrated


def test_reset_removes_mounting_and_heading():
    """Random segment mounts and a wearer facing 70° east of north: after a reset in the
    default pose, the joint rotations are the true ones."""
    rec = sim.simulate(sim.builtin_motion("walk"), duration=3.0, model=sim.SensorModel(seed=4))
    heading = quat.from_axis_angle([0.0, 0.0, 1.0], np.deg2rad(-70.0))
    still = sim.simulate(sim.builtin_motion("still"), duration=0.1, model=sim.SensorModel(seed=4))
    solver = PoseSolver()
    solver.reset(quat.multiply(heading, still.q_sensor[0]))
    for i in (50, 120, 250):
        f = solver.solve(frame(quat.multiply(heading, rec.q_sensor[i])))
        assert np.degrees(quat.angle_between(f.local, rec.q_local[i])).max() < 1e-6
        assert f.calibrated
    # Without the reset the mounts show up as tens of degrees of error.
    raw = PoseSolver().solve(frame(quat.multiply(heading, rec.q_sensor[50])))
    assert np.degrees(quat.angle_between(raw.local, rec.q_local[50])).max() > 20


def test_sfrotations_and_missing_sensors():
    world = quat.identity((15,))
    world[10] = quat.from_axis_angle([1.0, 0.0, 0.0], 0.5)  # the left forearm turned at the elbow
    present = np.ones(15, bool)
    present[11] = False  # no sensor on the left hand: it follows the forearm
    f = PoseSolver().solve(frame(quat.enu_from_x3d(world), present))
    np.testing.assert_allclose(f.rotations[10], [1, 0, 0, 0.5], atol=1e-9)
    np.testing.assert_allclose(f.rotations[11], [0, 0, 1, 0], atol=1e-9)  # identity relative to its parent
    np.testing.assert_allclose(f.world[11], f.world[10], atol=1e-12)
    assert f.stale == [11]
    for r in f.rotations:  # unit axes, angles in [0, pi]
        assert abs(np.linalg.norm(r[:3]) - 1) < 1e-9 and 0 <= r[3] <= np.pi


def test_event_writer_text_and_jsonl():
    rot = np.tile([0.0, 0.0, 1.0, 0.0], (15, 1))
    f = PoseSolver().solve(frame(quat.Q_ENU_FROM_X3D[None].repeat(15, 0)))
    out = io.StringIO()
    w = EventWriter(out, "text")
    assert w.write(f) == 15  # everything is new on the first frame
    lines = out.getvalue().splitlines()
    assert lines[0] == "hanim_HumanoidRoot set_rotation 0 0 1 0"
    assert [ln.split()[0] for ln in lines] == [f"hanim_{s.joint}" for s in ANDY15]
    assert w.write(f) == 0  # nothing changed
    f.rotations = rot.copy()
    f.rotations[10] = (1, 0, 0, 0.25)
    assert w.write(f) == 1
    assert out.getvalue().splitlines()[-1] == "hanim_l_elbow set_rotation 1 0 0 0.25"
    js = io.StringIO()
    EventWriter(js, "jsonl").write(f)
    obj = json.loads(js.getvalue())
    assert obj["seq"] == 1 and obj["set_rotation"]["hanim_l_elbow"] == [1, 0, 0, 0.25] and obj["stale"] == []
    assert obj["counter"] == 0 and obj["calibrated"] is False
