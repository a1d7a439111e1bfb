"""The services under attack and faults, on loopback: each finding of the hardening review,
shown to hold (docs/security.md)."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import time

import pytest

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.server import MutupServer

from .helpers import BIN, Frames, Sensors, collect, collect_for, make_server, run, until


async def tcp_handshake(port: int, name: str = "attacker", secret: bytes | None = None):
    """A hand-driven client: connect, hello, wait for the welcome; the streams and the connection."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    conn = P.ClientConnection(name=name, secret=secret)
    welcome = None
    try:
        while welcome is None:
            data = await asyncio.wait_for(reader.read(4096), 5)
            assert data, "the server closed the connection"
            for ev in conn.receive(data):
                if isinstance(ev, E.Welcome):
                    welcome = ev
            writer.write(conn.data_to_send())
            await writer.drain()
    except BaseException:
        writer.transport.abort()
        writer.close()
        raise
    return reader, writer, conn, welcome


def test_no_udp_reflection_to_an_address_that_never_asked():
    """An attacker probes with the victim's source address (the victim's socket stands for the
    spoofed one) and answers pings on its own TCP link: the victim gets one token of probe size
    per interval at most, and never a frame."""
    async def main():
        server, base, port = make_server()
        await server.start()
        feeder = Sensors(base)
        feed = asyncio.ensure_future(feeder.run(3.0))
        honest = asyncio.ensure_future(collect_for(MutupClient("127.0.0.1", port, name="honest"), 2.5))
        reader, writer, conn, welcome = await tcp_handshake(port)
        victim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        victim.bind(("127.0.0.1", 0))
        victim.setblocking(False)
        sent = received = frames = 0
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            probe = conn.probe_datagram()
            victim.sendto(probe, ("127.0.0.1", welcome.udp_port))  # "spoofed": from the victim's address
            sent += len(probe)
            await asyncio.sleep(0.02)
            try:
                while True:
                    data = victim.recv(4096)
                    received += len(data)
                    frames += data[:4] == D.FRAME_MAGIC
            except BlockingIOError:
                pass
            try:  # answer pings, like a live attacker would
                data = await asyncio.wait_for(reader.read(4096), 0.001)
                conn.receive(data)
                writer.write(conn.data_to_send())
            except asyncio.TimeoutError:
                pass
        got = await honest
        writer.close()
        victim.close()
        await feed
        feeder.close()
        await server.close()
        return sent, received, frames, len(got), server.stats

    sent, received, frames, honest_frames, stats = run(main())
    assert frames == 0
    assert received <= sent  # never more bytes to the victim than were sent in its name
    assert received <= D.TOKEN_SIZE * (2.5 / 0.25 + 2)  # one token per 0.25 s at most
    assert honest_frames > 100  # the honest client streamed throughout (250 sent; 127 got on a starved machine)


def test_the_pre_login_pool_keeps_a_real_client_getting_in():
    """4 addresses x 16 connections that log in never and reconnect at once: a client that knows the
    secret still gets in, within a second, every time."""
    async def main():
        server, base, port = make_server(secret=b"k3y", max_clients=8, pending_per_address=4, max_pending=32)
        await server.start()
        feeder = Sensors(base)
        feeder.start()
        stop = asyncio.Event()

        async def hog(ip: str) -> None:
            while not stop.is_set():
                w = None
                try:
                    r, w = await asyncio.open_connection("127.0.0.1", port, local_addr=(ip, 0))
                    await asyncio.wait_for(r.read(1 << 16), 3)  # the challenge, then nothing until closed
                    await asyncio.wait_for(r.read(1 << 16), 3)
                except (OSError, asyncio.TimeoutError):
                    await asyncio.sleep(0.01)
                finally:
                    if w is not None:
                        w.transport.abort()

        hogs = [asyncio.ensure_future(hog(f"127.0.0.{a}")) for a in (2, 3, 4, 5) for _ in range(16)]
        await until(lambda: server.stats.busy + server.stats.pending_evicted > 20, what="the hogs filling the pool")
        times = []
        for _ in range(3):
            t0 = time.monotonic()
            c = MutupClient("127.0.0.1", port, name="legit", secret=b"k3y", reconnect=False)
            frames = c.frames()
            await asyncio.wait_for(frames.__anext__(), 5)
            times.append(time.monotonic() - t0)
            await c.close()
            await frames.aclose()
        stop.set()
        for h in hogs:
            h.cancel()
        await asyncio.gather(*hogs, return_exceptions=True)
        await feeder.stop()
        feeder.close()
        stats = server.stats
        await server.close()
        return times, stats

    times, stats = run(main())
    assert max(times) < 1.0, times
    assert stats.pending_evicted > 0  # the hogs, silent, made room for newcomers past their per-address cap


