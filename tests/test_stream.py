"""The streaming driver: three layers of data, pose calibration, event output."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.marg import sim
from hanim_tools.motion.body import PoseSolver
from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN, STATUS_STALE, Frame
from hanim_tools.skeleton import ANDY15
from hanim_tools.stream import EventWriter, StreamFrame


def solve(solver: PoseSolver, frame: Frame) -> StreamFrame:
    """A frame of sensor orientations through the solver's three layers, as the server's body solves it."""
    present = frame.present & ((frame.status & STATUS_NOT_SEEN) == 0)
    w, loc = solver.pose(frame.quats, present)
    stale = [int(k) for k in np.flatnonzero(frame.status & (STATUS_STALE | STATUS_NOT_SEEN))]
    return StreamFrame(frame.seq, frame.timestamp_us, frame.counter, frame.quats, w, loc,
                       quat.to_axis_angle(loc), stale, solver.calibrated)


def frame(q, present=None, seq=1):
    present = np.ones(15, bool) if present is None else present
    status = np.where(present, 0, STATUS_NOT_SEEN).astype(np.uint8)
    return Frame(seq, 0, 0, q, status, present)


def test_uncalibrated_sensors_are_taken_as_aligned_and_facing_north():
    rec = sim.simulate(sim.builtin_motion("arm-raise"), duration=8.0, model=sim.SensorModel(mount="none"))
    solver = PoseSolver()
    i = 400  # arm held up
    f = solve(solver, frame(rec.q_sensor[i]))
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
        f = solve(solver, frame(quat.multiply(heading, rec.q_sensor[i])))
        assert np.degrees(quat.angle_between(f.local, rec.q_local[i])).max() < 1e-6
        assert f.calibrated
    # Without the reset the mounts show up as tens of degrees of error.
    raw = solve(PoseSolver(), frame(quat.multiply(heading, rec.q_sensor[50])))
    assert np.degrees(quat.angle_between(raw.local, rec.q_local[50])).max() > 20


def test_sfrotations_and_missing_sensors():
    world = quat.identity((15,))
    world[10] = quat.from_axis_angle([1.0, 0.0, 0.0], 0.5)  # the left forearm turned at the elbow
    present = np.ones(15, bool)
    present[11] = False  # no sensor on the left hand: it follows the forearm
    f = solve(PoseSolver(), frame(quat.enu_from_x3d(world), present))
    np.testing.assert_allclose(f.rotations[10], [1, 0, 0, 0.5], atol=1e-9)
    np.testing.assert_allclose(f.rotations[11], [0, 0, 1, 0], atol=1e-9)  # identity relative to its parent
    np.testing.assert_allclose(f.world[11], f.world[10], atol=1e-12)
    assert f.stale == [11]
    for r in f.rotations:  # unit axes, angles in [0, pi]
        assert abs(np.linalg.norm(r[:3]) - 1) < 1e-9 and 0 <= r[3] <= np.pi


def test_event_writer_text_and_jsonl():
    rot = np.tile([0.0, 0.0, 1.0, 0.0], (15, 1))
    f = solve(PoseSolver(), frame(quat.Q_ENU_FROM_X3D[None].repeat(15, 0)))
    out = io.StringIO()
    w = EventWriter(out, "text")
    assert w.write(f) == 15  # everything is new on the first frame
    lines = out.getvalue().splitlines()
    assert lines[0] == "hanim_HumanoidRoot set_rotation 0 0 1 0"
    assert [ln.split()[0] for ln in lines[:-1]] == [f"hanim_{s.joint}" for s in ANDY15]
    assert lines[-1] == "hanim_HumanoidRoot set_translation 0.000 0.000 0.000"  # the root's place, once
    assert w.write(f) == 0  # nothing changed
    assert len(out.getvalue().splitlines()) == 16
    f.root = np.array([0.5, 0.9, -1.25])
    assert w.write(f) == 0  # no joint turned; the root moved
    assert out.getvalue().splitlines()[-1] == "hanim_HumanoidRoot set_translation 0.500 0.900 -1.250"
    f.rotations = rot.copy()
    f.rotations[10] = (1, 0, 0, 0.25)
    assert w.write(f) == 1
    assert out.getvalue().splitlines()[-1] == "hanim_l_elbow set_rotation 1 0 0 0.25"
    js = io.StringIO()
    EventWriter(js, "jsonl").write(f)
    obj = json.loads(js.getvalue())
    assert obj["seq"] == 1 and obj["set_rotation"]["hanim_l_elbow"] == [1, 0, 0, 0.25] and obj["stale"] == []
    assert obj["counter"] == 0 and obj["calibrated"] is False and obj["root"] == [0.5, 0.9, -1.25]


def _yaw_enu(deg):
    return quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(deg))


def test_yaw_reset_removes_heading_drift_and_keeps_the_mounting():
    """After a full reset, each sensor's heading drifts by its own angle; a yaw reset in the default
    pose takes the drift out, and the mounting found by the full reset still holds (walk frames)."""
    rec = sim.simulate(sim.builtin_motion("walk"), duration=3.0, model=sim.SensorModel(seed=5))
    still = sim.simulate(sim.builtin_motion("still"), duration=0.1, model=sim.SensorModel(seed=5))
    solver = PoseSolver()
    solver.reset(still.q_sensor[0])
    drift = quat.normalize(np.array([_yaw_enu(d) for d in np.linspace(-40, 35, 15)]))
    before = solve(solver, frame(quat.multiply(drift, rec.q_sensor[120])))
    assert np.degrees(quat.angle_between(before.local, rec.q_local[120])).max() > 10
    changed = solver.reset(quat.multiply(drift, still.q_sensor[0]), kind="yaw")
    assert changed == list(range(15))
    for i in (50, 120, 250):
        f = solve(solver, frame(quat.multiply(drift, rec.q_sensor[i])))
        assert np.degrees(quat.angle_between(f.local, rec.q_local[i])).max() < 1e-5  # the arccos floor
    assert f.calibrated


def _bent():
    """The 'skiing' pose: every segment pitched about the side-to-side axis (X3D +X), by 20° to 60°."""
    angles = np.radians([20, 50, -60, 30, 50, -60, 30, 25, 20, 45, 40, 40, 45, 40, 40])
    return np.array([quat.from_axis_angle([1.0, 0.0, 0.0], a) for a in angles])


def test_mounting_reset_finds_each_trackers_unknown_heading_from_a_bend():
    """Trackers without a magnetometer: each reports its orientation in its own heading frame D_k,
    indistinguishable from a turn of its mounting about the vertical. The full reset cannot see it,
    the bend shows it, the mounting reset removes it: random poses then come out exactly."""
    rng = np.random.default_rng(3)
    q = quat.Q_ENU_FROM_X3D
    d = np.array([_yaw_enu(a) for a in rng.uniform(-80, 80, 15)])
    d[0] = quat.identity()  # the root tracker is the heading reference
    mount = quat.normalize(rng.normal(size=(15, 4)))
    mount[0] = quat.identity()

    def readings(world):
        return quat.multiply(d, quat.multiply(q, quat.multiply(world, mount)))

    solver = PoseSolver()
    solver.reset(readings(quat.identity((15,))))
    pose = quat.normalize(rng.normal(size=(15, 4)))
    assert np.degrees(quat.angle_between(solver.world(readings(pose)), pose)).max() > 10
    changed = solver.reset(readings(_bent()), kind="mounting")
    assert changed == list(range(15))
    for _ in range(5):
        pose = quat.normalize(rng.normal(size=(15, 4)))
        assert np.degrees(quat.angle_between(solver.world(readings(pose)), pose)).max() < 1e-5
    # A segment that hardly moved keeps its mounting: nothing to measure.
    small = _bent()
    small[4] = quat.from_axis_angle([1.0, 0.0, 0.0], np.radians(5))
    fresh = PoseSolver()
    fresh.reset(readings(quat.identity((15,))))
    assert fresh.reset(readings(small), kind="mounting") == [k for k in range(15) if k != 4]


@pytest.mark.parametrize("sensors", [range(15), (0, 1, 2, 4, 5, 7)], ids=["full", "lower6"])
def test_the_reset_countdown_goes_to_stderr_with_events_on_stdout(tmp_path, sensors):
    """Issue 23, item 2: `hanim-stream --events --reset` printed no countdown ("stand in the default
    pose..."); without --events it did. The countdown and its result go to stderr in every mode. With a
    sparse set (six trackers) the reset is asked too: the joints with no tracker, never heard from, are
    stale as well, and --reset waited for them for ever."""
    import asyncio

    from .helpers import BIN, Sensors, serving

    async def main():
        async with serving(reset_delay=0.5) as (server, base, port):
            async with Sensors(base, sensors=sensors):
                proc = await asyncio.create_subprocess_exec(
                    str(BIN / "hanim-stream"), "--server", f"127.0.0.1:{port}", "--events", "--format", "jsonl",
                    "--reset", "--count", "150", stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
                out, err = await asyncio.wait_for(proc.communicate(), 60)
        return proc.returncode, out.decode(), err.decode()

    rc, out, err = asyncio.run(main())
    assert rc == 0, err
    assert "full reset by hanim-stream in 0.5 s: " in err and "default pose" in err
    assert "full reset by hanim-stream taken at frame " in err
    lines = [json.loads(x) for x in out.splitlines()]
    assert len(lines) == 150 and lines[-1]["calibrated"]  # stdout holds the events alone, as before


def test_jsonl_implies_events_and_the_nominal_warning_survives_events(tmp_path):
    """Issue 32, items 2 and 7: `--format jsonl` printed nothing without --events (exit 0), and with
    --events hanim-stream no longer warned of a server on nominal calibration. Served here by hanim-replay of
    hanim-sim's truth (a motion file served as frames) and a hanim-serve with no calibration."""
    import subprocess

    from .helpers import BIN, Process, free_ports, jsonl_of_replay

    truth = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--duration", "3", "--no-send", "--out", str(truth), "-q"]).returncode == 0
    lines = jsonl_of_replay(truth, 20, "--loop")
    assert len(lines) == 20 and all("set_rotation" in x for x in lines)
    port = free_ports(2)
    serve = Process("hanim-serve", "--port", port + 1, "--sensor-port", free_ports(16))
    try:
        serve.wait_line("listening on")
        r = subprocess.run([str(BIN / "hanim-stream"), "--server", f"127.0.0.1:{port + 1}", "--events", "--duration",
                            "1.5"], capture_output=True, text=True, timeout=60)
    finally:
        serve.stop()
    assert r.returncode == 0 and "nominal sensor calibration" in r.stderr, r.stderr


def test_the_page_hears_why_the_server_turned_the_client_away():
    """Issue 32, item 6: overload looked like "no connection" on the page; the server's reason for a refusal
    (handshake timeout: the server is behind) now reaches the page's connection state."""
    from hanim_tools.mutup.client import MutupClient
    from hanim_tools.stream import _upstream_of

    client = MutupClient("127.0.0.1", 7000)  # never connected
    client.last_refusal = "handshake timeout (the server is behind: overloaded, its loop 900 ms late; retry shortly)"

    state, reason = _upstream_of(client, client.where)
    assert state == "down" and "the server is behind" in reason and "127.0.0.1:7000" in reason
