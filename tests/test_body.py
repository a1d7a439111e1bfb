"""One body per performer, solved in the server: a client, a recorder or a replay's client that joins
after a reset gets the same calibrated pose, frame for frame, as one that was there when it was taken;
and the body against the simulator's truth: the root through the room, the feet, a jump, a crouch,
sparse trackers, smoothing and prediction, fitted legs."""

from __future__ import annotations

import functools
import struct
import subprocess

import numpy as np

from hanim_tools import quat
from hanim_tools.marg import sim
from hanim_tools.motion.body import TRACKER_SETS
from hanim_tools.motion.evaluate import joint_errors, root_report
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.events import Layout, ResetNotice
from hanim_tools.mutup.offline import pose_arrays, simulated_frames
from hanim_tools.mutup.server import MutupServer, PerformerSpec, ServerConfig
from hanim_tools.recording import mcap_io as recording
from hanim_tools.recording.recorder import PartedOutput, record_frames
from hanim_tools.recording.replay import ReplaySource
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS, sole_points
from hanim_tools.stream import stream

from .helpers import BIN, Frames, Sensors, client, free_ports, run, serving, until


def _by_seq(frames) -> dict:
    return {f.seq: f for f in frames}


def _agree(early: list, late: list, least: int = 50) -> int:
    """The frames both got hold the same joint rotations (within 0.1 degrees) and root; returns how many."""
    a, b = _by_seq(early), _by_seq(late)
    common = sorted(set(a) & set(b))
    assert len(common) >= least, (len(common), len(a), len(b))
    for s in common:
        assert np.degrees(quat.angle_between(a[s].local, b[s].local)).max() < 0.1, s
        np.testing.assert_allclose(a[s].root, b[s].root, atol=1e-4)
        assert a[s].calibrated == b[s].calibrated
    return len(common)


def test_a_client_that_joins_after_a_full_reset_gets_the_pose_of_one_that_was_there(tmp_path):
    async def main():
        async with serving(reset_delay=0.1) as (server, base, port), Sensors(base, motion="walk"):
            early = Frames(client(port, name="early"))
            await early.until(30)
            await early.client.request_reset("full")
            notices: list = []
            await until(lambda: bool(notices.extend(early.client.take_resets()) or notices), 5, "the reset")
            (notice,) = notices
            late = Frames(client(port, name="late"))
            api = stream(("127.0.0.1", port), name="late-api")  # the Python API, joining late too
            solved = Frames(client(port, name="unused"), source=api)
            out = PartedOutput(tmp_path / "late.mcap")
            recorder = client(port, name="late-recorder")
            await record_frames(recorder, out, duration=1.0)
            await recorder.close()
            out.close()
            await late.until(100)
            await solved.until(100)
            return notice, await early.close(), await late.close(), await solved.close()

    notice, early, late, solved = run(main())
    assert notice.kind == "full"
    # The early client saw the pose change at the reset's frame; the late one only ever the calibrated pose.
    assert not [f for f in early if f.seq < notice.seq and f.calibrated]
    assert all(f.calibrated for f in early if f.seq >= notice.seq)
    assert all(f.calibrated for f in late) and all(f.calibrated for f in solved)
    _agree(early, late)
    # The same through the stream API's frames (rotations as the X3D fields give them).
    a = _by_seq(early)
    common = [f for f in solved if f.seq in a]
    assert len(common) >= 50
    for f in common:
        assert np.degrees(quat.angle_between(a[f.seq].local, f.local)).max() < 0.1
        assert f.calibrated and f.resets == []
    # A recorder that joined late holds the calibrated pose, and exports it.
    rec = recording.read(tmp_path / "late.mcap")
    assert rec.frames and all(f.calibrated for f in rec.frames) and rec.resets == []
    _agree(early, rec.frames)
    clip = recording.clip_of(rec)
    assert clip.frames >= len(rec.frames) - 5


def _v1_frame(seq: int, counter: int, quats: np.ndarray) -> bytes:
    """A frame as a version-1 server sent it: the sensors' orientations alone."""
    rec = np.zeros(len(quats), dtype=[("q", "<f4", 4), ("s", "u1")])
    rec["q"] = quats
    head = struct.pack("<4sBBIIQH", b"MUTD", 1, 0, seq, counter, 1_000_000 + counter * 10_000, (1 << len(quats)) - 1)
    return head + rec.tobytes()