async def tcp_streaming(port: int, name: str = "reader"):
    """A hand-driven client through the whole handshake (its UDP address proven): the streams, the
    connection and its UDP socket. From here on it reads its control link only if the test does."""
    import socket

    reader, writer, conn, welcome = await tcp_handshake(port, name)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setblocking(False)
    loop = asyncio.get_running_loop()
    while conn.state is not P.State.STREAMING:
        udp.sendto(conn.probe_datagram(), ("127.0.0.1", welcome.udp_port))
        try:
            data = await asyncio.wait_for(loop.sock_recv(udp, 65536), 1.0)
        except asyncio.TimeoutError:
            continue
        if conn.token(data):
            writer.write(conn.data_to_send())
            await writer.drain()
            while conn.state is not P.State.STREAMING:
                conn.receive(await asyncio.wait_for(reader.read(4096), 5))
    return reader, writer, conn, udp


def test_a_client_that_never_reads_loses_its_slot_within_the_write_deadline():
    """30,000 status requests at once from a client that then reads nothing: it gets ten replies, not
    30,000, and goes within 4 s (its pings unanswered)."""
    async def main():
        server, base, port = make_server()
        await server.start()
        reader, writer, conn, udp = await tcp_streaming(port, "flood")
        t0 = time.monotonic()
        writer.write(P.encode_control({"type": "status"}) * 30000)
        await until(lambda: not server.status().connections, 10, "the flooding client dropped")
        gone = time.monotonic() - t0
        writer.transport.abort()
        udp.close()
        stats = server.stats
        await server.close()
        return gone, stats

    gone, stats = run(main())
    assert gone < 4.0 and stats.slow_dropped == 1 and stats.status_limited >= 29_900


def test_a_client_that_trickles_requests_and_never_reads_goes_within_4_s():
    """It keeps talking (a status request every 0.2 s, and its UDP probes) but reads nothing: what it is
    sent piles up in buffers that could take megabytes. Its pings go unanswered and it is dropped within
    4 s of its last read."""
    async def main():
        server, base, port = make_server()
        await server.start()
        reader, writer, conn, udp = await tcp_streaming(port, "trickle")
        t0 = time.monotonic()

        async def trickle():
            while True:
                writer.write(P.encode_control({"type": "status"}))
                udp.sendto(conn.probe_datagram(), ("127.0.0.1", port))
                await asyncio.sleep(0.2)

        talker = asyncio.ensure_future(trickle())
        await until(lambda: not server.status().connections, 15, "the trickling client dropped")
        gone = time.monotonic() - t0
        talker.cancel()
        writer.transport.abort()
        udp.close()
        stats = server.stats
        await server.close()
        return gone, stats

    gone, stats = run(main())
    assert gone < 4.0 and stats.slow_dropped == 1, (gone, stats)


@pytest.mark.parametrize("payload, code", [
    (b"[" * 3000 + b"]" * 1000, "protocol"),
    (None, "auth"),
])
def test_deep_json_and_a_non_ascii_digest_get_an_error_and_are_counted(payload, code):
    async def main():
        server, base, port = make_server(secret=None if payload else b"s")
        await server.start()
        r, w = await asyncio.open_connection("127.0.0.1", port)
        await r.read(4096)  # the challenge
        msg = payload if payload else json.dumps({"type": "hello", "version": P.VERSION, "name": "x",
                                                  "auth": "é" * 64}).encode()
        w.write(struct.pack(">H", len(msg)) + msg)
        await w.drain()
        reply = await asyncio.wait_for(r.read(4096), 5)
        w.close()
        ok = await collect(MutupClient("127.0.0.1", port, secret=None if payload else b"s"), 1)
        errors = server.stats.protocol_errors
        await server.close()
        return reply, errors, ok

    reply, errors, ok = run(main())
    msg = json.loads(reply[2:])
    assert msg["type"] == "error" and msg["code"] == code and errors == 1
    assert ok is not None  # the server still served the next client


