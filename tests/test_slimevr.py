"""SlimeVR trackers in: emulated trackers (tests/slimevr_emulator.py, written from the firmware's
protocol) against hanim-serve's SlimeVR input: handshake, several sensors per tracker, assignment by
file and by a client, loss and reconnect, a tracker's reset button, hostile datagrams."""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import time

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.adapters import slimevr, trackers
from hanim_tools.adapters.slimevr_input import SlimeVRInput
from hanim_tools.errors import HanimError
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN, STATUS_STALE
from hanim_tools.mutup.server import MutupServer, ServerConfig
from hanim_tools.skeleton import ANDY15_NAMES

from .helpers import Process, free_ports, until
from .slimevr_emulator import EmulatedTracker

MAC_A = bytes.fromhex("AABBCC000001")
MAC_B = bytes.fromhex("AABBCC000002")


def _q(axis, angle) -> tuple:
    return tuple(quat.from_axis_angle(np.array(axis, dtype=float), angle))


def test_the_parser_reads_what_the_firmware_sends_and_survives_anything():
    tr = EmulatedTracker(MAC_A, 2)
    try:
        number, (hs,) = slimevr.parse(tr.handshake())
        assert number == 0 and hs.mac == "AA:BB:CC:00:00:01" and hs.firmware == "0.6.1" and hs.protocol == 21
        number, (rot,) = slimevr.parse(tr.rotation(1, (0.5, 0.5, 0.5, 0.5)))
        assert number == 1 and rot.sensor == 1 and np.allclose(rot.quat, (0.5, 0.5, 0.5, 0.5))
        _, (info,) = slimevr.parse(tr.sensor_info(1))
        assert info == slimevr.SensorInfo(1, 1, 16)
        # A bundle of two rotations (type 100: u16 length, then type u32 + payload each).
        parts = [struct.pack(">I", 17) + struct.pack(">BBffffB", s, 1, 0, 0, 0, 1, 0) for s in (0, 1)]
        bundle = struct.pack(">IQ", 100, 7) + b"".join(struct.pack(">H", len(p)) + p for p in parts)
        number, rots = slimevr.parse(bundle)
        assert number == 7 and [r.sensor for r in rots] == [0, 1]
    finally:
        tr.close()
    # NaN or zero quaternions are dropped, not passed on; short or overrunning packets raise ValueError.
    assert slimevr.parse(struct.pack(">IQBBffffB", 17, 2, 0, 1, float("nan"), 0, 0, 1, 0))[1] == []
    assert slimevr.parse(struct.pack(">IQBBffffB", 17, 2, 0, 1, 0, 0, 0, 0, 0))[1] == []
    for bad in (b"", b"\x00\x00\x00\x11", struct.pack(">IQB", 17, 1, 0),
                struct.pack(">IQH", 100, 1, 500) + b"x" * 10, struct.pack(">IQ", 3, 0) + b"\x00" * 5):
        with pytest.raises(ValueError):
            slimevr.parse(bad)


def test_tracker_set_handshakes_acks_and_drops_what_it_should():
    ts = trackers.TrackerSet(ANDY15_NAMES, {("AA:BB:CC:00:00:01", 1): "l_elbow"})
    tr = EmulatedTracker(MAC_A, 2)
    addr = ("10.0.0.5", 5000)
    try:
        assert ts.feed(tr.rotation(1, (1, 0, 0, 0)), addr, 0.0) == [] and ts.stats.unknown == 1
        assert ts.feed(tr.handshake(), addr, 0.0) == [(slimevr.HANDSHAKE_REPLY, addr)]
        (ack,) = ts.feed(tr.sensor_info(1), addr, 0.1)
        assert ack == (struct.pack(">IBB", 15, 1, 1), addr)  # what the firmware reads at byte 4
        q = _q((1, 0, 0), 0.7)
        ts.feed(tr.rotation(1, q), addr, 0.1)
        old = struct.pack(">IQBBffffB", 17, 1, 1, 1, 0, 0, 0, 1, 0)  # packet number 1 again: out of order
        ts.feed(old, addr, 0.11)
        assert ts.stats.out_of_order == 1
        quats, seen, live = ts.joint_state(0.15)
        k = ANDY15_NAMES.index("l_elbow")
        assert seen[k] and live[k] and np.allclose(quats[k], q) and seen.sum() == 1
        assert not ts.joint_state(0.5)[2][k]  # stale after 200 ms
        ts.feed(b"\xff" * 3, addr, 0.2)
        assert ts.stats.bad == 1
        with pytest.raises(HanimError, match="no joint"):
            ts.assign(("AA:BB:CC:00:00:01", 0), "tail")
    finally:
        tr.close()


