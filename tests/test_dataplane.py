"""The data plane in a process of its own (mutup.dataplane): the same frames, from the same port."""

from __future__ import annotations

import logging
import os
import socket

import pytest

from hanim_tools.mutup import dataplane as DP
from hanim_tools.mutup.fanout import BACKLOG, Fanout

from .helpers import Sensors, client, collect, loopback, run, serving


def test_the_process_sends_every_frame_from_the_servers_port_counted_and_timed():
    with loopback(6) as (sender, receivers):
        addrs = tuple(r.getsockname() for r in receivers)
        plane = DP.FanoutProcess(sender)
        try:
            stamps = []
            plane.on_sent = lambda frames, ns: stamps.append(frames)
            plane.submit((b"one", b"two"), addrs)
            for r in receivers:
                got = [r.recvfrom(64), r.recvfrom(64)]
                assert [d for d, _ in got] == [b"one", b"two"]
                assert all(src == sender.getsockname() for _, src in got)  # from the data port itself
            fewer = addrs[:2]  # a client left: its list comes again, the others get nothing more
            plane.submit((b"three",), fewer)
            assert [r.recv(64) for r in receivers[:2]] == [b"three", b"three"]
        finally:
            plane.close()
        assert plane.process.returncode == 0
        assert plane.counts() == (6 * 2 + 2, 0)
        plane.close()  # again: nothing more to do
        assert plane.counts() == (0, 0)
        assert stamps == [(b"one", b"two"), (b"three",)]
        for r in receivers[2:]:
            r.settimeout(0.05)
            with pytest.raises(socket.timeout):
                r.recv(64)


def test_the_process_sends_to_ipv6_addresses_and_to_lists_past_one_sendmmsg():
    with loopback(3, socket.AF_INET6) as (sender, receivers):
        addrs = tuple(r.getsockname() for r in receivers)
        plane = DP.FanoutProcess(sender)
        big = bytes(range(256)) * 24  # 6,144 bytes: a frame past the sender's first buffer (a skeleton of many joints)
        plane.submit((b"six", big), addrs)
        assert [(r.recv(64), r.recv(8192)) for r in receivers] == [(b"six", big)] * 3
        plane.close()
    with loopback(1) as (sender, (r,)):
        # 1,500 destinations (two sendmmsg calls of at most 1,024): one real receiver among closed ports
        dead = []
        for _ in range(1499):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            dead.append(s.getsockname())
            s.close()
        plane = DP.FanoutProcess(sender)
        plane.submit((b"crowd",), tuple(dead[:1200]) + (r.getsockname(),) + tuple(dead[1200:]))
        assert r.recv(64) == b"crowd"
        plane.close()
        sent, dropped = plane.counts()
        assert sent + dropped == 1500 and sent >= 1


def test_the_process_behind_skips_the_older_items_and_counts_them():
    """Twenty items of a performer waiting at once (the process fell behind): its BACKLOG newest go, the
    rest are counted as skipped and dropped, another performer's item goes, and the totals come back."""
    with loopback(4) as (sender, receivers):
        fan = Fanout(sender)
        addrs = tuple(r.getsockname() for r in receivers)
        names = fan.names(addrs)
        src_r, src_w = os.pipe()
        back_r, back_w = os.pipe()
        records = [DP._HEAD.pack(ord("T"), 7, len(names)) + names]
        for k in range(20):
            body = DP._TAG.pack(0, 1, 0) + DP._LEN.pack(1) + bytes([k])
            records.append(DP._HEAD.pack(ord("F"), 7, len(body)) + body)
            if k == 2:  # another performer's one item, among them: it goes
                body = DP._TAG.pack(0, 1, 1) + DP._LEN.pack(1) + b"\xff"
                records.append(DP._HEAD.pack(ord("F"), 7, len(body)) + body)
        records.append(DP._HEAD.pack(ord("Q"), 0, 0))
        os.write(src_w, b"".join(records))
        os.set_blocking(src_r, False)
        DP._serve(sender, src_r, back_w, None)
        for r in receivers:
            assert [r.recv(8)[0] for _ in range(BACKLOG + 1)] == [255] + list(range(20 - BACKLOG, 20))
        os.close(back_w)
        back = b"".join(iter(lambda: os.read(back_r, 4096), b""))
        kind, sent, dropped, skipped = DP._BACK.unpack_from(back, len(back) - DP._BACK.size)
        assert (chr(kind), sent, dropped, skipped) == ("C", 4 * (BACKLOG + 1), 4 * (20 - BACKLOG), 20 - BACKLOG)
        for fd in (src_r, src_w, back_r):
            os.close(fd)


def test_a_data_plane_whose_process_ends_sends_from_a_thread_again(caplog):
    with loopback(3) as (sender, receivers):
        addrs = tuple(r.getsockname() for r in receivers)
        plane = DP.FanoutProcess(sender)
        plane.submit((b"before",), addrs)
        assert [r.recv(64) for r in receivers] == [b"before"] * 3
        plane.process.kill()
        plane.process.wait()
        with caplog.at_level(logging.WARNING, logger="hanim_tools.mutup.dataplane"):
            plane.submit((b"after",), addrs)
        assert [r.recv(64) for r in receivers] == [b"after"] * 3
        assert "frames go from a thread" in caplog.text
        plane.close()
        sent, dropped = plane.counts()
        assert dropped == 0 and sent >= 3  # the thread's three; the process's own were lost with it


def test_auto_moves_to_a_process_once_a_performer_has_enough_clients():
    with loopback(4) as (sender, receivers):
        addrs = tuple(r.getsockname() for r in receivers)
        plane = DP.DataPlane(sender, None, "auto", process_at=4)
        plane.submit((b"few",), addrs[:3])
        assert not plane.in_process
        assert [r.recv(64) for r in receivers[:3]] == [b"few"] * 3
        plane.submit((b"many",), addrs)
        assert plane.in_process
        assert [r.recv(64) for r in receivers] == [b"many"] * 4
        plane.close()
        assert plane.counts() == (7, 0)
    with pytest.raises(ValueError, match="one of auto, thread, process"):
        DP.DataPlane(sender, None, "fast", process_at=4)


def test_a_server_with_its_data_plane_in_a_process_streams_to_its_clients():
    async def main():
        async with serving(data_plane="process") as (server, base, port), Sensors(base):
            frames = await collect(client(port), 40)
            status = server.status()
            return frames, server._fanout.in_process, status, server.stats.datagrams_out

    frames, in_process, status, out = run(main())
    assert in_process and len(frames) >= 40
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    assert out >= 40 and status.send_drops == 0