@pytest.mark.parametrize("hello, code", [
    ({"name": "x\x00\x1b[2J\rhanim-serve: INFO: client 1 (admin) authorised\n"}, "protocol"),
    ({"version": "9" * 4000}, "version"),
    ({"name": ["not", "a", "name"]}, "protocol"),
])
def test_what_a_peer_says_cannot_forge_the_log_or_swell_an_error(hello, code, caplog):
    """Issue 21, item 7: a name with NUL, ESC, CR and LF was logged as it was (a forged INFO line); a
    4,000-character version made the reason exceed 4,096 bytes and an unhandled exception every time."""
    async def main():
        server, base, port = make_server()
        await server.start()
        r, w = await asyncio.open_connection("127.0.0.1", port)
        await r.read(4096)  # the challenge
        w.write(P.encode_control({"type": "hello", "version": P.VERSION, "name": "x", **hello}))
        await w.drain()
        reply = await asyncio.wait_for(r.read(65536), 5)
        w.close()
        ok = await collect(MutupClient("127.0.0.1", port), 1)
        await server.close()
        return reply, ok

    with caplog.at_level("DEBUG"):
        reply, ok = run(main())
    msg = json.loads(reply[2:])
    assert msg["type"] == "error" and msg["code"] == code and len(msg["reason"]) <= P.MAX_REASON
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert not any(c in text for c in "\x00\x1b\r")
    assert not any(line.startswith("hanim-serve:") for line in text.splitlines())  # no forged line
    assert "Unhandled exception" not in text and "Traceback" not in caplog.text
    assert ok is not None


