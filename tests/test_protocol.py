"""MUTUP's sans-I/O core: framing, handshakes, authentication, frames; fuzzed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hanim_tools import quat
from hanim_tools.errors import ProtocolError
from hanim_tools.mutup import protocol as P


def handshake(secret_server=None, secret_client=None):
    server = P.ServerConnection(secret=secret_server, now=0.0)
    client = P.ClientConnection(name="viewer", secret=secret_client)
    client.receive(server.data_to_send())
    events = server.receive(client.data_to_send(), now=0.1)
    return server, client, events


def test_control_framing_round_trip_and_limits():
    msgs = [{"type": "status"}, {"type": "hello", "name": "é" * 10, "version": 1}]
    wire = b"".join(P.encode_control(m) for m in msgs)
    dec = P.ControlDecoder()
    got = []
    for i in range(len(wire)):  # one byte at a time
        got.extend(dec.feed(wire[i:i + 1]))
    assert got == msgs
    with pytest.raises(ProtocolError, match="exceeds"):
        P.ControlDecoder().feed(b"\xff\xff")
    with pytest.raises(ProtocolError, match="exceeds"):
        P.encode_control({"type": "x", "pad": "a" * 5000})
    with pytest.raises(ProtocolError, match="not JSON"):
        P.ControlDecoder().feed(b"\x00\x03abc")


def test_message_without_type_is_rejected():
    with pytest.raises(ProtocolError, match="with a 'type'"):
        P.ControlDecoder().feed(b"\x00\x02[]")


def test_handshake_without_auth():
    server, client, events = handshake()
    assert [e.kind for e in events] == ["hello"] and events[0].data["name"] == "viewer"
    assert server.state is P.State.WELCOMED
    server.welcome(7, 7000, {"sensors": 15, "rate": 100.0})
    ev = client.receive(server.data_to_send())
    assert ev[0].kind == "welcome" and client.cookie == server.cookie and client.state is P.State.WELCOMED
    server.proved()
    assert server.state is P.State.STREAMING
    assert [e.kind for e in client.receive(server.data_to_send())] == ["ready"]
    assert client.state is P.State.STREAMING


def test_auth_challenge_response_never_sends_the_secret():
    secret = b"correct horse battery staple"
    server = P.ServerConnection(secret=secret, now=0.0)
    challenge = server.data_to_send()
    client = P.ClientConnection(name="viewer", secret=secret)
    client.receive(challenge)
    hello = client.data_to_send()
    assert secret not in challenge + hello
    assert [e.kind for e in server.receive(hello, now=0.0)] == ["hello"]
    # The wrong secret fails, and the state stays where it was.
    server2 = P.ServerConnection(secret=secret, now=0.0)
    bad = P.ClientConnection(name="viewer", secret=b"guess")
    bad.receive(server2.data_to_send())
    with pytest.raises(ProtocolError, match="authentication failed"):
        server2.receive(bad.data_to_send(), now=0.0)
    assert server2.state is P.State.CHALLENGED
    # No secret at all, when the server asks for one, is a clear client-side error.
    with pytest.raises(ProtocolError, match="requires a shared secret"):
        P.ClientConnection(name="x").receive(P.ServerConnection(secret=secret, now=0.0).data_to_send())


def test_a_replayed_digest_does_not_work_with_a_new_nonce():
    secret = b"s"
    a = P.ServerConnection(secret=secret, now=0.0)
    c = P.ClientConnection(name="v", secret=secret)
    c.receive(a.data_to_send())
    hello = c.data_to_send()
    b = P.ServerConnection(secret=secret, now=0.0)
    b.data_to_send()
    with pytest.raises(ProtocolError, match="authentication failed"):
        b.receive(hello, now=0.0)


def test_illegal_transitions_raise_and_leave_the_state():
    server = P.ServerConnection(secret=None, now=0.0)
    with pytest.raises(ProtocolError, match="before hello"):
        server.receive(P.encode_control({"type": "status"}), now=0.0)
    assert server.state is P.State.CHALLENGED
    with pytest.raises(ProtocolError, match="not allowed in state challenged"):
        server.proved()
    assert server.state is P.State.CHALLENGED
    s, c, _ = handshake()
    with pytest.raises(ProtocolError, match="hello after the handshake"):
        s.receive(P.encode_control({"type": "hello", "version": 1, "name": "x"}), now=0.0)
    assert s.state is P.State.WELCOMED
    with pytest.raises(ProtocolError, match="unknown control message"):
        s.receive(P.encode_control({"type": "format_disk"}), now=0.0)
    with pytest.raises(ProtocolError, match="version 2 is not supported"):
        P.ServerConnection(secret=None, now=0.0).receive(
            P.encode_control({"type": "hello", "version": 2, "name": "x"}), now=0.0)


def test_frames_round_trip_and_status():
    q = quat.normalize(np.random.default_rng(0).normal(size=(15, 4)))
    status = np.arange(15, dtype=np.uint8) % 8
    f = P.decode_frame(P.encode_frame(41, 1234, 1_700_000_000_000_000, q, status))
    assert (f.seq, f.counter, f.timestamp_us) == (41, 1234, 1_700_000_000_000_000)
    np.testing.assert_allclose(f.quats, q, atol=1e-7)
    np.testing.assert_array_equal(f.status, status)
    assert f.present.all()
    # A partial mask: absent sensors read as identity and not seen.
    g = P.decode_frame(P.encode_frame(1, 1, 1, q, status, mask=0b101))
    assert g.present.tolist() == [True, False, True] + [False] * 12
    np.testing.assert_array_equal(g.quats[1], [1, 0, 0, 0])
    assert g.status[1] == P.STATUS_NOT_SEEN
    assert len(P.encode_frame(0, 0, 0, q, status)) == 24 + 15 * 17


@pytest.mark.parametrize("mutate, message", [
    (lambda b: b[:10], "shorter than a frame header"),
    (lambda b: b"XXXX" + b[4:], "MUTD magic"),
    (lambda b: b[:4] + b"\x02" + b[5:], "version 2"),
    (lambda b: b[:-1], "expected 279"),
    (lambda b: b[:24] + np.array([np.nan, 0, 0, 0], "<f4").tobytes() + b[40:], "not finite"),
    (lambda b: b[:24] + np.array([2, 0, 0, 0], "<f4").tobytes() + b[40:], "not of unit length"),
])
def test_malformed_frames(mutate, message):
    good = P.encode_frame(1, 1, 1, quat.identity((15,)), np.zeros(15, np.uint8))
    with pytest.raises(ProtocolError, match=message):
        P.decode_frame(mutate(good))


def test_receiver_drops_old_and_counts_gaps_and_restarts():
    r = P.FrameReceiver()
    mk = lambda s: P.encode_frame(s, 0, 0, quat.identity((15,)), np.zeros(15, np.uint8))  # noqa: E731
    got = [r.feed(mk(s)) for s in (5, 6, 9, 8, 9, 10)]
    assert [g.seq if g else None for g in got] == [5, 6, 9, None, None, 10]
    assert r.gaps == 2 and r.old == 2 and r.received == 4
    assert r.feed(mk(7)) is None and r.old == 3  # a little behind: old
    gaps = r.gaps
    assert r.feed(mk(100_000)) is not None  # ahead: counted as a gap
    assert r.gaps == gaps + 100_000 - 11
    assert r.feed(mk(3)) is not None  # far behind: a restarted server, not an old datagram
    r2 = P.FrameReceiver()
    assert r2.feed(mk(0xFFFFFFFF)) is not None and r2.feed(mk(0)) is not None and r2.gaps == 0  # wraps
    assert r.feed(b"junk") is None and r.bad == 1


def test_cookie_datagrams():
    c = b"0123456789abcdef"
    assert P.decode_cookie(P.encode_cookie(c)) == c
    assert P.decode_cookie(b"MUTC" + c[:-1]) is None and P.decode_cookie(b"XXXX" + c) is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_frame_decoders(data):
    try:
        P.decode_frame(data)
    except ProtocolError:
        pass
    r = P.FrameReceiver()
    r.feed(data)  # counts, never raises
    assert r.bad + r.received == 1
    assert P.decode_cookie(data) in (None, data[4:])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=6))
def test_fuzz_control_link(chunks):
    server = P.ServerConnection(secret=b"k", now=0.0)
    try:
        for c in chunks:
            server.receive(c, now=0.0)
    except ProtocolError:
        pass
    client = P.ClientConnection(name="x", secret=b"k")
    try:
        for c in chunks:
            client.receive(c)
    except ProtocolError:
        pass


@pytest.mark.parametrize("batched", [True, False])
def test_fanout_reaches_every_address(batched):
    import socket

    from hanim_tools.mutup.fanout import Fanout

    receivers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(40)]
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for r in receivers:
            r.bind(("127.0.0.1", 0))
            r.settimeout(2)
        sender.setblocking(False)
        fan = Fanout(sender)
        fan.enabled = fan.enabled and batched
        addrs = [r.getsockname() for r in receivers]
        for k in range(3):
            data = bytes([k]) * (100 + k)
            assert fan.send(data, addrs) == (40, 0)
            assert all(r.recv(4096) == data for r in receivers)
        assert fan.send(b"x", []) == (0, 0)
    finally:
        sender.close()
        for r in receivers:
            r.close()