def _board(k: int) -> EmulatedTracker:
    return EmulatedTracker(bytes.fromhex("0000CC") + k.to_bytes(3, "big"))


def test_the_board_table_cannot_be_filled_for_good_nor_heartbeats_amplify():
    """Issue 21, item 9: 100 handshakes from 100 ports filled the 64-board table for good (a real tracker
    refused 60 s later), and heartbeats sent back 25 KB for 4.9 KB received."""
    ts = trackers.TrackerSet(ANDY15_NAMES, {("AA:BB:CC:00:00:02", 0): "l_elbow"})
    junk, more = [_board(k) for k in range(100)], [_board(100 + k) for k in range(100)]
    real, known = EmulatedTracker(MAC_A), EmulatedTracker(MAC_B)
    bytes_in = bytes_out = 0
    try:
        # one address, 100 source ports: the handshake rate and the per-address limit hold it to 16 boards
        for k, b in enumerate(junk):
            hello = b.handshake()
            bytes_in += len(hello)
            bytes_out += sum(len(d) for d, _ in ts.feed(hello, ("10.0.0.66", 20000 + k), 0.0))
        assert len(ts.devices) == 16 and ts.stats.handshakes_limited >= 60
        # 100 addresses, one handshake each: the table fills (64), and a new tracker must wait ...
        for k, b in enumerate(more):
            hello = b.handshake()
            bytes_in += len(hello)
            bytes_out += sum(len(d) for d, _ in ts.feed(hello, (f"10.0.1.{k}", 30000), 0.1))
        assert len(ts._by_ident) == trackers.MAX_DEVICES
        assert ts.feed(real.handshake(), ("10.0.0.5", 5000), 0.5) == [] and ts.stats.refused > 0
        # ... but an assigned MAC gets in at once, in place of a board nobody assigned
        assert ts.feed(known.handshake(), ("10.0.0.6", 5000), 0.5) == [(slimevr.HANDSHAKE_REPLY, ("10.0.0.6", 5000))]
        for t in np.arange(0.5, 60.0, 0.5):
            bytes_out += sum(len(d) for d, a in ts.tick(t) if a[0] != "10.0.0.6")
        # the junk sent nothing after its handshake: one heartbeat each at most, never more bytes than it sent
        assert bytes_out <= bytes_in
        # lost after 3 s, forgotten after 30: the new tracker gets in 4 s on (60 s before: still refused)
        ts2 = trackers.TrackerSet(ANDY15_NAMES)
        for k, b in enumerate(junk):
            ts2.feed(b.handshake(), (f"10.0.1.{k}", 30000), 0.0)
        assert ts2.feed(real.handshake(), ("10.0.0.5", 5000), 1.0) == []
        assert ts2.feed(real.handshake(), ("10.0.0.5", 5000), 4.0) == [(slimevr.HANDSHAKE_REPLY, ("10.0.0.5", 5000))]
        ts2.feed(real.rotation(0, (1, 0, 0, 0)), ("10.0.0.5", 5000), 39.0)
        ts2.tick(40.0)
        assert len(ts2._by_ident) == 1 and ts2.stats.forgotten == trackers.MAX_DEVICES
    finally:
        for b in [*junk, *more, real, known]:
            b.close()