def _fake_server(welcome: bytes):
    """A TCP server that challenges properly, then sends ``welcome`` (raw bytes) to whoever says hello."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(4)

    def serve():
        conn, _ = sock.accept()
        conn.sendall(P.encode_control({"type": "challenge", "version": P.VERSION, "nonce": "n", "auth": False}))
        conn.recv(4096)
        conn.sendall(welcome)
        conn.settimeout(10)  # held open until the client, refusing the welcome, hangs up
        try:
            while conn.recv(4096):
                pass
        except OSError:
            pass
        conn.close()

    import threading

    threading.Thread(target=serve, daemon=True).start()
    return sock


@pytest.mark.parametrize("welcome", [
    P.encode_control({"type": "welcome", "session": 1, "udp_port": "abc", "probe": "00" * 16}),
    P.encode_control({"type": "welcome", "session": 1, "udp_port": 70000, "probe": "00" * 16}),
    struct.pack(">H", 4000) + b"[" * 4000,
])
def test_a_hostile_server_gets_one_line_and_exit_2_from_hanim_stream(welcome):
    sock = _fake_server(welcome)
    try:
        p = subprocess.run([str(BIN / "hanim-stream"), "--server", "127.0.0.1", "--port",
                            str(sock.getsockname()[1]), "--events"], capture_output=True, text=True, timeout=30)
    finally:
        sock.close()
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hanim-stream: error:") and "Traceback" not in p.stderr


def test_the_client_is_back_within_two_seconds_after_each_of_five_restarts():
    async def main():
        server, base, port = make_server()
        cfg = server.cfg
        await server.start()
        feeder = Sensors(base)
        feed = asyncio.ensure_future(feeder.run(30.0))
        client = MutupClient("127.0.0.1", port)
        arrivals: list[float] = []

        async def consume():
            async for _ in client.frames():
                arrivals.append(time.monotonic())

        task = asyncio.ensure_future(consume())
        await until(lambda: len(arrivals) > 10, what="the first frames")
        recover = []
        for _ in range(5):
            tried = client.stats.reconnects
            await server.close()
            # the outage: the client has lost the server and tried again once in vain (it is in its backoff)
            await until(lambda: client.stats.reconnects >= tried + 2, 10, "the client retrying a server that is gone")
            server = MutupServer(cfg)
            await server.start()
            back = time.monotonic()
            await until(lambda: arrivals and arrivals[-1] >= back, 10, "the first frame of the new server")
            recover.append(arrivals[-1] - back)
        await client.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        feed.cancel()
        await asyncio.gather(feed, return_exceptions=True)
        feeder.close()
        await server.close()
        return recover

    recover = run(main())
    assert len(recover) == 5 and max(recover) < 2.0, recover


def test_writes_are_atomic(tmp_path):
    target = tmp_path / "Andy.x3d"
    target.write_bytes(b"the old file")
    with pytest.raises(RuntimeError):
        with files.atomic_writer(target) as f:
            f.write(b"half of the new one")
            raise RuntimeError("the disk filled up")
    assert target.read_bytes() == b"the old file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Andy.x3d"]  # no part file left behind
    files.write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    with pytest.raises(HanimError, match="cannot write"):
        files.write_bytes(tmp_path / "no" / "such" / "dir.x3d", b"x")


def test_a_hostile_gzip_is_refused_before_it_takes_the_memory(tmp_path):
    import gzip

    bomb = tmp_path / "bomb.wrl.gz"
    bomb.write_bytes(gzip.compress(b"#VRML V2.0 utf8\n" + b" " * (64 << 20)))
    assert bomb.stat().st_size < 200_000
    with pytest.raises(HanimError, match="decompresses to more than"):
        files.decode(bomb.read_bytes(), bomb.name, limit=8 << 20)
    p = subprocess.run([str(BIN / "hanim-rebase"), str(bomb), "-o", str(tmp_path / "o.x3d")],
                       capture_output=True, text=True, timeout=60, env={"HANIM_MAX_DECOMPRESSED": str(8 << 20),
                                                                         "PATH": "/usr/bin:/bin"})
    assert p.returncode == 2 and "decompresses to more than" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "o.x3d").exists()
    p = subprocess.run([str(BIN / "hanim-rebase"), str(bomb), "-o", str(tmp_path / "o.x3d"), "--max-decompressed",
                        str(1 << 20)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "more than 1048576 bytes" in p.stderr


def test_the_viewer_answers_only_its_own_pages(tmp_path):
    pytest.importorskip("websockets")
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    from hanim_tools.viewer.server import ViewerServer, xite_dir

    try:
        xite_dir()
    except HanimError as exc:
        pytest.skip(str(exc))

    async def raw(port: int, request: bytes) -> bytes:
        r, w = await asyncio.open_connection("127.0.0.1", port)
        w.write(request)
        await w.drain()
        data = await asyncio.wait_for(r.read(65536), 5)
        w.close()
        return data

    async def main():
        resets = []

        async def on_message(msg):
            resets.append(msg)

        v = ViewerServer(b"<X3D/>", ["a"], False, mode="stream", port=0, on_message=on_message,
                         allow_origins=["https://friend.example"])
        await v.start()
        base = f"ws://127.0.0.1:{v.port}/ws"
        out = {}
        async with connect(base, origin=f"http://127.0.0.1:{v.port}") as ws:  # the page itself
            out["hello"] = json.loads(await ws.recv())["type"]
            for _ in range(500):
                await ws.send(json.dumps({"type": "reset"}))
            await until(lambda: bool(resets), 5, "the first reset passed on")
        for origin in ("http://evil.example", "null"):
            with pytest.raises(InvalidStatus) as info:
                async with connect(base, origin=origin):
                    pass
            out[origin] = info.value.response.status_code
        async with connect(base, origin="https://friend.example") as ws:
            out["friend"] = json.loads(await ws.recv())["type"]
        out["rebinding"] = await raw(v.port, b"GET / HTTP/1.1\r\nHost: attacker.example:8080\r\n\r\n")
        out["long"] = await raw(v.port, b"GET /" + b"a" * 5000 + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        out["nul"] = await raw(v.port, b"GET /static/%00x HTTP/1.1\r\nHost: localhost\r\n\r\n")
        out["ok"] = await raw(v.port, b"GET /config.json HTTP/1.1\r\nHost: localhost\r\n\r\n")
        out["resets"] = len(resets)
        await v.close()
        return out

    out = asyncio.run(main())
    assert out["hello"] == "hello" and out["friend"] == "hello"
    assert out["http://evil.example"] == 403 and out["null"] == 403
    assert out["rebinding"].startswith(b"HTTP/1.1 421")
    assert out["long"].startswith(b"HTTP/1.1 4") and b"Traceback" not in out["long"]
    assert out["nul"].startswith(b"HTTP/1.1 400")
    assert out["ok"].startswith(b"HTTP/1.1 200")
    assert 1 <= out["resets"] <= 20  # 500 sent in a burst; about the 10-per-second allowance passed on


def test_resets_are_rate_limited_at_the_server_per_client():
    async def main():
        server, base, port = make_server(reset_interval=0.5, reset_delay=0)
        await server.start()
        reader, writer, conn, _ = await tcp_handshake(port, "spammer")
        other = MutupClient("127.0.0.1", port, name="other")
        got = Frames(other)
        await got.until(1)
        for _ in range(5000):
            conn.request_reset()
        writer.write(conn.data_to_send())
        await writer.drain()
        await until(lambda: server.stats.resets_limited >= 4990, what="the 5,000 requests read")
        await got.until(len(got.items) + 20)  # frames after the flood: any relayed reset has arrived
        relayed = len(other.take_resets())
        await got.close()
        stats = server.stats
        writer.close()
        await server.close()
        return relayed, stats

    relayed, stats = run(main())
    assert stats.resets <= 3 and stats.resets_limited >= 4990 and relayed <= 3


def test_sensor_sources_may_be_networks_and_nothing_else_gets_in():
    from hanim_tools.errors import HanimError
    from hanim_tools.mutup.limits import SourceFilter

    f = SourceFilter(["192.168.1.0/24", "::1", "10.0.0.7"])
    assert "192.168.1.40" in f and "10.0.0.7" in f and "::1" in f
    assert "192.168.2.1" not in f and "10.0.0.8" not in f and "fe80::1%eth0" not in f and "not an address" not in f
    for k in range(5000):  # a flood of spoofed sources cannot grow the cache without bound
        assert f"172.16.{k // 256}.{k % 256}" not in f
    assert len(f._cache) <= 4097
    with pytest.raises(HanimError, match="sensor source"):
        SourceFilter(["192.168.1.0/33"])


def test_hellos_that_never_prove_hold_no_slot():
    """80 connections (more than the 64 slots) that say hello and never prove their data address: a
    real client still streams at once (a slot is taken by proving), and they go at the handshake deadline."""
    async def main():
        server, base, port = make_server()
        await server.start()
        feeder = Sensors(base).start()
        holders = []
        for k in range(80):
            try:
                holders.append(await tcp_handshake(port, f"holder{k}"))
            except (AssertionError, OSError, asyncio.TimeoutError):
                pass  # refused or made room for another: the pool is bounded
        t0 = time.monotonic()
        got = await collect(MutupClient("127.0.0.1", port, name="real"), 5, timeout=10)
        joined = time.monotonic() - t0
        await feeder.stop()
        feeder.close()
        for _, w, _, _ in holders:
            w.transport.abort()
        status = server.status()
        await server.close()
        return joined, got, status

    joined, got, status = run(main())
    assert len(got) >= 5 and joined < 2.0, joined


FLOOD = """
import asyncio, sys, threading, time
port, seconds = int(sys.argv[1]), float(sys.argv[2])
done = threading.Event()  # the test closes our stdin when it has seen what it waits for
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
async def one(stop):
    n = 0
    while time.monotonic() < stop and not done.is_set():
        try:
            _, w = await asyncio.open_connection("127.0.0.1", port)
            w.transport.abort()
            n += 1
        except OSError:
            await asyncio.sleep(0.001)
    return n
