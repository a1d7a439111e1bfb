"""One body per performer, solved in the server: a client, a recorder or a replay's client that joins
after a reset gets the same calibrated pose, frame for frame, as one that was there when it was taken."""

from __future__ import annotations

import struct

import numpy as np

from hanim_tools import quat
from hanim_tools.marg import sim
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.events import Layout, ResetNotice
from hanim_tools.mutup.server import MutupServer, PerformerSpec, ServerConfig
from hanim_tools.recording import mcap_io as recording
from hanim_tools.recording.recorder import PartedOutput, record_frames
from hanim_tools.recording.replay import ReplaySource
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS
from hanim_tools.stream import stream

from .helpers import Frames, Sensors, client, free_ports, run, serving, until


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