def test_a_packet_number_cannot_freeze_a_tracker():
    """Issue 21, item 10: one spoofed heartbeat numbered 2^64-1 kept a joint stale for 32.8 s."""
    ts = trackers.TrackerSet(ANDY15_NAMES, {(MAC_A.hex(":").upper(), 0): "l_elbow"})
    tr, addr, k = EmulatedTracker(MAC_A), ("10.0.0.5", 5000), ANDY15_NAMES.index("l_elbow")
    try:
        ts.feed(tr.handshake(), addr, 0.0)
        t = 0.0

        def run(seconds: float) -> list[bool]:
            nonlocal t
            live = []
            for _ in range(int(seconds * 100)):
                t += 0.01
                ts.feed(tr.rotation(0, (1, 0, 0, 0)), addr, t)
                live.append(bool(ts.joint_state(t)[2][k]))
            return live

        assert all(run(0.5)[1:])
        ts.feed(struct.pack(">IQ", 0, 2 ** 64 - 1), addr, t)  # one forged heartbeat
        assert all(run(0.5)) and ts.stats.jumps == 1  # not taken: the tracker never goes stale
        for n in (2 ** 63, 2 ** 63 + 1):  # two forged, the second going on from the first: taken
            ts.feed(struct.pack(">IQ", 0, n), addr, t)
        live = run(1.0)
        # its own packets are followed again after RESYNC (0.2 s): stale for a moment at most
        assert ts.stats.resyncs == 2 and live[-1] and sum(live) >= 95  # the forged pair, then its own
        tr.number = 0  # the firmware restarted without a handshake: its numbers start again
        live = run(1.0)
        assert all(live[30:]) and ts.stats.resyncs == 3
    finally:
        tr.close()


def test_a_mac_takeover_is_logged_shown_and_refused_when_pinned(caplog):
    """Issue 21, item 11: a handshake with another tracker's MAC from a new port took over its joint
    silently (71 of 71 frames carried the attacker's rotation)."""
    mac = MAC_A.hex(":").upper()
    real, fake = EmulatedTracker(MAC_A), EmulatedTracker(MAC_A)
    a, b, k = ("10.0.0.5", 5000), ("10.0.0.99", 6000), ANDY15_NAMES.index("l_elbow")
    try:
        for pin in (False, True):
            ts = trackers.TrackerSet(ANDY15_NAMES, {(mac, 0): "l_elbow"}, pin=pin)
            ts.feed(real.handshake(), a, 0.0)
            ts.feed(real.rotation(0, (1, 0, 0, 0)), a, 0.5)
            with caplog.at_level(logging.WARNING):
                caplog.clear()
                took = ts.feed(fake.handshake(), b, 1.0)
            assert ts.stats.takeovers == 1 and "10.0.0.5:5000" in caplog.text and "10.0.0.99:6000" in caplog.text
            ts.feed(fake.rotation(0, _q((0, 0, 1), 1.0)), b, 1.01)
            ts.feed(real.rotation(0, (1, 0, 0, 0)), a, 1.02)
            q = ts.joint_state(1.03)[0][k]
            if not pin:  # taken, but said on the log and on the page
                assert took and np.allclose(q, _q((0, 0, 1), 1.0))
                assert "moved from 10.0.0.5:5000" in ts.trackers(1.1)[0]["warning"]
            else:  # refused: the real tracker keeps its joint until its address has been silent for 3 s
                assert took == [] and np.allclose(q, (1, 0, 0, 0)) and "pinned" in caplog.text
                assert ts.feed(fake.handshake(), b, 5.1) == [(slimevr.HANDSHAKE_REPLY, b)]
    finally:
        real.close()
        fake.close()


async def _drive(trackers, seconds, quats_of, stop=None):
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds and not (stop and stop()):
        now = time.monotonic()
        for tr in trackers:
            tr.step(now, quats_of(tr, now - start))
        k += 1
        await asyncio.sleep(max(0.0, start + k / 100 - time.monotonic()))


