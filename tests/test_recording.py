"""hanim-record against a real hanim-serve fed by hanim-sim: the recording holds the welcome's layout,
every frame as the server sent it and the resets; it survives SIGKILL up to its last complete chunk;
it splits by time; and it exports (the clip a client would have shown)."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from hanim_tools.cli.export import load_clip
from hanim_tools.errors import HanimError
from hanim_tools.motion.clip import angle_between
from hanim_tools.mutup.datagrams import records
from hanim_tools.recording import mcap_io as recording
from hanim_tools.skeleton import ANDY15_NAMES

from .helpers import BIN, Process, free_ports, reset_over, run_together, wait_port


def _record(port: int, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "hanim-record"), "--server", f"127.0.0.1:{port}", "-o", str(out), "-q",
                             *extra], stderr=subprocess.PIPE, text=True)


def test_a_recording_holds_layout_frames_and_exports(live, tmp_path):
    out = tmp_path / "session.mcap"
    rec = Process("hanim-record", "--server", f"127.0.0.1:{live}", "-o", out, "--duration", "3")
    rec.wait_line("recording into")
    notice = reset_over(live)  # a full reset while it records: the frames before it are uncalibrated
    assert rec.wait(30)[0] == 0, rec.log
    r = recording.read(out)
    assert r.complete and r.bad_frames == 0
    assert list(r.layout.names) == list(ANDY15_NAMES) and r.layout.rate == 100.0
    assert 200 <= len(r.frames) <= 400, len(r.frames)
    assert [x.seq for x in r.resets] == [notice.seq] and r.resets[0].kind == "full"
    seqs = np.array([f.seq for f in r.frames])
    assert np.all(np.diff(seqs) > 0)  # in order, none twice
    # Each frame as the server sent it: the body's pose (unit rotations), and every sensor present.
    q = np.array([f.local for f in r.frames])
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    assert all(f.present.all() for f in r.frames)
    assert [f.calibrated for f in r.frames] == [bool(f.seq >= notice.seq) for f in r.frames]
    before = sum(not f.calibrated for f in r.frames)
    assert before > 10
    clip = load_clip(str(out))
    # One sample per sensor sample instant: a frame that repeats the previous one's counter (the
    # server's frames before every sensor is seen) adds none; times follow the counter at 100 Hz; the
    # frames before the reset are left out (they are the uncalibrated pose).
    calibrated = [f for f in r.frames if f.calibrated]
    counters = np.array([f.counter for f in calibrated])
    distinct = np.concatenate([[True], np.diff(counters) != 0])
    assert clip.names == list(ANDY15_NAMES) and clip.frames == distinct.sum() >= len(calibrated) - 5
    np.testing.assert_allclose(clip.times, (counters[distinct] - counters[0]) / 100.0)
    # The exported motion is the pose the server solved and sent, frame for frame.
    sent = np.array([f.local for f in calibrated])[distinct]
    assert np.degrees(angle_between(sent, clip.rotations)).max() < 1e-3
    everything = load_clip(str(out), uncalibrated=True)
    assert everything.frames >= clip.frames + before - 5
    bvh = tmp_path / "session.bvh"
    done = subprocess.run([str(BIN / "hanim-export"), str(out), "-o", str(bvh)], capture_output=True, text=True)
    assert done.returncode == 0 and f"{before} frames before the first full reset left out" in done.stderr
    assert f"Frames: {clip.frames}" in bvh.read_text()
    done = subprocess.run([str(BIN / "hanim-export"), str(out), "-o", str(bvh), "--uncalibrated", "-q"])
    assert done.returncode == 0 and f"Frames: {everything.frames}" in bvh.read_text()


def test_a_killed_recording_stays_readable_up_to_its_last_chunk(live, tmp_path):
    out = tmp_path / "killed.mcap"
    rec = _record(live, out)
    deadline = time.time() + 20
    while time.time() < deadline and (not out.exists() or out.stat().st_size < 3 * recording.CHUNK_BYTES):
        time.sleep(0.1)
    rec.send_signal(signal.SIGKILL)
    rec.communicate(timeout=10)
    assert out.stat().st_size >= 3 * recording.CHUNK_BYTES
    r = recording.read(out)
    assert not r.complete  # no summary, no footer: it was killed
    assert len(r.frames) > 100 and r.bad_frames == 0
    assert np.all(np.diff([f.seq for f in r.frames]) > 0)
    assert len(r.frames) - 5 <= load_clip(str(out), uncalibrated=True).frames <= len(r.frames)
    # Issue 23, item 8: the mcap package's own reader refuses the killed file; hanim-record --repair
    # rewrites it complete, and then that reader takes every frame.
    from mcap.reader import make_reader

    def mcap_frames(path) -> int:
        with open(path, "rb") as f:
            return sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == recording.FRAMES_TOPIC)

    with pytest.raises(Exception):  # noqa: B017 - whatever the package raises for a file without its end
        mcap_frames(out)
    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run([str(BIN / "hanim-record"), "--repair", str(out), "-o", str(fixed)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0 and "the source stops there" in done.stderr, done.stderr
    assert mcap_frames(fixed) == len(r.frames)
    again = recording.read(fixed)
    assert again.complete and [f.seq for f in again.frames] == [f.seq for f in r.frames]


def test_split_by_time_gives_parts_that_each_start_with_the_layout(live, tmp_path):
    out = tmp_path / "long.mcap"
    rec = _record(live, out, "--duration", "3.2", "--split-time", "1")
    _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    parts = sorted(tmp_path.glob("long-*.mcap"))
    assert len(parts) >= 3, parts
    counts, spans = [], []
    for p in parts:
        r = recording.read(p)
        assert r.complete and list(r.layout.names) == list(ANDY15_NAMES)
        counts.append(len(r.frames))
        if len(r.frames):  # the last part may end before a frame comes
            spans.append((int(r.received_ns[0]), int(r.received_ns[-1])))
    # Split by the clock: each part holds about a second of what was received (the recorder checks the
    # time as it writes, and it reads its socket ten times a second: 1.13 s seen), and the next part
    # goes on from there (a loaded machine may lose frames on the way, not the split).
    assert sum(counts) >= 150 and min(counts[:-1]) >= 20, counts
    for (a0, a1), (b0, _) in zip(spans, spans[1:]):
        assert a1 - a0 <= 1.5e9 and 0 < b0 - a1 < 0.5e9, spans


def test_what_is_not_a_recording_is_one_clear_error(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    with pytest.raises(HanimError, match="not a frame recording"):
        recording.read(junk)
    with pytest.raises(HanimError, match="cannot read the recording"):
        recording.read(tmp_path / "absent.mcap")


def test_replay_serves_a_recording_to_clients_as_it_was(live, tmp_path):
    """A recording replayed by hanim-replay and recorded again by a client holds the same frames
    (orientations, status, sample counters, in order), at the recorded pace."""
    first = tmp_path / "first.mcap"
    rec = _record(live, first, "--duration", "1.5")
    _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    port = free_ports(1)
    replay = subprocess.Popen([str(BIN / "hanim-replay"), str(first), "--port", str(port), "--loop", "-q"])
    try:
        wait_port(port)
        second = tmp_path / "second.mcap"
        t0 = time.monotonic()
        rec = _record(port, second, "--duration", "2.5")  # the 1.5 s recording, and again from its start
        _, err = rec.communicate(timeout=30)
        assert rec.returncode == 0, err
        assert time.monotonic() - t0 >= 2.3  # real time, not as fast as possible
    finally:
        replay.send_signal(signal.SIGINT)
        assert replay.wait(10) == 0
    a, b = recording.read(first), recording.read(second)
    assert b.layout.names == a.layout.names

    def payload(f):  # the datagram but its sequence number and timestamp, which a replay sets anew
        return f.raw[:6] + f.raw[10:14] + f.raw[22:]

    recorded = {payload(f) for f in a.frames}
    matched = sum(payload(f) in recorded for f in b.frames)
    assert matched == len(b.frames) and len(b.frames) >= 200, (matched, len(b.frames))
    assert np.all(np.diff([f.seq for f in b.frames]) > 0)


def test_a_raw_sensor_recording_replays_bit_exact_through_estimation(tmp_path):
    """hanim-sim live into a hanim-serve, and the same samples captured raw then replayed into another:
    both servers send, bit for bit, the estimates the raw samples give (computed here, offline);
    which instant's estimate a frame carries can differ by a sample's lateness, nothing else."""
    base = free_ports(47)
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0

    def serve(sensor_port: int, port: int) -> Process:
        p = Process("hanim-serve", "--port", port, "--sensor-port", sensor_port, "--calibration", cal)
        p.wait_line("listening on")
        return p

    def sims(*ports: int) -> None:
        """The same 3 s of samples sent to each port at once (hanim-sim is deterministic)."""
        done = run_together(*(["hanim-sim", "--motion", "arm-raise", "--count", "300", "--port", port, "-q"]
                              for port in ports))
        assert [d.returncode for d in done] == [0] * len(ports), [d.stderr for d in done]

    def record(server: Process, port: int, out: Path) -> Process:
        rec = Process("hanim-record", "--server", f"127.0.0.1:{port}", "-o", out)
        rec.wait_line("streaming from")
        return rec

    # A, live, and B, the same samples captured raw from the sensor ports, side by side.
    raw = tmp_path / "raw.mcap"
    a_serve = serve(base, base + 15)
    b_rec = Process("hanim-record", "--sensor-port", base + 16, "-o", raw)
    try:
        a_rec = record(a_serve, base + 15, tmp_path / "a.mcap")
        b_rec.wait_line("recording sensor datagrams on UDP")
        sims(base, base + 16)
        a_serve.wait_line(r"sensor \d+ \(\w+\) is stale")  # every frame of the samples has gone out
        b_rec.wait_line(" 2250 sensor datagrams recorded")  # 300 instants of 15 sensors, two samples a datagram
        assert a_rec.stop()[0] == 0
        assert b_rec.stop()[0] == 0
    finally:
        a_serve.stop()
        b_rec.stop()
    captured = recording.read_sensors(raw)
    assert captured.complete and len(captured.datagrams) >= 300
    # C: the raw recording replayed into a second server.
    c_serve = serve(base + 31, base + 46)
    try:
        c_rec = record(c_serve, base + 46, tmp_path / "c.mcap")
        r = subprocess.run([str(BIN / "hanim-replay"), str(raw), "--sensor-port", str(base + 31), "-q"], timeout=60)
        assert r.returncode == 0
        c_serve.wait_line(r"sensor \d+ \(\w+\) is stale")
        assert c_rec.stop()[0] == 0
    finally:
        c_serve.stop()

    # The estimates themselves, computed here from the raw capture: each sample through a decoder
    # and a sensor bank with the server's calibration and estimator, one sample at a time.
    from hanim_tools.marg.bank import SensorBank
    from hanim_tools.marg.calibration import loads
    from hanim_tools.marg.frames import Decoder
    from hanim_tools.mutup.hub import _STRAGGLER_WINDOW as WINDOW

    bank = SensorBank(loads(cal.read_text()), 100.0, n_sensors=15)
    decoders = {}
    truth: dict[tuple[int, int], bytes] = {}
    for k, _, data in captured.datagrams:
        for smp in decoders.setdefault(k, Decoder()).feed(data):
            q = bank.update([smp.sensor], [smp.counts])[0]
            truth[(smp.counter, smp.sensor)] = np.asarray(q, dtype=np.float32).tobytes()

    def check(path) -> float:
        """Every orientation a server sent is an estimate of that sensor at that instant or, for a
        sample that came after its instant's frame had gone, at one of the few before. A server that
        drops a sample (one too late for its straggler window: a starved machine) rightly diverges
        from there for that sensor, so each sensor is checked up to its first divergence. Returns
        the share of what was checked that rode on its own instant."""
        on_time = total = 0
        diverged: set[int] = set()
        for f in recording.read(path).frames:
            sent = records(f.raw)  # the float32 values as the server sent them
            for i, k in enumerate(np.flatnonzero(f.present)):
                if f.status[k] & 0x0D or int(k) in diverged:  # stale, not seen yet or invalid: no fresh estimate
                    continue
                value = sent["q"][i].tobytes()
                if truth.get((f.counter, int(k))) == value:
                    on_time += 1
                elif not any(truth.get(((f.counter - d) & 0xFFFF, int(k))) == value for d in range(1, WINDOW)):
                    diverged.add(int(k))
                    continue
                total += 1
        # On an idle machine nothing diverges; most of the take is proven bit for bit in any case.
        assert total >= 0.6 * 300 * 15, (path.name, total, sorted(diverged))
        return on_time / total

    # Most estimates ride on their own instant: on an idle machine over 80%; a starved one (two busy
    # loops beside a suite) delivers samples in bursts, and more ride on an instant before (seen: 68%).
    assert check(tmp_path / "a.mcap") > 0.5  # the live run
    assert check(tmp_path / "c.mcap") > 0.5  # the replay
    with pytest.raises(HanimError, match="a raw sensor recording"):
        recording.read(raw)


def _small_disk():
    """A disk that fills at 100 KB: writing past it fails (EFBIG), as a full disk's ENOSPC does."""
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))