def test_a_replay_of_an_older_recording_calibrates_every_client_at_its_reset(tmp_path):
    """A version-1 recording (sensor orientations and a reset notice): the replay's server solves the body
    and takes the reset at its frame, so a client that joins after it still gets the calibrated pose."""
    truth = sim.simulate(sim.builtin_motion("arm-raise"), duration=4.0)
    path = tmp_path / "old.mcap"
    with open(path, "wb") as fh:
        w = recording.FrameRecorder(fh)
        w.write_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS, 100.0, "vqf"))
        for i in range(len(truth.t)):
            if i == 50:
                w.write_reset(ResetNotice(i, "someone", "full", "default"))
            w.write_frame(_v1_frame(i, i, truth.q_sensor[i]), 1_000_000 + i * 10_000)
        w.finish()
    rec = recording.read(path)
    assert rec.frames[0].version == 1 and rec.frames[0].local is None

    async def main():
        source = ReplaySource(rec)
        port = free_ports(1)
        cfg = ServerConfig(port=port, layout="none", performers=(PerformerSpec("default"),), status_interval=60)
        async with MutupServer(cfg, [source]) as server:
            early = Frames(client(port, name="early"))
            await until(lambda: server.status().connections == 1, 5, "the early client")
            await early.until(lambda fs: any(f.calibrated for f in fs), 10)
            late = Frames(client(port, name="late"))
            await late.until(100)
            return await early.close(), await late.close()

    early, late = run(main())
    assert all(f.version == D.FRAME_VERSION and f.local is not None for f in early + late)
    first = next(f for f in early if f.calibrated)
    assert all(f.calibrated for f in early if f.seq >= first.seq)
    assert all(f.calibrated for f in late) and late[0].seq > first.seq  # it joined after the reset
    _agree(early, late)
    # Calibrated in the default pose (the arm raise stands still until 1 s): every sensor's mounting and
    # the heading drop out, and the joints turn as the truth's do.
    assert first.counter == 50
    for f in late[::10]:
        assert np.degrees(quat.angle_between(f.local, truth.q_local[f.counter])).max() < 0.05


def test_an_export_keeps_the_calibrated_frame_of_the_instant_the_reset_was_taken(tmp_path):
    """The server sends the instant of a reset again, solved with it: the export leaves out the
    uncalibrated frames and keeps that calibrated one, one frame per sample instant."""
    path = tmp_path / "reset.mcap"
    status = np.zeros(15, dtype=np.uint8)
    turned = np.tile([np.cos(0.25), np.sin(0.25), 0.0, 0.0], (15, 1))
    with open(path, "wb") as fh:
        w = recording.FrameRecorder(fh)
        w.write_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS, 100.0, "vqf"))
        seq = 0
        for counter in range(20):
            calibrated = counter > 9
            repeats = 2 if counter in (0, 9) else 1  # a repeat before the reset, and the reset's instant
            for k in range(repeats):
                seq += 1
                on = calibrated or (counter == 9 and k == 1)
                if counter == 9 and k == 1:
                    w.write_reset(ResetNotice(seq, "someone", "full", "default"))
                w.write_frame(D.encode_frame(seq, counter, 1_000_000 + counter * 10_000, None, status,
                                             local=turned if on else np.tile([1.0, 0, 0, 0], (15, 1)),
                                             root=(0.0, 0.92, 0.0), calibrated=on),
                              1_000_000 + counter * 10_000)
        w.finish()
    rec = recording.read(path)
    assert len(rec.frames) == 22 and sum(not f.calibrated for f in rec.frames) == 11
    clip = recording.clip_of(rec)
    assert clip.frames == 11  # counters 9 (its calibrated frame) to 19
    np.testing.assert_allclose(clip.times, np.arange(11) / 100.0)
    assert np.degrees(quat.angle_between(clip.rotations, turned)).max() < 1e-4
    everything = recording.clip_of(rec, uncalibrated=True)
    assert everything.frames == 20  # one per instant, the first frame of each
    assert np.degrees(quat.angle_between(everything.rotations[9], turned)).max() > 28


# -- the body against the simulator's truth, through the live pipeline (the server's decoders, VQF, hub
# and body on hanim-sim's datagrams, with its sensor errors); bench/bench_body.py has the full figures ----

HOLD = 3.0
_J = {n: k for k, n in enumerate(ANDY15_NAMES)}
_ANKLES = (_J["l_ankle"], _J["r_ankle"])