def test_trackers_drive_the_skeleton_through_the_server_and_survive_loss_and_reconnect(tmp_path):
    saved = tmp_path / "trackers.json"
    ks, ke, kh = (ANDY15_NAMES.index(n) for n in ("l_shoulder", "l_elbow", "skullbase"))

    async def main():
        base = free_ports(2)
        source = SlimeVRInput(bind="127.0.0.1", port=base + 1,
                              assignments={("AA:BB:CC:00:00:01", 0): "l_shoulder"}, save_path=saved)
        server = MutupServer(ServerConfig(port=base, layout="none", calibrated=True, estimator="slimevr",
                                          status_interval=60, panel_interval=0.2, reset_delay=0.3,
                                          assign_interval=0.0), [source])  # two assignments in a row
        await server.start()
        a = EmulatedTracker(MAC_A, 2, ("127.0.0.1", base + 1))  # one board, two IMUs (an extension)
        b = EmulatedTracker(MAC_B, 1, ("127.0.0.1", base + 1))
        client = MutupClient("127.0.0.1", base, name="page")
        frames = []
        got = asyncio.ensure_future(_collect(client, frames))
        qa0, qa1, qb0 = _q((1, 0, 0), 0.4), _q((0, 1, 0), 0.9), _q((0, 0, 1), -0.6)

        def quats(tr, t):
            return {0: qa0, 1: qa1} if tr is a else {0: qb0}

        out = {}

        def rows():
            return {r["id"]: r for r in (client.panel.rows if client.panel else [])}

        def last(test, n=6):
            """The newest ``n`` frames all pass ``test``."""
            return len(frames) >= n and all(test(f) for f in frames[-n:])

        # Each _drive sends at 100 Hz until what the step waits for has happened (its seconds: a deadline).
        started = time.monotonic()
        await _drive([a, b], 10.0, quats, lambda: len(frames) > 60 and len(rows()) == 3)
        out["welcome"] = client.layout
        out["panel1"] = client.panel
        # A client puts the extension (sensor 1 of A) on the left elbow and B on the head.
        await client.request_assign("AA:BB:CC:00:00:01/1", "l_elbow")
        await client.request_assign("AA:BB:CC:00:00:02/0", "skullbase")
        await _drive([a, b], 10.0, quats, lambda: last(lambda f: f.status[ke] == 0 and f.status[kh] == 0)
                     and a.heartbeats > 0)
        out["mark_assigned"] = len(frames)
        out["acked"] = (set(a.acked), set(b.acked), a.heartbeats > 0)
        # B goes silent (lost): its joint turns stale; A keeps streaming.
        await _drive([a], 10.0, quats, lambda: last(lambda f: f.status[kh] & STATUS_STALE))
        out["mark_b_silent"] = len(frames)
        await _drive([a], 10.0, quats, lambda: rows()["AA:BB:CC:00:00:02/0"]["state"] == "lost")
        out["panel_lost"] = client.panel
        # B comes back from a new port (a reboot): the same MAC, a new handshake, live again.
        b.close()
        b = EmulatedTracker(MAC_B, 1, ("127.0.0.1", base + 1))
        await _drive([a, b], 10.0, quats, lambda: last(lambda f: f.status[kh] == 0))
        out["mark_back"] = len(frames)
        # A's button asks for a yaw reset; the server counts down and resets every client.
        a.send(a.user_action(3))
        resets = []
        await _drive([a, b], 10.0, quats, lambda: resets.extend(client.take_resets()) or resets)
        out["resets"] = resets
        out["stats"] = source.trackers.stats
        out["seconds"] = time.monotonic() - started
        got.cancel()
        await client.close()
        a.close()
        b.close()
        await source.close()
        await server.close()
        return out, frames

    out, frames = asyncio.run(asyncio.wait_for(main(), 40))
    lay = out["welcome"]
    assert lay.names == ANDY15_NAMES and lay.calibrated is True and lay.estimator == "slimevr"
    # Before the client's assignment: only the file's tracker drives a joint; the others are listed unassigned.
    early = frames[50]
    assert early.status[ks] == 0 and np.allclose(early.quats[ks], _q((1, 0, 0), 0.4), atol=1e-6)
    assert early.status[ke] & STATUS_NOT_SEEN
    rows = {r["id"]: r for r in out["panel1"].rows}
    assert rows["AA:BB:CC:00:00:01/0"]["joint"] == "l_shoulder" and rows["AA:BB:CC:00:00:01/0"]["state"] == "live"
    assert rows["AA:BB:CC:00:00:01/1"]["assigned"] is False and rows["AA:BB:CC:00:00:02/0"]["assigned"] is False
    assert rows["AA:BB:CC:00:00:01/0"]["battery"] == pytest.approx(0.8)
    # After it: three joints, each with its own tracker's orientation; sensor info acknowledged, heartbeats.
    f = frames[out["mark_assigned"] - 5]
    for k, q in ((ks, _q((1, 0, 0), 0.4)), (ke, _q((0, 1, 0), 0.9)), (kh, _q((0, 0, 1), -0.6))):
        assert f.status[k] == 0 and np.allclose(f.quats[k], q, atol=1e-6)
    assert out["acked"] == ({0, 1}, {0}, True)
    saved_rows = json.loads(saved.read_text())["trackers"]
    assert {r["tracker"]: r["joint"] for r in saved_rows} == {
        "AA:BB:CC:00:00:01/0": "l_shoulder", "AA:BB:CC:00:00:01/1": "l_elbow", "AA:BB:CC:00:00:02/0": "skullbase"}
    # B silent: stale on its joint within the stale time, A unaffected; listed as lost after 3 s.
    silent = frames[out["mark_b_silent"] - 5]
    assert silent.status[kh] & STATUS_STALE and silent.status[ks] == 0 and silent.status[ke] == 0
    lost = {r["id"]: r["state"] for r in out["panel_lost"].rows}
    assert lost["AA:BB:CC:00:00:02/0"] == "lost" and lost["AA:BB:CC:00:00:01/0"] == "live"
    back = frames[out["mark_back"] - 5]
    assert back.status[kh] == 0 and np.allclose(back.quats[kh], _q((0, 0, 1), -0.6), atol=1e-6)
    assert out["stats"].reconnects >= 1
    # Frames flow at the server's rate while trackers are live (100 Hz; a loaded machine can delay some).
    assert len(frames) > 60 * out["seconds"]
    (reset,) = out["resets"]
    assert reset.kind == "yaw" and reset.by == "tracker AA:BB:CC:00:00:01"