def test_a_full_disk_ends_the_recording_in_one_line_and_leaves_it_readable(live, tmp_path):
    out = tmp_path / "full.mcap"
    done = subprocess.run([str(BIN / "hanim-record"), "--server", f"127.0.0.1:{live}", "-o", str(out),
                           "--duration", "60"], capture_output=True, text=True, timeout=90, preexec_fn=_small_disk)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    errors = [x for x in done.stderr.splitlines() if ": error: " in x]
    assert len(errors) == 1 and "cannot write the recording" in errors[0], done.stderr
    r = recording.read(out)
    assert len(r.frames) > 100 and r.bad_frames == 0  # what reached the disk reads back


def test_a_full_disk_ends_a_raw_recording_in_one_line(tmp_path):
    base = free_ports(15)
    out = tmp_path / "raw.mcap"
    rec = subprocess.Popen([str(BIN / "hanim-record"), "--sensor-port", str(base), "-o", str(out)],
                           stderr=subprocess.PIPE, text=True, preexec_fn=_small_disk)
    try:
        while "recording sensor datagrams" not in rec.stderr.readline():  # it listens
            assert rec.poll() is None
        sim = subprocess.run([str(BIN / "hanim-sim"), "--motion", "fast", "--duration", "30", "--speed", "0",
                              "--port", str(base), "-q"], timeout=60)
        assert sim.returncode == 0
        _, err = rec.communicate(timeout=20)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 2 and "Traceback" not in err, err
    assert "cannot write the recording" in err
    assert len(recording.read_sensors(out).datagrams) > 100