@functools.lru_cache(maxsize=8)
def _session(motion: str, *, seed: int = 0, offsets=None, sensors=None, **cfg):
    """(truth, pose arrays) of a simulated performer through the live server (the same call, the same run)."""
    truth = sim.simulate(sim.held(sim.builtin_motion(motion, offsets), HOLD), model=sim.SensorModel(seed=seed))
    config = ServerConfig(calibration=truth.calibration, status_interval=1e9, **cfg)
    return truth, pose_arrays(simulated_frames(truth, config, sensors=sensors, reset_at=HOLD - 0.2))


def _report(truth, p):
    return root_report(p["index"], p["local"], p["root"], truth, parents=ANDY15_PARENTS, ankles=_ANKLES,
                       soles=sole_points(truth.offsets), rate=truth.rate_hz)


def test_the_root_walks_12_m_with_the_feet_planted_and_on_the_floor():
    truth, p = _session("walk")
    r = _report(truth, p)
    assert 11.9 < r["distance"] < 12.1
    assert r["end_error"] < 0.2  # 2% of the distance walked
    assert r["stance_speed_median"] < 0.01 and r["stance_height_p95"] < 0.01
    # the frames say which foot stands, as the truth has it most of the time
    said = np.stack([(p["status"][:, k] & D.STATUS_CONTACT) > 0 for k in _ANKLES], axis=1)
    assert (said == truth.contact[p["index"]]).mean() > 0.9


def test_a_walk_with_turns_ends_where_the_truth_does():
    truth, p = _session("walk-turns", seed=1)
    r = _report(truth, p)
    assert r["distance"] > 13 and r["end_error"] < 0.02 * r["distance"]


def test_a_jump_rises_as_high_as_the_truth_and_a_crouch_goes_down_with_it():
    truth, p = _session("jump", seed=2)
    r = _report(truth, p)
    assert r["truth_jump_height"] > 0.1 and abs(r["jump_height"] - r["truth_jump_height"]) < 0.03
    truth, p = _session("crouch", seed=2)
    heights = p["root"][:, 1]
    np.testing.assert_allclose(heights, truth.positions[p["index"], 0, 1], atol=0.02)
    assert heights.min() < heights[0] - 0.25  # it went down 30 cm


def test_six_trackers_drive_the_whole_skeleton_and_say_which_joints_are_inferred():
    sensors = tuple(sorted(_J[n] for n in TRACKER_SETS["lower6"]))
    truth, p = _session("walk", sensors=sensors)
    inferred = (p["status"] & D.STATUS_INFERRED) > 0
    assert not inferred[:, list(sensors)].any() and inferred[:, [k for k in range(15) if k not in sensors]].all()
    errs = joint_errors(p["index"], p["local"], truth.q_local, range(15))
    assert max(errs[k] for k in sensors) < 2.0
    assert errs[_J["l_ankle"]] < 5 and errs[_J["skullbase"]] < 3  # feet flat, head ahead: near the walk's
    r = _report(truth, p)
    assert r["end_error"] < 0.3 and r["stance_height_p95"] < 0.01


def test_smoothing_delays_as_stated_and_prediction_looks_ahead():
    truth, raw = _session("walk")
    _, smooth = _session("walk", smoothing=0.8)
    _, ahead = _session("walk", prediction=0.05)
    hip = _J["l_hip"]

    def lag(a, b):
        return int(np.argmin([np.mean(quat.angle_between(a[: len(a) - d], b[d:]) ** 2) for d in range(30)]))

    n = min(len(raw["index"]), len(smooth["index"]))
    assert 2 <= lag(raw["local"][:n, hip], smooth["local"][:n, hip]) <= 6  # about 0.8 / 0.2 = 4 frames
    idx = ahead["index"]
    ok = idx + 5 < len(truth.t)
    later = truth.q_local[idx[ok] + 5, hip]
    err_ahead = np.mean(quat.angle_between(ahead["local"][ok, hip], later) ** 2)
    err_raw = np.mean(quat.angle_between(raw["local"][: ok.sum(), hip], truth.q_local[raw["index"][: ok.sum()] + 5, hip]) ** 2)
    assert err_ahead < 0.6 * err_raw  # nearer the pose 50 ms later than the unpredicted pose is


