"""MUTUP's sans-I/O core: framing, handshakes, return routability, deadlines, frames; fuzzed.

No sockets here: the state machines and codecs are driven directly, with the time passed in.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hanim_tools import quat
from hanim_tools.errors import LocalProtocolError, ProtocolError, RemoteProtocolError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

LAYOUT = E.Layout(ANDY15_NAMES, ANDY15_PARENTS, 100.0, "vqf")
CLIENT_ADDR = ("127.0.0.1", 40000)


def handshake(secret_server=None, secret_client=None):
    server = P.ServerConnection(secret=secret_server, now=0.0, session=7)
    client = P.ClientConnection(name="viewer", secret=secret_client)
    client.receive(server.data_to_send())
    events = server.receive(client.data_to_send(), now=0.1)
    return server, client, events


def streaming(now: float = 0.2):
    """A server and client connection through the whole handshake, with the data address proven."""
    server, client, _ = handshake()
    server.welcome(7000, LAYOUT)
    client.receive(server.data_to_send())
    token = server.probe(client.probe_key, CLIENT_ADDR, now)
    assert client.token(token)
    events = server.receive(client.data_to_send(), now)
    assert events == [E.Proved(CLIENT_ADDR, True)]
    assert client.receive(server.data_to_send()) == [E.Ready()]
    return server, client


def test_control_framing_round_trip_and_limits():
    msgs = [{"type": "status"}, {"type": "hello", "name": "é" * 10, "version": P.VERSION}]
    wire = b"".join(P.encode_control(m) for m in msgs)
    dec = P.ControlDecoder()
    got = []
    for i in range(len(wire)):  # one byte at a time
        got.extend(dec.feed(wire[i:i + 1]))
    assert got == msgs
    with pytest.raises(RemoteProtocolError, match="exceeds"):
        P.ControlDecoder().feed(b"\xff\xff")
    with pytest.raises(LocalProtocolError, match="exceeds"):
        P.encode_control({"type": "x", "pad": "a" * 5000})
    with pytest.raises(RemoteProtocolError, match="not JSON"):
        P.ControlDecoder().feed(b"\x00\x03abc")


def test_message_without_type_and_deeply_nested_json_are_peer_errors():
    with pytest.raises(RemoteProtocolError, match="with a 'type'"):
        P.ControlDecoder().feed(b"\x00\x02[]")
    deep = b"[" * 4000 + b"]" * 4000
    with pytest.raises(RemoteProtocolError, match="nested too deeply|not JSON"):
        P.ControlDecoder(limit=9000).feed(struct.pack(">H", len(deep)) + deep)


def test_handshake_and_return_routability():
    server, client, events = handshake()
    assert events == [E.Hello("viewer")] and server.state is P.State.WELCOMED
    server.welcome(7000, LAYOUT)
    (welcome,) = client.receive(server.data_to_send())
    assert welcome == E.Welcome(7, 7000, LAYOUT) and client.state is P.State.WELCOMED
    # The probe names the session; the server answers the probe's address with a token of the same size.
    probe = client.probe_datagram()
    assert D.decode_probe(probe) == (7, server.probe_key)
    token = server.probe(server.probe_key, CLIENT_ADDR, now=0.2)
    assert len(token) <= len(probe) and server.state is P.State.WELCOMED and server.addr is None
    assert client.token(token)
    assert server.receive(client.data_to_send(), now=0.3) == [E.Proved(CLIENT_ADDR, True)]
    assert server.state is P.State.STREAMING and server.addr == CLIENT_ADDR
    assert client.receive(server.data_to_send()) == [E.Ready()] and client.state is P.State.STREAMING


def test_a_spoofed_probe_never_proves_the_victims_address():
    server, client, _ = handshake()
    server.welcome(7000, LAYOUT)
    client.receive(server.data_to_send())
    victim = ("192.0.2.9", 5000)
    token = server.probe(server.probe_key, victim, now=0.2)  # the attacker spoofed the victim's address
    assert token is not None  # one token of probe size goes to the victim, nothing more
    # The attacker cannot read the token: anything else it sends proves nothing.
    forged = {"type": "prove", "token": "00" * D.KEY_SIZE}
    assert server.receive(P.encode_control(forged), now=0.3) == []
    assert server.state is P.State.WELCOMED and server.addr is None
    # More probes get at most one token per interval, and a wrong key gets none.
    assert server.probe(server.probe_key, victim, now=0.21) is None
    assert server.probe(b"x" * D.KEY_SIZE, victim, now=1.0) is None


def test_a_nat_rebinding_is_proven_again_before_frames_move():
    server, client = streaming()
    moved = ("127.0.0.1", 40001)
    assert server.probe(server.probe_key, CLIENT_ADDR, now=1.0) is None  # the proven address: keepalive only
    token = server.probe(server.probe_key, moved, now=1.1)
    assert server.addr == CLIENT_ADDR  # frames still go to the proven address
    assert client.token(token)
    assert server.receive(client.data_to_send(), now=1.2) == [E.Proved(moved, False)]
    assert server.addr == moved and server.state is P.State.STREAMING


def test_auth_challenge_response_never_sends_the_secret():
    secret = b"correct horse battery staple"
    server = P.ServerConnection(secret=secret, now=0.0)
    challenge = server.data_to_send()
    client = P.ClientConnection(name="viewer", secret=secret)
    client.receive(challenge)
    hello = client.data_to_send()
    assert secret not in challenge + hello
    assert server.receive(hello, now=0.0) == [E.Hello("viewer")]
    # The wrong secret fails with the code 'auth', and the state stays where it was.
    server2 = P.ServerConnection(secret=secret, now=0.0)
    bad = P.ClientConnection(name="viewer", secret=b"guess")
    bad.receive(server2.data_to_send())
    with pytest.raises(RemoteProtocolError, match="authentication failed") as info:
        server2.receive(bad.data_to_send(), now=0.0)
    assert info.value.code == "auth" and server2.state is P.State.CHALLENGED
    # A non-ASCII digest is a refusal too, not an exception from hmac.
    server3 = P.ServerConnection(secret=secret, now=0.0)
    with pytest.raises(RemoteProtocolError, match="authentication failed"):
        server3.receive(P.encode_control({"type": "hello", "version": P.VERSION, "name": "v", "auth": "é" * 64}), 0.0)
    # No secret at all, when the server asks for one, is a clear client-side error.
    with pytest.raises(RemoteProtocolError, match="requires a shared secret") as info:
        P.ClientConnection(name="x").receive(P.ServerConnection(secret=secret, now=0.0).data_to_send())
    assert info.value.code == "auth"


def test_a_replayed_digest_does_not_work_with_a_new_nonce():
    secret = b"s"
    a = P.ServerConnection(secret=secret, now=0.0)
    c = P.ClientConnection(name="v", secret=secret)
    c.receive(a.data_to_send())
    hello = c.data_to_send()
    b = P.ServerConnection(secret=secret, now=0.0)
    b.data_to_send()
    with pytest.raises(RemoteProtocolError, match="authentication failed"):
        b.receive(hello, now=0.0)


def test_a_version_1_client_is_refused_with_the_code_version():
    server = P.ServerConnection(secret=None, now=0.0)
    with pytest.raises(RemoteProtocolError, match=f"version 1 is not supported.*speaks version {P.VERSION}") as info:
        server.receive(P.encode_control({"type": "hello", "version": 1, "name": "old"}), now=0.0)
    assert info.value.code == "version"
    server.error(info.value.code, str(info.value))
    (refused,) = P.ClientConnection(name="reader").receive(server.data_to_send())
    assert refused.code == "version" and f"speaks version {P.VERSION}" in refused.reason
    old = P.ClientConnection(name="new")
    with pytest.raises(RemoteProtocolError, match="speaks protocol 1") as info:
        old.receive(P.encode_control({"type": "challenge", "version": 1, "nonce": "n", "auth": False}))
    assert info.value.code == "version"


def test_refusals_carry_a_code_not_a_text_to_match():
    server, client, _ = handshake()
    server.error("busy", "the server is full (64 clients)")
    assert client.receive(server.data_to_send()) == [E.Refused("busy", "the server is full (64 clients)")]
    assert server.state is P.State.CLOSED and server.data_to_send() == b""  # closed: nothing more is sent
    s2, c2, _ = handshake()
    s2.bye("server shutting down")
    assert c2.receive(s2.data_to_send()) == [E.ServerBye("server shutting down")]


def test_illegal_transitions_raise_and_leave_the_state():
    server = P.ServerConnection(secret=None, now=0.0)
    with pytest.raises(RemoteProtocolError, match="before hello"):
        server.receive(P.encode_control({"type": "status"}), now=0.0)
    assert server.state is P.State.CHALLENGED
    with pytest.raises(LocalProtocolError, match="welcome is not allowed in state challenged"):
        server.welcome(7000, LAYOUT)
    assert server.state is P.State.CHALLENGED
    s, c, _ = handshake()
    with pytest.raises(RemoteProtocolError, match="hello after the handshake"):
        s.receive(P.encode_control({"type": "hello", "version": P.VERSION, "name": "x"}), now=0.0)
    assert s.state is P.State.WELCOMED
    with pytest.raises(RemoteProtocolError, match="unknown control message"):
        s.receive(P.encode_control({"type": "format_disk"}), now=0.0)
    with pytest.raises(RemoteProtocolError, match="reset kind"):
        s.receive(P.encode_control({"type": "reset", "kind": "everything"}), now=0.0)
    assert s.receive(P.encode_control({"type": "reset", "kind": "yaw"}), now=0.0) == [E.ResetRequest("yaw")]
    with pytest.raises(LocalProtocolError, match="no probe before the welcome"):
        P.ClientConnection(name="x").probe_datagram()


def test_deadlines_pings_and_timeouts():
    t = P.Timeouts(login=2.0, handshake=5.0, keepalive=2.0, client=6.0)
    server = P.ServerConnection(secret=None, now=10.0, timeouts=t)
    assert server.next_deadline() == 12.0  # the login deadline
    assert server.tick(11.9) is None and server.tick(12.0) == "timeout"
    server, client = streaming(now=0.3)
    server.timeouts = t
    server.data_to_send()
    assert server.next_deadline() == pytest.approx(2.3)
    assert server.tick(2.3) is None
    ping = server.data_to_send()
    assert b'"ping"' in ping
    client.receive(ping)
    assert server.receive(client.data_to_send(), now=2.4) == [E.Pong()]
    assert server.tick(8.3) is None  # heard from at 2.4
    assert server.tick(8.4) == "timeout"
    # A client that talks (its requests) but does not read: its pings go unanswered, and it is "slow".
    t = P.Timeouts(login=2.0, handshake=5.0, keepalive=1.5, pong=2.4, client=6.0)
    server, client = streaming(now=0.0)
    server.timeouts = t
    assert server.tick(1.5) is None and b'"ping"' in server.data_to_send()
    now = 1.5
    while now < 4.0:  # a status request every 0.2 s, never a pong
        now += 0.2
        assert server.receive(P.encode_control({"type": "status"}), now=now) == [E.StatusRequest()]
        code = server.tick(now)
        if code:
            break
    assert code == "slow" and now == pytest.approx(3.9)  # 2.4 s after the ping it did not answer


def test_hostile_welcomes_are_peer_errors():
    good = {"type": "welcome", "session": 1, "udp_port": 7000, "probe": "ab" * 16, **LAYOUT.to_json()}
    for bad, what in [({"udp_port": "abc"}, "udp_port"), ({"udp_port": 70000}, "udp_port"),
                      ({"session": -1}, "session"), ({"probe": "zz"}, "probe key"),
                      ({"names": ["a"] * 40, "parents": [-1] + [0] * 39}, "joints"),
                      ({"parents": [-1, 5] + [0] * 13}, "parents"), ({"rate": "fast"}, "rate")]:
        client = P.ClientConnection(name="x")
        client.receive(P.encode_control({"type": "challenge", "version": P.VERSION, "nonce": "n", "auth": False}))
        with pytest.raises(RemoteProtocolError, match=what):
            client.receive(P.encode_control({**good, **bad}))
        assert client.state is P.State.HELLO_SENT


def test_a_welcome_carries_any_skeleton():
    layout = E.Layout(("root", "spine", "head", "l_arm"), (-1, 0, 1, 1), 60.0, "quest")
    server, client, _ = handshake()
    server.welcome(7000, layout)
    (welcome,) = client.receive(server.data_to_send())
    assert welcome.layout == layout and welcome.layout.sensors == 4


def test_a_welcome_says_whether_the_sensors_are_calibrated():
    for calibrated in (True, False):
        layout = E.Layout(("root", "spine"), (-1, 0), calibrated=calibrated)
        server, client, _ = handshake()
        server.welcome(7000, layout)
        (welcome,) = client.receive(server.data_to_send())
        assert welcome.layout.calibrated is calibrated
    # A value that is not a boolean is not taken.
    assert E.Layout.from_json({"names": ["a"], "parents": [-1], "calibrated": "yes"}).calibrated is None


def test_a_welcome_names_the_recording_a_replay_plays():
    layout = E.Layout(("root", "spine"), (-1, 0), calibrated=True, replay="take 3.mcap")
    server, client, _ = handshake()
    server.welcome(7000, layout)
    (welcome,) = client.receive(server.data_to_send())
    assert welcome.layout.replay == "take 3.mcap"
    assert E.Layout.from_json({"names": ["a"], "parents": [-1]}).replay == ""  # a live server says none
    for bad in (3, ["a"], "x" * 65, "a\x1b[2Jb"):  # not a name, too long, terminal control codes
        with pytest.raises(RemoteProtocolError, match="replay"):
            E.Layout.from_json({"names": ["a"], "parents": [-1], "replay": bad})


def test_frames_round_trip_and_status():
    rng = np.random.default_rng(0)
    q = quat.normalize(rng.normal(size=(15, 4)))
    status = np.arange(15, dtype=np.uint8) % 4
    f = D.decode_frame(D.encode_frame(41, 1234, 1_700_000_000_000_000, q, status))
    assert (f.seq, f.counter, f.timestamp_us) == (41, 1234, 1_700_000_000_000_000)
    np.testing.assert_allclose(f.quats, q, atol=1e-6)
    np.testing.assert_array_equal(f.status, status)
    assert f.present.all()
    g = D.decode_frame(D.encode_frame(1, 1, 1, q, status, mask=0b101))
    assert g.present.tolist() == [True, False, True] + [False] * 12
    np.testing.assert_array_equal(g.quats[1], [1, 0, 0, 0])
    assert g.status[1] == D.STATUS_NOT_SEEN
    assert len(D.encode_frame(0, 0, 0, q, status)) == 24 + 4 + 15 * 17
    h = D.decode_frame(D.encode_frame(0, 0, 0, q[:4], status[:4]), n_sensors=4)
    assert len(h.quats) == 4
    # With the body's pose: the root's place and each joint's local rotation beside its sensor's.
    local = quat.normalize(rng.normal(size=(15, 4)))
    f = D.decode_frame(D.encode_frame(7, 8, 9, q, status, local=local, root=(0.5, 0.9, -2.0), calibrated=True))
    assert len(f.raw) == 24 + 4 + 12 + 15 * 33 and f.calibrated and f.version == 2
    np.testing.assert_allclose(f.local, local, atol=1e-6)
    np.testing.assert_allclose(f.root, [0.5, 0.9, -2.0], atol=1e-6)
    np.testing.assert_allclose(f.quats, q, atol=1e-6)
    pose_only = D.decode_frame(D.encode_frame(7, 8, 9, None, status, local=local))
    assert len(pose_only.raw) == 24 + 4 + 12 + 15 * 17 and not pose_only.calibrated
    np.testing.assert_array_equal(pose_only.quats, quat.identity((15,)))
    stale = D.decode_frame(D.with_status(f.raw, D.STATUS_STALE))
    assert np.all(stale.status & D.STATUS_STALE) and np.array_equal(stale.status & 0xFE, status & 0xFE)


def test_an_older_recordings_version_1_frames_are_read():
    """Version 1 frames (sensor orientations alone, no flags byte) as recordings of an older server hold."""
    import struct

    q = quat.normalize(np.random.default_rng(3).normal(size=(15, 4)))
    rec = np.zeros(15, dtype=[("q", "<f4", 4), ("s", "u1")])
    rec["q"], rec["s"] = q, 0
    v1 = struct.pack("<4sBBIIQH", b"MUTD", 1, 0, 4, 5, 6, 0x7FFF) + rec.tobytes()
    f = D.decode_frame(v1)
    assert f.version == 1 and f.local is None and f.root is None and not f.calibrated
    np.testing.assert_allclose(f.quats, q, atol=1e-6)


def test_a_frame_never_carries_a_non_finite_quaternion():
    q = quat.identity((15,))
    q[3] = np.nan
    with pytest.raises(LocalProtocolError, match="not finite"):
        D.encode_frame(0, 0, 0, q, np.zeros(15, np.uint8))


@pytest.mark.parametrize("mutate, message", [
    (lambda b: b[:10], "shorter than a frame header"),
    (lambda b: b"XXXX" + b[4:], "MUTD magic"),
    (lambda b: b[:4] + b"\x03" + b[5:], "version 3"),
    (lambda b: b[:-1], "expected 283"),
    (lambda b: b[:24] + b"\x80" + b[25:], "flags 0x80"),
    (lambda b: b[:29] + np.array([np.nan, 0, 0, 0], "<f4").tobytes() + b[45:], "not finite"),
    (lambda b: b[:29] + np.array([2, 0, 0, 0], "<f4").tobytes() + b[45:], "not of unit length"),
])
def test_malformed_frames(mutate, message):
    good = D.encode_frame(1, 1, 1, quat.identity((15,)), np.zeros(15, np.uint8))
    with pytest.raises(RemoteProtocolError, match=message):
        D.decode_frame(mutate(good))


def test_receiver_drops_old_and_counts_gaps_and_restarts():
    r = D.FrameReceiver()
    mk = lambda s: D.encode_frame(s, 0, 0, quat.identity((15,)), np.zeros(15, np.uint8))  # noqa: E731
    got = [r.feed(mk(s)) for s in (5, 6, 9, 8, 9, 10)]
    assert [g.seq if g else None for g in got] == [5, 6, 9, None, None, 10]
    assert r.gaps == 2 and r.old == 2 and r.received == 4
    assert r.feed(mk(7)) is None and r.old == 3  # a little behind: old
    gaps = r.gaps
    assert r.feed(mk(100_000)) is not None  # ahead: counted as a gap
    assert r.gaps == gaps + 100_000 - 11
    assert r.feed(mk(3)) is not None  # far behind: a restarted server, not an old datagram
    r2 = D.FrameReceiver()
    assert r2.feed(mk(0xFFFFFFFF)) is not None and r2.feed(mk(0)) is not None and r2.gaps == 0  # wraps
    assert r.feed(b"junk") is None and r.bad == 1


def test_probe_and_token_datagrams():
    k = b"0123456789abcdef"
    assert D.decode_probe(D.encode_probe(9, k)) == (9, k)
    assert D.decode_token(D.encode_token(9, k)) == (9, k)
    assert D.decode_probe(D.encode_token(9, k)) is None and D.decode_token(D.encode_probe(9, k)) is None
    assert D.decode_probe(D.encode_probe(9, k)[:-1]) is None and D.PROBE_SIZE == D.TOKEN_SIZE == 24


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_frame_decoders(data):
    try:
        D.decode_frame(data)
    except RemoteProtocolError:
        pass
    r = D.FrameReceiver()
    r.feed(data)  # counts, never raises
    assert r.bad + r.received == 1
    probe = D.decode_probe(data)
    assert probe is None or (len(data) == 24 and data[:4] == b"MUTP" and probe[1] == data[8:])


_VALID = [P.encode_control(m) for m in (
    {"type": "hello", "version": P.VERSION, "name": "x"}, {"type": "status"}, {"type": "reset"}, {"type": "pong"},
    {"type": "bye"}, {"type": "prove", "token": "00" * 16})]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=80), st.sampled_from(_VALID)), max_size=8))
def test_fuzz_control_link(chunks):
    """Any byte stream: the server either raises a RemoteProtocolError with a known code (and its
    state is what it was before that chunk) or returns typed events; it never streams unproven."""
    server = P.ServerConnection(secret=None, now=0.0)
    server.data_to_send()
    kinds = (E.Hello, E.Proved, E.StatusRequest, E.ResetRequest, E.Bye, E.Pong)
    for c in chunks:
        before = server.state
        try:
            events = server.receive(c, now=0.0)
        except RemoteProtocolError as exc:
            assert exc.code in ("protocol", "version", "auth")
            assert server.state in (before, P.State.WELCOMED)  # a chunk may hold a good hello before the bad part
            break
        assert all(isinstance(e, kinds) for e in events)
        if server.state is P.State.WELCOMED:
            server.welcome(7000, LAYOUT)
    assert server.state is not P.State.STREAMING and server.addr is None  # no token was ever sent
    client = P.ClientConnection(name="x")
    for c in chunks:
        try:
            events = client.receive(c)
        except ProtocolError as exc:
            assert isinstance(exc, RemoteProtocolError)
            break
        assert all(isinstance(e, (E.Welcome, E.Ready, E.Refused, E.ServerBye, E.StatusReport, E.ResetNotice))
                   for e in events)