def test_a_recorder_with_a_duration_ends_when_its_time_is_up_with_no_server(tmp_path):
    """Issues 31 and 32: hanim-record --duration 2 with no server (or one that sends no frame) ran until
    killed. Its time is up ten seconds after the start when no frame has come (the first frame's wait,
longer than its duration); the refused connection is
    named once, with the hint to start hanim-serve, not once a second."""
    from .helpers import free_ports

    port = free_ports(1)
    out = tmp_path / "x.mcap"
    began = time.monotonic()
    r = subprocess.run([str(BIN / "hanim-record"), "--server", f"127.0.0.1:{port}", "-o", str(out), "--duration", "2"],
                       capture_output=True, text=True, timeout=60)
    took = time.monotonic() - began
    assert r.returncode == 0, r.stderr
    assert "no frames arrived" in r.stderr and not out.exists()
    assert took >= 10.0  # no frame: the duration, or the first frame's wait (10 s) if that is longer
    assert r.stderr.count("is hanim-serve running there?") == 1, r.stderr


def test_a_short_recording_waits_for_a_server_that_lets_it_in_late(tmp_path, monkeypatch):
    """A "--duration 2" recorder whose first frame came later than 2 s after its start (a loaded machine, a
    server letting a crowd in) ended with nothing recorded. It now waits for its first frame up to
    FIRST_FRAME_WAIT (10 s; 3 s here), then records its duration from that frame."""
    import asyncio

    from hanim_tools.mutup.server import MutupServer
    from hanim_tools.recording import recorder as R

    from .helpers import client, make_config, run, Sensors

    monkeypatch.setattr(R, "FIRST_FRAME_WAIT", 3.0)
    cfg, base, port = make_config(reset_delay=0)
    out = R.PartedOutput(tmp_path / "late.mcap")

    duration = 0.2

    async def main():
        rec = client(port, name="recorder")
        job = asyncio.ensure_future(R.record_frames(rec, out, duration=duration))
        await asyncio.sleep(duration + 0.05)  # what is tested: the duration passes with no server
        async with MutupServer(cfg, []), Sensors(base, motion="walk"):  # the server starts after the duration
            frames = await asyncio.wait_for(job, 10)
        await rec.close()
        out.close()
        return frames

    frames = run(main())
    rec = recording.read(tmp_path / "late.mcap")
    assert frames == len(rec.frames) > 10  # the duration at 100 Hz (20 frames), from the first frame
    assert (rec.frames[-1].timestamp_us - rec.frames[0].timestamp_us) / 1e6 > duration - 0.05


def test_ground_truth_is_read_for_the_arrays_the_clip_takes(tmp_path):
    """Issue 31, item 14: exporting an hour of hanim-sim's truth peaked at 1.59 GB, every array of the
    file decompressed (the sensors' counts and orientations the clip never uses: 1.1 GB of it); now
    about 0.5 GB. Here two minutes: the reader's peak stays below the arrays it does not take."""
    import tracemalloc

    out = tmp_path / "truth.npz"
    subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--motion", "walk", "--duration", "120", "--out", str(out),
                    "-q"], check=True, timeout=120)
    with np.load(out) as npz:
        unused = sum(npz[k].nbytes for k in ("q_sensor", "q_segment", "gyr", "acc", "mag", "counts"))
    tracemalloc.start()
    try:
        clip = load_clip(str(out))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert clip.frames == 12000 and clip.translation is not None
    assert peak < unused, (peak, unused)