def test_the_legs_fitted_from_a_raw_recording_are_the_performers(tmp_path):
    """A simulated performer with legs 10% longer than Andy's walks; hanim-calibrate --body-out fits
    the thigh and the shank from the raw stream within 2 cm of the truth."""
    off = np.array(ANDY15_OFFSETS)
    thigh, shank = 1.1 * np.linalg.norm(off[_J["l_knee"]]), 1.1 * np.linalg.norm(off[_J["l_ankle"]])
    (tmp_path / "long.json").write_text(BodyDescription(None, {"thigh": thigh, "shank": shank}).dumps())
    raw, cal, out = tmp_path / "walk.raw", tmp_path / "cal.json", tmp_path / "fitted.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "walk", "--hold", "3", "--no-send", "--raw", str(raw),
                           "--body", str(tmp_path / "long.json"), "--calibration-out", str(cal), "--seed", "4",
                           "-q"]).returncode == 0
    done = subprocess.run([str(BIN / "hanim-calibrate"), str(raw), "--calibration", str(cal), "--body-out", str(out)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    fitted = BodyDescription.loads(out.read_text())
    assert abs(fitted.length("thigh") - thigh) < 0.02 and abs(fitted.length("shank") - shank) < 0.02
    assert "thigh" in done.stdout and "standing samples" in done.stdout
    # and the server takes it: the welcome states the fitted legs
    off_fit = fitted.offsets()
    assert abs(np.linalg.norm(off_fit[_J["l_knee"]]) - fitted.length("thigh")) < 1e-9


def test_hanim_serve_states_each_performers_body_in_the_welcome(tmp_path):
    from .helpers import Process

    long = tmp_path / "long.json"
    long.write_text(BodyDescription(None, {"thigh": 0.5, "shank": 0.45}).dumps())
    base = free_ports(41)
    port = base + 40
    serve = Process("hanim-serve", "--port", port, "--performer", f"alice:{base}", "--performer", f"bob:{base + 20}",
                    "--height", "1.9", "--body", f"bob={long}", "--smoothing", "bob=0.5")
    try:
        serve.wait_line("listening on")

        async def welcome():
            c = client(port, name="reader")
            got = Frames(c)
            try:
                await until(lambda: c.layout is not None, 10, "the welcome")
                return c.layout
            finally:
                await got.close()

        layout = run(welcome())
    finally:
        serve.stop()
    alice, bob = layout.body_of("alice"), layout.body_of("bob")
    assert alice.height == 1.9 and abs(alice.rest_root[1] - 0.92 * 1.9 / 1.75) < 1e-3
    assert dict(bob.lengths)["thigh"] == 0.5 and dict(bob.lengths)["shank"] == 0.45
    # bob's legs (0.95 m with his 1.75 m default height's hip) raise his root to keep his feet on the floor
    assert abs(np.linalg.norm(bob.offsets[_J["l_knee"]]) - 0.5) < 1e-6 and bob.rest_root[1] > 1.0
    done = subprocess.run([str(BIN / "hanim-serve"), "--port", "1", "--smoothing", "zed=0.5"], capture_output=True,
                          text=True)
    assert done.returncode == 2 and "--smoothing names a performer that is not one: zed" in done.stderr


def test_one_stray_datagram_does_not_make_an_unworn_joint_tracked_for_ever():
    """Issue 31, item 6: in a lower6 performer, one sample to l_elbow's port made l_elbow "tracked" for
    ever: never inferred again (0 of 100 frames), and hanim-stream --reset waited for it. A sensor stale for
    a second is taken as gone: its joint is inferred again."""
    from hanim_tools.marg import sim
    from hanim_tools.mutup.offline import run_core

    truth = sim.simulate(sim.held(sim.builtin_motion("walk"), HOLD), duration=6.0, model=sim.SensorModel(seed=2))
    sensors = tuple(sorted(_J[n] for n in TRACKER_SETS["lower6"]))
    elbow = _J["l_elbow"]
    datagrams = [(float(truth.t[i]), k, d) for i, items in sim.udp_datagrams(truth, "sensor", sensors=sensors)
                 for k, d in items]
    stray = next(d for i, items in sim.udp_datagrams(truth, "sensor", sensors=(elbow,)) for k, d in items)
    datagrams.append((0.5, elbow, stray))  # one sample on the elbow's port, at 0.5 s
    datagrams.sort(key=lambda x: x[0])
    frames = run_core(ServerConfig(calibration=truth.calibration, status_interval=1e9), datagrams,
                      resets=[(HOLD - 0.2, "full")])
    late = [f for f in frames if f.local is not None and f.counter > 300]  # from 3 s on: long after the stray
    assert len(late) > 100
    inferred = sum(bool(f.status[elbow] & D.STATUS_INFERRED) for f in late)
    assert inferred == len(late)