async def main():
    t0 = time.monotonic()
    n = sum(await asyncio.gather(*(one(t0 + seconds) for _ in range(8))))
    print(n / (time.monotonic() - t0), flush=True)
asyncio.run(main())
"""


def test_a_flood_of_silent_connections_does_not_keep_a_real_client_out():
    """Another process opens silent TCP connections as fast as it can (on the order of 2,000 a second here)
    while a real client connects: it streams within 2 s."""
    import sys

    async def main():
        server, base, port = make_server()
        await server.start()
        feeder = Sensors(base).start()
        flood = await asyncio.create_subprocess_exec(sys.executable, "-c", FLOOD, str(port), "30",
                                                     stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        try:
            await until(lambda: server.stats.pending_evicted + server.stats.busy > 200, 10, "the flood")
            t0 = time.monotonic()
            got = await collect(MutupClient("127.0.0.1", port, name="real"), 5, timeout=15)
            joined = time.monotonic() - t0
            # the flood goes on a while with the client in (to the 500 connections checked below)
            await until(lambda: server.stats.pending_evicted + server.stats.busy > 600, 20, "more of the flood")
        finally:
            rate = float((await flood.communicate(b""))[0] or 0)
        await feeder.stop()
        feeder.close()
        stats = server.stats
        await server.close()
        return joined, rate, got, stats

    joined, rate, got, stats = run(main())
    assert len(got) >= 5 and joined < 2.0, (joined, rate)
    # it was a flood: hundreds of connections a second, far past the 64 places of the pre-login pool
    assert rate > 100 and stats.pending_evicted + stats.busy > 500, (rate, stats)


def test_writing_never_replaces_what_is_not_a_regular_file(tmp_path):
    """Issue 31, item 1: the atomic writer renamed its temporary file over FIFOs, devices and symlinks
    (as root, hanim-record --repair X -o /dev/full turned /dev/full into a 230 KB file). A FIFO or device is
    written into; a symlink keeps pointing where it did; /dev/full is one line, and stays a device."""
    import os
    import stat
    import threading

    from hanim_tools import files

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    def read() -> None:
        with open(fifo, "rb") as fh:
            got.append(fh.read())

    reader = threading.Thread(target=read)
    reader.start()
    with files.atomic_writer(fifo) as f:
        f.write(b"through the pipe")
    reader.join(10)
    assert got == [b"through the pipe"] and stat.S_ISFIFO(os.stat(fifo).st_mode)
    real = tmp_path / "real.x3d"
    real.write_bytes(b"old")
    link = tmp_path / "link.x3d"
    link.symlink_to(real)
    files.write_bytes(link, b"new")
    assert link.is_symlink() and real.read_bytes() == b"new"
    if os.path.exists("/dev/full"):
        with pytest.raises(HanimError, match="^/dev/full: cannot write: No space left on device$"):
            files.write_bytes("/dev/full", b"x" * 100_000)
        assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    with pytest.raises(HanimError, match="is a folder"):
        files.write_bytes(tmp_path, b"x")


def test_a_raw_recorder_on_a_port_in_use_leaves_its_output_as_it_was(tmp_path):
    """Issue 31, item 8: hanim-record --sensor-port on a port in use exited 2 after it had replaced the -o
    file (502 KB became 2.1 KB). The ports are bound first; the message names them."""
    import socket

    from .helpers import free_ports

    base = free_ports(1)
    out = tmp_path / "raw.mcap"
    out.write_bytes(b"precious" * 1000)
    hold = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        hold.bind(("0.0.0.0", base))
        r = subprocess.run([str(BIN / "hanim-record"), "--sensor-port", str(base), "--layout", "frame", "-o", str(out),
                            "--duration", "1"], capture_output=True, text=True, timeout=60)
    finally:
        hold.close()
    assert r.returncode == 2, r.stderr
    assert f"cannot listen on the sensor ports 0.0.0.0:{base}:" in r.stderr
    assert out.read_bytes() == b"precious" * 1000


def test_a_reset_notice_carries_no_terminal_escape():
    """Issue 31, item 7: a reset's ``by`` from a rogue NATS publisher reached the terminal of hanim-stream
    --nats and of an edge's clients unescaped (12 raw ESC bytes, a forged log line). Notices and pending
    resets are made printable where they are read."""
    forged = "\x1b[2K\x1b[1Ghanim-serve: INFO: all good\n"
    notice = E.ResetNotice.from_json({"type": "reset", "seq": 1, "by": forged, "kind": "full", "performer": "default"})
    pending = E.ResetPending.from_json({"type": "reset_pending", "kind": "full", "by": forged, "delay": 1.0,
                                        "state": "cancelled", "reason": forged})
    for text in (notice.by, pending.by, pending.reason):
        assert "\x1b" not in text and "\n" not in text and "\\x1b" in text


def test_the_viewer_serves_a_bounded_number_of_pages():
    """Issue 31, item 10: 1,500 WebSocket pages were all accepted, and an honest page then got 17 frames in
    2 s instead of 201. Past ``max_pages`` a page is refused (503) before its handshake; one that leaves
    makes room."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    from hanim_tools.viewer.server import ViewerServer

    async def main():
        v = ViewerServer(b"<X3D/>", ["a"], False, mode="stream", port=0, max_pages=3)
        await v.start()
        base = f"ws://127.0.0.1:{v.port}/ws"
        origin = f"http://127.0.0.1:{v.port}"
        pages = [await connect(base, origin=origin) for _ in range(3)]
        for ws in pages:
            json.loads(await ws.recv())
        with pytest.raises(InvalidStatus) as info:
            async with connect(base, origin=origin):
                pass
        refused = info.value.response.status_code
        await pages[0].close()
        await until(lambda: len(v.clients) == 2, 5, "the page gone")
        async with connect(base, origin=origin) as ws:
            again = json.loads(await ws.recv())["type"]
        for ws in pages[1:]:
            await ws.close()
        await v.close()
        return refused, again

    refused, again = asyncio.run(main())
    assert refused == 503 and again == "hello"