async def _collect(client, frames):
    async for f in client.frames():
        frames.append(f)


def test_hostile_datagrams_are_counted_and_survived():
    async def main():
        base = free_ports(2)
        source = SlimeVRInput(bind="127.0.0.1", port=base + 1)
        server = MutupServer(ServerConfig(port=base, layout="none", calibrated=True, status_interval=60,
                                          sensor_sources=("127.0.0.1",)), [source])
        await server.start()
        import socket
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rng = np.random.default_rng(1)
        for _ in range(2000):
            s.sendto(rng.bytes(int(rng.integers(0, 80))), ("127.0.0.1", base + 1))
        for k in range(100):  # handshakes from 100 "devices" of one address: one device per address
            s.sendto(struct.pack(">IQiii", 3, 0, 1, 1, 1), ("127.0.0.1", base + 1))
        await until(lambda: source.trackers.stats.datagrams >= 2100, 10, "the flood read")
        tr = EmulatedTracker(MAC_A, 1, ("127.0.0.1", base + 1))
        await _drive([tr], 1.5, lambda t, _: {0: (1.0, 0.0, 0.0, 0.0)})
        ok = tr.connected
        stats = source.trackers.stats
        s.close()
        tr.close()
        await source.close()
        await server.close()
        return ok, stats

    ok, stats = asyncio.run(asyncio.wait_for(main(), 30))
    assert ok, "a real tracker still connects after the flood"
    assert stats.bad + stats.unknown > 1500 and stats.datagrams >= 2100


def test_hanim_serve_input_slimevr_from_the_command_line(tmp_path):
    base = free_ports(2)
    trackers = tmp_path / "trackers.json"
    trackers.write_text(json.dumps({"trackers": [{"tracker": "AA:BB:CC:00:00:01/0", "joint": "r_elbow"}]}))
    serve = Process("hanim-serve", "--input", "slimevr", "--port", base, "--tracker-port", base + 1, "--trackers",
                    trackers, "--reset-delay", "0")

    async def main():
        tr = EmulatedTracker(MAC_A, 1, ("127.0.0.1", base + 1))
        client = MutupClient("127.0.0.1", base, name="cli-test", reconnect=False)
        frames = []
        got = asyncio.ensure_future(_collect(client, frames))
        await _drive([tr], 2.0, lambda t, _: {0: _q((0, 1, 0), 0.3)})
        got.cancel()
        await client.close()
        tr.close()
        return frames, client.layout

    try:
        serve.wait_line("listening on")
        frames, layout = asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        rc, err = serve.stop()
    k = ANDY15_NAMES.index("r_elbow")
    live = [f for f in frames if f.status[k] == 0]
    assert len(live) > 50 and np.allclose(live[-1].quats[k], _q((0, 1, 0), 0.3), atol=1e-6)
    assert layout.calibrated is True
    assert rc == 0 and "Traceback" not in err
    assert "SlimeVR tracker AA:BB:CC:00:00:01 (firmware 0.6.1) connected" in err
    assert "nominal" not in err.lower()


