"""MUTUP end to end on loopback: sim -> serve -> several clients, and what peers can do to it."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.marg import sim
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.server import MutupServer

from .helpers import (BIN, Frames, Process, Sensors, client, collect, free_ports, loopback, make_config, run,
                      serving, until)


@pytest.mark.parametrize("layout", ["sensor", "compact"])
def test_full_pipeline_with_the_command_line_tools(tmp_path, layout):
    """hanim-sim -> hanim-serve -> three hanim-stream clients; after a reset the joint rotations
    match the simulated motion (stated tolerance: l_shoulder within 4 degrees RMS, 10 for 99.5% of frames), with the
    21-byte and with the 16-byte (compact) samples."""
    base = free_ports(16)
    port = base + 15
    truth, cal = tmp_path / "truth.npz", tmp_path / "cal.json"
    # The wearer stands 2 s in the default pose: hanim-stream --reset asks once all sensors are live, and
    # the server takes the reset after its 1 s countdown.
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--hold", "2", "--no-send", "--out",
                           str(truth), "--calibration-out", str(cal)], timeout=60).returncode == 0
    serve = Process("hanim-serve", "--port", port, "--sensor-port", base, "--calibration", cal, "--status-interval",
                    "1", "--layout", layout, "--reset-delay", "1")
    streams = []
    try:
        serve.wait_line("listening on")
        for k in range(3):
            out = tmp_path / f"events{k}.jsonl"
            args = ["--server", f"127.0.0.1:{port}", "--events", "--format", "jsonl", "-o", out, "--name", f"client{k}"]
            streams.append((Process("hanim-stream", *args, *(["--reset"] if k == 0 else [])), out))
            serve.wait_line(rf"client \d+ \(client{k}, .*\) streaming to")
        simp = subprocess.run([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--hold", "2", "--port", str(base),
                               "--layout", layout], timeout=60)
        assert simp.returncode == 0
        serve.wait_line(r"sensor \d+ \(\w+\) is stale")  # every frame of the motion has gone out
    finally:
        assert [s.stop()[0] for s, _ in streams] == [0] * len(streams)
        rc, log = serve.stop()
        assert rc == 0
    assert "clients 3" in log and "Traceback" not in log
    with np.load(truth) as t:
        q_local = t["q_local"]
    for _, out in streams:
        state: dict[str, list[float]] = {}
        errs, angles = [], []
        lines = [json.loads(line) for line in out.read_text().splitlines()]
        seen = {"frames": len(lines), "calibrated": sum(1 for o in lines if o["calibrated"]),
                "stale": sum(1 for o in lines if o["stale"])}
        for obj in lines:
            state.update(obj["set_rotation"])
            if not obj["calibrated"] or obj["stale"]:
                continue
            r = state["hanim_l_shoulder"]
            q = quat.from_axis_angle(np.array(r[:3]), r[3])
            errs.append(np.degrees(quat.angle_between(q, q_local[obj["counter"] % len(q_local), 9])))
            angles.append(np.degrees(r[3]))
        errs = np.array(errs)
        # most of the 1000 frames: calibrated from about 1 s on (about 895 live and calibrated, quiet or beside
        # three busy loops); the suite's own load once left 616 (frames lost or stale, the reset taken in the
        # standing start all the same: the errors pytest showed were under half a degree)
        assert len(errs) > 500, seen
        # Under load a sensor's datagram can miss its instant's deadline: that frame carries the sensor's
        # previous estimate (the arm turns about 1 degree per 10 ms), so the bound is on all but a few frames.
        assert np.sqrt(np.mean(errs**2)) < 4.0 and np.percentile(errs, 99.5) < 10.0 and errs.max() < 20.0
        assert 85.0 < max(angles) < 95.0  # the arm really went up, by 90 degrees


def test_join_leave_limits_and_killed_clients():
    async def main():
        async with serving(max_clients=3) as (server, base, port), Sensors(base):
            a = Frames(client(port, name="a"))  # a stays through all of it
            await a.until(30)
            # b joins and leaves mid-stream
            assert len(await collect(client(port, name="b"), 50)) >= 50
            # the limit: two more fill the server, the next one is told it is busy
            c1, c2 = Frames(client(port, name="c1")), Frames(client(port, name="c2"))
            await c1.until(5)
            await c2.until(5)
            over = client(port, name="over", reconnect=False)
            with pytest.raises(HanimError, match=r"refused us \(busy\): the server is full"):
                async for _ in over.frames():
                    pass
            assert server.stats.busy >= 1
            await c1.close()
            await c2.close()
            await until(lambda: server.status().clients == 1, what="c1 and c2 gone")
            # a killed client (a real process, SIGKILL) frees its slot
            proc = Process("hanim-stream", "--server", f"127.0.0.1:{port}")
            await until(lambda: server.status().clients == 2, what="hanim-stream streaming")
            proc.proc.kill()
            proc.wait()
            await until(lambda: server.status().connections == 1, what="the killed client dropped")
            await a.until(len(a.items) + 50)
            return await a.close(), a.client

    frames_a, a = run(main())
    # a was undisturbed by the others: no gaps, nothing old or bad
    assert len(frames_a) > 100
    assert a.receiver.gaps == 0 and a.receiver.old == 0 and a.receiver.bad == 0


def test_a_silent_sensor_becomes_stale():
    async def main():
        async with serving() as (server, base, port):
            sensors = Sensors(base)
            got = Frames(client(port))
            feed = asyncio.ensure_future(sensors.run())
            await got.until(lambda fs: any(f.status[4] == 0 for f in fs[5:]))  # it was fresh...
            sensors.sensors.remove(4)  # sensor 4 goes silent
            await got.until(lambda fs: fs[-1].status[4] & D.STATUS_STALE)  # ...and goes stale
            # ...and stays so, its neighbours not: 20 frames in a row (a starved test process, whose loop
            # sends the samples, can leave every sensor stale for a moment first)
            await got.until(lambda fs: len(fs) >= 20 and all(f.status[4] & D.STATUS_STALE
                                                             and not f.status[3] & D.STATUS_STALE for f in fs[-20:]))
            feed.cancel()
            sensors.close()
            return await got.close()

    frames = run(main())
    assert frames[-1].status[4] & D.STATUS_STALE
    assert any(all(f.status[4] & D.STATUS_STALE and f.status[3] == 0 for f in frames[k:k + 20])
               for k in range(len(frames) - 19))  # its neighbour live beside it, 20 frames in a row


def test_a_restarted_server_gets_its_clients_back():
    async def main():
        cfg, base, port = make_config()
        async with Sensors(base):
            server = MutupServer(cfg)
            await server.start()
            got = Frames(client(port))
            await got.until(20)
            await server.close()
            async with MutupServer(cfg) as server2:
                await until(lambda: server2.stats.datagrams_out > 100, what="the second server streaming to it")
                await got.close()
                return got.client

    c = run(main())
    assert c.stats.reconnects >= 1 and c.stats.connects >= 2


def test_authentication_end_to_end():
    async def main():
        async with serving(secret=b"s3cret") as (server, base, port), Sensors(base):
            good = await collect(client(port, secret=b"s3cret"), 50)
            bad = client(port, secret=b"wrong", reconnect=False)
            with pytest.raises(HanimError, match=r"refused us \(auth\): authentication failed"):
                async for _ in bad.frames():
                    pass
            none = client(port, reconnect=False)
            with pytest.raises(HanimError, match="shared secret"):
                async for _ in none.frames():
                    pass
            return good, server.stats.protocol_errors

    good, errors = run(main())
    assert len(good) >= 50 and errors >= 1


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(["sensor", "data", "tcp", "tcp-big"]), st.binary(max_size=300)),
                min_size=1, max_size=12))
def test_fuzzing_the_server_it_keeps_serving(attacks):
    async def main():
        async with serving(handshake_timeout=0.5) as (server, base, port), Sensors(base):
            got = Frames(client(port))
            await got.until(5)
            udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for kind, data in attacks:
                if kind == "sensor":
                    udp.sendto(data or b"\x00", ("127.0.0.1", base + 3))
                elif kind == "data":
                    udp.sendto(data or b"\x00", ("127.0.0.1", port))
                else:
                    try:
                        r, w = await asyncio.open_connection("127.0.0.1", port)
                        w.write(data if kind == "tcp" else b"\xff\xff" + data)
                        await w.drain()
                        w.close()
                    except OSError:
                        pass
            udp.close()
            await got.until(len(got.items) + 40)  # the honest client keeps receiving
            alive = server.status()
            await got.close()
            return alive

    assert run(main()).samples > 0


def test_multicast_transport():
    async def main():
        async with serving(multicast="239.255.42.7") as (server, base, port), Sensors(base):
            c = client(port, multicast=True)
            frames = await collect(c, 60)
            return frames, c

    frames, c = run(main())
    assert c.multicast_joined and len(frames) >= 60
    # Every frame came twice (unicast and multicast) and the copy was dropped as old.
    assert c.receiver.old > 0.8 * c.receiver.received


@pytest.mark.parametrize("batched", [True, False])
def test_fanout_reaches_every_address(batched):
    from hanim_tools.mutup.fanout import Fanout

    with loopback(40) as (sender, receivers):
        fan = Fanout(sender)
        fan.enabled = fan.enabled and batched
        addrs = [r.getsockname() for r in receivers]
        for k in range(3):
            data = bytes([k]) * (100 + k)
            assert fan.send(data, addrs) == (40, 0)
            assert all(r.recv(4096) == data for r in receivers)
        assert fan.send(b"x", []) == (0, 0)


def test_any_skeleton_streams_end_to_end():
    """A server for a four-joint skeleton (a small suit): the client decodes four sensors and the
    driver solves the pose for the skeleton the welcome names, not the 15 joints."""
    from hanim_tools.stream import stream

    names, parents = ("HumanoidRoot", "vl5", "skullbase", "l_shoulder"), (-1, 0, 1, 1)
    thesis = [0, 7, 8, 9]  # the simulated sensors that play these joints

    rec = sim.simulate(sim.builtin_motion("arm-raise"), duration=8.0)
    rec.counts = rec.counts.copy()
    rec.counts[:, :4] = rec.counts[:, thesis]

    async def main():
        async with serving(names=names, parents=parents) as (server, base, port), \
                Sensors(base, sensors=range(4), rec=rec):
            got = []
            c = client(port)
            async for f in stream(c):
                got.append(f)
                if len(got) >= 60 and not f.stale:
                    break
            return got, c

    got, c = run(main())
    assert c.layout.names == names and c.layout.parents == parents
    assert all(f.rotations.shape == (4, 4) and f.local.shape == (4, 4) for f in got)
    assert not got[-1].stale and c.receiver.bad == 0


def test_the_data_plane_thread_sends_every_frame_and_skips_the_old_when_behind():
    """The fan-out runs in a thread of its own: what it is handed reaches every address, counted; a
    thread behind by more than BACKLOG items of a performer skips its older ones (counted as dropped) instead of
    sending seconds-old poses."""
    from hanim_tools.mutup import fanout

    with loopback(5) as (sender, receivers):
        addrs = tuple(r.getsockname() for r in receivers)
        plane = fanout.FanoutThread(sender)
        stamps = []
        plane.on_sent = lambda frames, ns: stamps.append((frames, ns))
        plane.submit((b"one", b"two"), addrs)
        assert all([r.recv(64), r.recv(64)] == [b"one", b"two"] for r in receivers)
        plane.close()
        assert plane.counts() == (10, 0) and stamps and stamps[0][0] == (b"one", b"two")
        # behind: 20 items of performer 0 queued at once, and one of performer 1 among them: the BACKLOG
        # newest of performer 0 go, and performer 1's one
        for k in range(20):
            plane._queue.put(((bytes([k]),), addrs, 0))
            if k == 3:
                plane._queue.put(((b"p1",), addrs, 1))
        items = plane._take()
        assert [f[0] for f, _, _ in items] == [b"p1"] + [bytes([k]) for k in range(20 - fanout.BACKLOG, 20)]
        assert plane.counts() == (0, (20 - fanout.BACKLOG) * 5) and plane.skipped == 20 - fanout.BACKLOG