def test_two_tracker_sets_on_one_port_each_a_performer():
    """--input slimevr with two performers: trackers go on "performer/joint"; each performer's frames carry
    its own trackers, and a tracker's reset button resets the performer it is on."""

    async def main():
        base = free_ports(2)
        source = SlimeVRInput(bind="127.0.0.1", port=base + 1,
                              assignments={("AA:BB:CC:00:00:01", 0): "alice/l_elbow",
                                           ("AA:BB:CC:00:00:02", 0): "bob/l_elbow"})
        server = MutupServer(ServerConfig(port=base, layout="none", calibrated=True, status_interval=60,
                                          performers=(("alice", 0), ("bob", 0)), reset_delay=0), [source])
        await server.start()
        a = EmulatedTracker(MAC_A, 1, ("127.0.0.1", base + 1))
        b = EmulatedTracker(MAC_B, 1, ("127.0.0.1", base + 1))
        client = MutupClient("127.0.0.1", base, name="both")
        frames = []
        got = asyncio.ensure_future(_collect(client, frames))
        qa, qb = _q((1, 0, 0), 0.5), _q((0, 0, 1), 1.0)
        await _drive([a, b], 1.5, lambda tr, t: {0: qa if tr is a else qb})
        b.send(b.user_action(2))  # bob's tracker button: a full reset of bob
        await _drive([a, b], 0.5, lambda tr, t: {0: qa if tr is a else qb})
        resets = client.take_resets()
        panel = client.panel
        with pytest.raises(HanimError, match="performer/joint"):
            source.assign("AA:BB:CC:00:00:01/0", "l_elbow")
        got.cancel()
        await client.close()
        a.close()
        b.close()
        await source.close()
        await server.close()
        return frames, resets, panel

    frames, resets, panel = asyncio.run(asyncio.wait_for(main(), 30))
    k = ANDY15_NAMES.index("l_elbow")
    last = {f.performer: f for f in frames}
    assert set(last) == {0, 1}
    assert np.allclose(last[0].quats[k], _q((1, 0, 0), 0.5), atol=1e-6) and last[0].status[k] == 0
    assert np.allclose(last[1].quats[k], _q((0, 0, 1), 1.0), atol=1e-6) and last[1].status[k] == 0
    assert [(r.kind, r.performer) for r in resets] == [("full", "bob")]
    assert {r["joint"] for r in panel.rows} == {"alice/l_elbow", "bob/l_elbow"}


def test_a_handshake_flood_from_one_address_keeps_no_real_tracker_there_out():
    """Issue 31, item 14: 100 handshakes from one address (its 16 boards full, none of them ever
    streaming) kept an unassigned tracker at the same address out for 27 s, until the flood's boards
    were forgotten. A board that shook hands and never sent a rotation makes room after a second."""
    ts = trackers.TrackerSet(ANDY15_NAMES)
    junk = [_board(k) for k in range(100)]
    real = EmulatedTracker(MAC_A)
    try:
        for k, b in enumerate(junk):
            ts.feed(b.handshake(), ("10.0.0.66", 20000 + k), k * 0.01)
        assert sum(d.addr[0] == "10.0.0.66" for d in ts.devices.values()) == 16
        admitted = None
        for t in np.arange(1.0, 30.0, 1.0):  # the tracker asks once a second, as the firmware does
            if ts.feed(real.handshake(), ("10.0.0.66", 5000), float(t)):
                admitted = float(t)
                break
        assert admitted is not None and admitted <= 3.0, admitted
        # a board that streams keeps its place: the flood again cannot push the real one out
        ts.feed(real.rotation(0, (1, 0, 0, 0)), ("10.0.0.66", 5000), admitted + 0.01)
        for k, b in enumerate(junk):
            ts.feed(b.handshake(), ("10.0.0.66", 21000 + k), admitted + 5.0 + k * 0.01)
        assert ts.devices[("10.0.0.66", 5000)].ident == "AA:BB:CC:00:00:01" and len(ts._by_ident) == 16
    finally:
        for b in [*junk, real]:
            b.close()
