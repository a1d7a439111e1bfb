"""The server's sans-I/O core, without a socket: admission, routing, resets, rates and status, as the
actions it returns for the time it is given."""

from __future__ import annotations

import numpy as np
import pytest

from hanim_tools.errors import HanimError
from hanim_tools.marg import sim
from hanim_tools.marg.frames import encode_sample
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.core import (
    PANEL_SLICES,
    Assign,
    Close,
    ForwardReset,
    Notify,
    PerformerSpec,
    Refuse,
    SendControl,
    SendDatagram,
    SendFrames,
    ServerConfig,
    ServerCore,
)

REC = sim.simulate(sim.builtin_motion("arm-raise"), duration=2.0)


def core(**kw) -> ServerCore:
    kw.setdefault("reset_delay", 1.0)
    c = ServerCore(ServerConfig(**kw))
    c.bound(7000)
    return c


def control(actions, session) -> list[dict]:
    """The control messages the actions write to one session."""
    dec = P.ControlDecoder(P.MAX_SERVER_CONTROL)
    return [m for a in actions if isinstance(a, SendControl) and a.session == session for m in dec.feed(a.data)]


class Peer:
    """A client driven through the core: its ClientConnection and what the core sent it."""

    def __init__(self, c: ServerCore, now: float, ip: str = "10.0.0.1", port: int = 40000, performers=None,
                 name: str | None = None) -> None:
        self.core, self.addr = c, (ip, port)
        self.conn = P.ClientConnection(name=name or f"peer{port}", performers=performers)
        self.session, actions = c.accept(ip, now)
        self.events: list = []
        self.feed(actions)

    def feed(self, actions) -> list:
        for a in actions:
            if isinstance(a, SendControl) and a.session == self.session:
                self.events += self.conn.receive(a.data)
            elif isinstance(a, SendDatagram) and a.addr == self.addr:
                self.conn.token(a.data)
        return actions

    def send(self, now: float) -> list:
        return self.feed(self.core.receive(self.session, self.conn.data_to_send(), now))

    def stream(self, now: float) -> Peer:
        self.send(now)  # hello -> welcome
        self.feed(self.core.datagram(self.conn.probe_datagram(), self.addr, now))  # probe -> token
        self.send(now)  # prove -> ready
        assert self.conn.state is P.State.STREAMING
        return self


def samples(c: ServerCore, pid: int, i: int, now: float, sensors=range(15)) -> list:
    """Sample instant ``i`` of every sensor of performer ``pid``'s suit, as datagrams reach it."""
    out = []
    for j in sensors:
        out += c.sensor_datagram(pid, j, encode_sample(j, i, REC.counts[i % len(REC.t), j]), ("127.0.0.1", 9000),
                                 now, int(now * 1e6))
    return out


def test_admission_the_pool_the_limits_and_drops():
    c = core(max_clients=3, per_address=1, pending_per_address=2, max_pending=3)
    a = Peer(c, 0.0, "10.0.0.1").stream(0.1)
    b = Peer(c, 0.0, "10.0.0.2").stream(0.1)
    assert a.conn.layout.roster.names == ["default"]
    # per address: a second client from a's address is refused once it says hello
    third = Peer(c, 0.2, "10.0.0.1")
    actions = third.send(0.3)
    assert any(isinstance(x, E.Refused) and x.code == "busy" for x in third.events)
    assert Close(third.session, "too many clients from 10.0.0.1 (limit 1)") in actions
    # the pre-login pool, per address and in all: when either is full, the oldest silent member makes room
    p1, p2 = Peer(c, 1.0, "10.0.0.9"), Peer(c, 1.1, "10.0.0.9")
    p5 = Peer(c, 1.2, "10.0.0.9")
    assert not c.has(p1.session) and c.has(p2.session) and c.has(p5.session) and c.stats.pending_evicted == 1
    p3 = Peer(c, 1.3, "10.0.0.8")
    p4 = Peer(c, 1.4, "10.0.0.7")  # the pool of three was full: p2, the oldest silent one, goes
    assert not c.has(p2.session) and c.has(p4.session) and c.stats.pending_evicted == 2
    # members that said hello and still talk are not dropped for a newcomer: it is refused
    for p in (p3, p4, p5):
        p.send(1.5)
    session, refused = c.accept("10.0.0.6", 1.6)
    assert not c.has(session) and refused == [Refuse(session, refused[0].data)]
    assert b"pre-login pool full" in refused[0].data
    # ... one welcomed that has said nothing for a second does make room
    p6 = Peer(c, 2.6, "10.0.0.6")
    assert c.has(p6.session) and c.stats.pending_evicted == 3
    # a silent pre-login connection times out at its login deadline
    assert c.expire(p6.session, 2.6 + c.cfg.login_timeout + 0.01)[-1] == Close(p6.session, "handshake timeout")
    # hellos that never prove hold no slot: the streaming clients are counted
    for p in list(c.links._clients.values()):
        if not p.logged_in:
            c.lost(p.conn.session, "test")
    # the server full: max_clients logged in
    Peer(c, 5.0, "10.0.0.3").stream(5.0)
    full = Peer(c, 5.0, "10.0.0.5")
    full.send(5.0)
    assert any(isinstance(x, E.Refused) and "full (3 clients)" in x.reason for x in full.events)
    assert c.status(5.0).clients == 3


def test_the_pre_login_pool_grows_with_the_client_limit():
    """A crowd of 1,000 at a server for 1,010 with a pool of 64: each newcomer evicted a connection whose hello
    was on its way (3,212 evictions in one run of bench_crowd). The pool is a quarter of the client limit now,
    at least 64; one set on its own is kept."""
    assert ServerConfig().pending_pool() == 64 and ServerConfig(max_clients=100).pending_pool() == 64
    assert ServerConfig(max_clients=1000).pending_pool() == 250
    assert ServerConfig(max_clients=1000, max_pending=10).pending_pool() == 10
    c = core(max_clients=1000, per_address=1000, pending_per_address=1000)
    crowd = [Peer(c, 0.001 * k, f"10.0.{k // 200}.{k % 200}") for k in range(251)]  # silent, as a crowd's in flight
    assert [c.has(p.session) for p in crowd] == [False] + [True] * 250 and c.stats.pending_evicted == 1


def test_frames_go_to_the_proven_addresses_of_the_followers_of_their_performer():
    c = core(performers=(PerformerSpec("alice", 8000), PerformerSpec("bob", 8020)))
    everyone = Peer(c, 0.0, port=1).stream(0.0)
    bob_fan = Peer(c, 0.0, port=2, performers=["bob"]).stream(0.0)
    welcome_only = Peer(c, 0.0, port=3)
    welcome_only.send(0.0)  # welcomed, never proven: gets no frames
    sent = {0: [], 1: []}
    for i in range(5):
        for a in samples(c, 0, i, 0.01 * i) + samples(c, 1, i, 0.01 * i):
            if isinstance(a, SendFrames):
                sent[a.performer].append(a)
    assert sent[0] and sent[1]
    assert all(set(a.targets) == {everyone.addr} for a in sent[0])
    assert all(set(a.targets) == {everyone.addr, bob_fan.addr} for a in sent[1])
    assert all(D.decode_frame(f).performer == pid for pid in (0, 1) for a in sent[pid] for f in a.frames)
    # an unknown performer in the hello is refused with the names there are
    stranger = Peer(c, 1.0, port=4, performers=["carol"])
    stranger.send(1.0)
    assert any(isinstance(x, E.Refused) and "no performer carol here (there are: alice, bob)" in x.reason
               for x in stranger.events)


def test_status_is_right_for_several_performers():
    c = core(performers=(PerformerSpec("alice", 8000), PerformerSpec("bob", 8020)), status_interval=1.0)
    c.tick(0.0, 0)  # the rates count from here
    for i in range(100):
        samples(c, 0, i, 0.01 * i)
        samples(c, 1, i, 0.01 * i, sensors=[s for s in range(15) if s != 4])  # bob's sensor 4 never speaks
        c.tick(0.01 * i + 0.005, 0)  # past the coalescing wait: bob's instants go without sensor 4
    st = c.status(1.0)
    # 15 + 14 sensors at 100 Hz for one second: every sample counted, whoever sent it
    assert st.samples_per_s == pytest.approx(2900, rel=0.02) and st.samples == 2900
    assert st.frames_per_s == pytest.approx(200, rel=0.05)
    assert st.stale == {"alice": [], "bob": [4]}
    back = E.ServerStatus.from_json(st.to_json())
    assert back == st


def test_resets_count_down_are_taken_at_a_frame_and_rate_limited():
    c = core(reset_interval=0.5, reset_delay=1.0)
    a = Peer(c, 0.0, port=1).stream(0.0)
    b = Peer(c, 0.0, port=2).stream(0.0)
    samples(c, 0, 0, 0.0)
    a.conn.request_reset("yaw")
    b.feed(a.send(0.1))
    pending = [e for e in b.events if isinstance(e, E.ResetPending)]
    assert pending == [E.ResetPending("yaw", a.conn.name, 1.0, "counting", "", "default")]
    # a second request within the interval is dropped and counted
    a.conn.request_reset("full")
    a.send(0.2)
    assert c.stats.resets_limited == 1
    notices, frames = [], []
    now = 0.1
    while now < 1.3:
        now += 0.05
        acts = samples(c, 0, int(now * 100), now) + c.tick(now, int(now * 1e6))
        b.feed(acts)
        notices += [(x.event, now) for x in acts if isinstance(x, Notify) and isinstance(x.event, E.ResetNotice)]
        frames += [D.decode_frame(f) for x in acts if isinstance(x, SendFrames) for f in x.frames]
    taken = [e for e in b.events if isinstance(e, E.ResetNotice)]
    assert len(taken) == 1 and taken[0].kind == "yaw" and taken[0].performer == "default"
    # taken when the countdown ends (1 s after the request), and heard by the listeners
    (notice, when), = notices
    assert notice == taken[0] and 1.1 <= when <= 1.16
    # The body took it in the core: every frame carries the pose, and the frames from the notice's on are the
    # ones it changed (a yaw reset before a full one leaves them uncalibrated, but turned).
    assert all(f.local is not None and f.root is not None for f in frames)
    first = next(f for f in frames if f.seq == notice.seq)
    before = [f for f in frames if f.seq < notice.seq][-1]
    assert not before.calibrated and not first.calibrated


def test_a_reset_flood_cannot_block_an_honest_reset_nor_flood_the_others():
    """Issue 21: one client asking twice a second cancelled every countdown (an honest reset taken 14.7 s
    late), and with 15 clients each received 511 notices in 15 s."""
    c = core(reset_interval=0.5, reset_delay=3.0)
    honest = Peer(c, 0.0, ip="10.0.0.1", port=1).stream(0.0)
    flood = [Peer(c, 0.0, ip="10.0.0.2", port=10 + k).stream(0.0) for k in range(3)]  # one address
    others = [Peer(c, 0.0, ip=f"10.0.1.{k}", port=100 + k).stream(0.0) for k in range(12)]
    samples(c, 0, 0, 0.0)
    taken, now = [], 0.0
    honest.conn.request_reset("full")
    for o in others:
        o.events.clear()
    honest.feed(honest.send(0.05))
    while now < 15.0:
        now += 0.05
        step = int(round(now * 100))
        if step % 25 == 0:  # every 0.25 s one of the flood's connections asks, in turn: 4 a second
            f = flood[(step // 25) % 3]
            f.conn.request_reset("full")
            acts = f.send(now)
            for o in [honest] + others:
                o.feed(acts)
        acts = samples(c, 0, step, now) + c.tick(now, int(now * 1e6))
        for o in [honest] + others:
            o.feed(acts)
        taken += [(x.event, now) for x in acts if isinstance(x, Notify) and isinstance(x.event, E.ResetNotice)]
    # the honest reset is taken when its countdown ends, by its own requester
    first, when = taken[0]
    assert first.by == honest.conn.name and 3.0 <= when <= 3.15
    # the flood's requests from one address count once per interval; they start countdowns only when none
    # is pending, so at most one reset per countdown (3 s) is taken
    assert len(taken) <= 6
    assert c.stats.resets_limited > 0 and c.stats.resets_joined > 0
    # and everyone else hears a bounded number of notices: counting, then the reset, per countdown
    for o in others:
        notices = [e for e in o.events if isinstance(e, (E.ResetPending, E.ResetNotice))]
        assert len(notices) <= 2 * len(taken) + 2
        assert not [e for e in o.events if isinstance(e, E.ResetPending) and e.state == "cancelled"]


def test_an_operator_replaces_a_pending_countdown_and_a_stronger_kind_does():
    c = core(reset_interval=0.5, reset_delay=2.0, reset_operators=("desk",))
    a = Peer(c, 0.0, ip="10.0.0.1", port=1).stream(0.0)
    b = Peer(c, 0.0, ip="10.0.0.2", port=2).stream(0.0)
    desk = Peer(c, 0.0, ip="10.0.0.3", port=3, name="desk").stream(0.0)
    a.conn.request_reset("yaw")
    a.send(0.1)
    b.conn.request_reset("yaw")  # equal: joins, told only to b
    b.feed(b.send(0.7))
    mine = [e for e in b.events if isinstance(e, E.ResetPending)]
    assert mine[-1].by == a.conn.name and mine[-1].state == "counting" and 1.3 <= mine[-1].delay <= 1.5
    b.conn.request_reset("full")  # stronger: replaces it
    acts = b.send(1.3)
    a.feed(acts)
    assert [e.state for e in a.events if isinstance(e, E.ResetPending)][-2:] == ["cancelled", "counting"]
    desk.conn.request_reset("yaw")  # an operator: replaces even a stronger one
    a.feed(desk.send(1.9))
    last = [e for e in a.events if isinstance(e, E.ResetPending)][-1]
    assert last.kind == "yaw" and last.by == "desk" and last.state == "counting"


def test_a_full_reset_calibrates_every_frame_after_it_for_every_client():
    c = core(reset_delay=0.0)
    early = Peer(c, 0.0, port=1).stream(0.0)
    for i in range(10):
        samples(c, 0, i, 0.01 * i)
    early.conn.request_reset("full")
    acts = early.send(0.1)
    (notice,) = [x.event for x in acts if isinstance(x, Notify)]
    late = Peer(c, 0.2, port=2).stream(0.2)  # joins after the reset
    sent = []
    for i in range(10, 20):
        sent += [f for a in samples(c, 0, i, 0.1 + 0.01 * i) if isinstance(a, SendFrames) and late.addr in a.targets
                 for f in a.frames]
    frames = [D.decode_frame(f) for f in sent]
    assert frames and all(f.calibrated for f in frames) and frames[0].seq >= notice.seq
    # the pose of the default pose at the reset: the sensors' mounting gone, the joints near the identity
    assert max(np.degrees(np.max(np.abs(2 * np.arccos(np.clip(np.abs(f.local[:, 0]), 0, 1))))) for f in frames[:3]) < 5


@pytest.mark.parametrize("silence", [0.4, 1.5])
def test_a_reset_takes_a_sensor_that_is_late_and_names_one_that_is_gone(caplog, silence):
    """l_shoulder's sensor (9) sends nothing for ``silence`` s before the reset: past the stale time
    (0.2 s), as a starved machine's sample can be. Within a second it takes part with its last
    orientation (it stayed uncalibrated: 19 degrees off for ever); silent longer, the reset names it."""
    c = core(reset_delay=0.0)
    peer = Peer(c, 0.0, port=1).stream(0.0)
    others = [j for j in range(15) if j != 9]
    for i in range(10):
        samples(c, 0, i, 0.01 * i)
    n = int(round(silence * 100))
    for i in range(10, 10 + n):  # each instant sent on its coalescing deadline, as the server's timer does
        samples(c, 0, i, 0.01 * i, sensors=others)
        c.tick(0.01 * i + 0.005, int((0.01 * i + 0.005) * 1e6))
    peer.conn.request_reset("full")
    with caplog.at_level("WARNING", logger="hanim_tools.mutup.server"):
        peer.send(0.01 * (10 + n))
    sent = []
    for i in range(10 + n, 20 + n):
        sent += [f for a in samples(c, 0, i, 0.01 * i) if isinstance(a, SendFrames) for f in a.frames]
    frames = [D.decode_frame(f) for f in sent]
    assert frames and all(f.calibrated for f in frames)
    shoulder = max(np.degrees(2 * np.arccos(np.clip(abs(f.local[9, 0]), 0, 1))) for f in frames)
    warned = [r.getMessage() for r in caplog.records if "calibration is unchanged" in r.getMessage()]
    if silence < 1.0:
        assert shoulder < 5 and warned == []  # standing in the default pose: about the identity
    else:
        assert shoulder > 10 and warned == [
            "full reset: nothing from sensor 9 (l_shoulder) in the last 1 s: its calibration is unchanged"]


def test_an_edge_forwards_resets_and_relays_its_origins():
    c = core(layout="none")
    c.performers[0].upstream_resets = True
    a = Peer(c, 0.0).stream(0.0)
    a.conn.request_reset("full")
    assert ForwardReset(0, "full", a.conn.name) in a.send(0.1)
    frame = D.encode_frame(77, 5, 1, REC.q_sensor[0], np.zeros(15, np.uint8))
    sent = c.frames(0, [frame, frame], 0.2, renumber=True)
    seqs = [D.decode_frame(f).seq for f in sent[0].frames]
    assert seqs == [1, 2]  # this server's numbering, whatever the origin's
    a.feed(c.relay_reset(0, "full", "origin-user"))
    assert [e for e in a.events if isinstance(e, E.ResetNotice)] == [E.ResetNotice(3, "origin-user", "full", "default")]


def test_tokens_are_rate_limited_and_bad_datagrams_counted():
    c = core(token_rate=2.0)
    peers = [Peer(c, 0.0, f"10.0.1.{k}", port=k) for k in range(5)]
    for p in peers:
        p.send(0.0)
    tokens = [c.datagram(p.conn.probe_datagram(), p.addr, 0.0) for p in peers]
    assert sum(1 for t in tokens if t) == 2 and c.stats.tokens_limited == 3
    assert c.datagram(b"junk", ("10.0.0.1", 1), 0.0) == [] and c.stats.bad_data_datagrams == 1


def test_sensor_datagrams_from_other_sources_are_refused():
    c = core(sensor_sources=("192.168.1.0/24",))
    data = encode_sample(0, 0, REC.counts[0, 0])
    assert c.sensor_datagram(0, 0, data, ("10.0.0.1", 9), 0.0, 0) == []
    assert c.stats.rejected_sensor_datagrams == 1
    c.sensor_datagram(0, 0, data, ("192.168.1.20", 9), 0.0, 0)
    assert c.performers[0].hub.samples == 1


def test_assignments_are_rate_limited_and_the_upstream_is_pushed():
    c = core(layout="none")
    a = Peer(c, 0.0).stream(0.0)
    a.conn.request_assign("aa:bb/0", "l_knee")
    assert Assign(a.session, "aa:bb/0", "l_knee") in a.send(0.0)
    a.conn.request_assign("aa:bb/0", "r_knee")
    assert not any(isinstance(x, Assign) for x in a.send(0.05)) and c.stats.assigns_limited == 1
    a.feed(c.set_upstream("down", "NATS is gone"))
    assert E.Upstream("down", "NATS is gone") in a.events
    # a shut-down server says bye to everyone and closes them
    actions = c.shutdown()
    a.feed(actions)
    assert any(isinstance(x, E.ServerBye) for x in a.events) and Close(a.session, "server shutting down") in actions


def test_the_core_says_when_the_server_is_behind(caplog):
    """Issue 32, item 6 and issue 31: overload looked like a handshake problem, the server never said it was
    behind. The core measures how late its timers come (the time it is given against the deadline it
    asked for), states it in the status (behind_ms), warns in the status line, and says it in the reason a
    handshake that timed out is refused with."""
    import logging

    c = ServerCore(ServerConfig(status_interval=1.0))
    c.tick(0.0, 0)
    due = c.next_deadline()
    c.tick(due + 0.8, 0)  # a loop held 0.8 s past the deadline
    assert c.status(due + 0.8).behind_ms == pytest.approx(800, abs=1)
    assert c.links.behind == pytest.approx(0.8, abs=1e-6)
    with caplog.at_level(logging.WARNING, logger="hanim_tools.mutup.core"):
        while True:
            d = c.next_deadline()
            c.tick(d, 0)
            if any("behind" in r.message for r in caplog.records):
                break
    assert any("the server is behind" in r.message and "800 ms late" in r.message for r in caplog.records)
    d = c.next_deadline()
    c.tick(d, 0)
    assert c.status(d).behind_ms < 1  # the next interval starts over


def test_a_flooded_performer_takes_its_share_and_not_another_performers():
    """Issue 31, item 5: 71,000-98,000 valid datagrams a second on alice's ports took bob from 100 to 60-92
    frames/s and his median latency to 0.7-0.96 s. Each performer's intake is capped at four times its
    suit's rate (with a second's burst): alice's flood is dropped before it is decoded, bob's frames go on."""
    c = core(performers=(PerformerSpec("alice", 8000), PerformerSpec("bob", 8020)), status_interval=1e9)
    bob_frames = 0
    for i in range(300):  # 3 s at 100 Hz
        now = 0.01 * i
        for _ in range(50):  # alice: 50 times her instant, 75,000 datagrams a second
            samples(c, 0, i, now)
        got = samples(c, 1, i, now)
        bob_frames += sum(1 for a in got if isinstance(a, SendFrames) and a.performer == 1)
    flooded = c.stats.flooded_sensor_datagrams
    # alice may send 6,000 a second (and a burst of 6,000 at first): of 225,000, all but about 24,000 dropped
    assert 190_000 < flooded < 205_000, flooded
    assert bob_frames >= 295  # one per instant: bob unhurt
    assert c.status(3.0).flooded_sensor_datagrams == flooded


def test_a_batch_of_datagrams_gives_the_frames_one_at_a_time_would():
    """The sensor ports hand the core what arrived in one turn of the loop as one batch: the same frames,
    bit for bit, as the datagrams one by one at that time, in one SendFrames a performer."""
    rec = sim.simulate(sim.builtin_motion("walk"), duration=1.0, model=sim.SensorModel(seed=2))
    grams = [(float(rec.t[i]), k, d) for i, items in sim.udp_datagrams(rec, "sensor") for k, d in items]
    one, batched = core(calibration=rec.calibration), core(calibration=rec.calibration)
    src = ("127.0.0.1", 5000)
    singly, together = [], []
    for at in range(0, len(grams), 15):  # a suit's datagrams of one instant arrive in one turn
        now = grams[at][0]
        group = grams[at:at + 15]
        for _, k, d in group:
            singly += [f for a in one.sensor_datagram(0, k, d, src, now, 0) if isinstance(a, SendFrames)
                       for f in a.frames]
        sends = [a for a in batched.sensor_datagrams([(0, k, d, src) for _, k, d in group], now, 0)
                 if isinstance(a, SendFrames)]
        assert len(sends) <= 1
        together += [f for a in sends for f in a.frames]
    assert len(singly) > 40 and together == singly


def test_the_panel_goes_to_a_slice_of_the_clients_at_a_time_and_to_each_once_an_interval():
    """At 10,000 clients the panel to every client at once held the loop for half a second each second
    (sensor datagrams waited; pongs came late and clients were dropped). Now a tenth of them get it at a
    time, encoded once, and every client still gets one each interval."""
    c = core(panel_interval=1.0, per_address=100)
    peers = [Peer(c, 0.0, ip=f"10.0.{k // 10}.{k % 10 + 1}", port=40000 + k).stream(0.01) for k in range(35)]
    got: dict[int, int] = {}
    per_tick = []
    for k in range(PANEL_SLICES):
        told = {a.session: a.data for a in c.tick(2.0 + 0.101 * k, 0)
                if isinstance(a, SendControl) and b'"sensors"' in a.data}
        per_tick.append(len(told))
        for session in told:
            got[session] = got.get(session, 0) + 1
        assert len(set(told.values())) <= 1  # one encoding for the slice
    assert got == {p.session: 1 for p in peers}
    assert max(per_tick) <= -(-len(peers) // PANEL_SLICES)
    # a pushed panel (an assignment changed it) goes to everyone at once
    pushed = {a.session for a in c.set_panel([{"sensor": 0}], 3.5, push=True) if isinstance(a, SendControl)}
    assert pushed == {p.session for p in peers}


def test_a_server_too_far_behind_sheds_the_older_datagrams_of_each_port_and_counts_them():
    """Twenty suits on a slow machine took 3 s a turn of the loop, and no client could log in. A turn's
    batch past the budget, while the timers come late, keeps each port's newest datagrams only."""
    from hanim_tools.mutup.core import BATCH_BUDGET, SHED_BEHIND
    from hanim_tools.mutup.limits import shed

    batch = [(pid, k, bytes([i]), ("127.0.0.1", 9000)) for i in range(10) for pid in range(4) for k in range(15)]
    kept = shed(batch, 120)  # 60 ports: two each, the newest, in order
    assert len(kept) == 120 and [d[0] for _, _, d, _ in kept[:60]] == [8] * 60 and kept == [b for b in batch if b[2][0] >= 8]
    assert shed(batch[:3], 1) == batch[:3]  # one at least, for each port

    def behind(c, late):  # the core's next timer comes ``late`` seconds after it asked for it
        when = c.next_deadline()
        c.tick(when + late, int((when + late) * 1e6))

    c = core(performers=tuple(PerformerSpec(f"p{k}", 9000 + 20 * k) for k in range(4)))
    big = [(pid, k, encode_sample(k, i, REC.counts[i, k]), ("127.0.0.1", 9000))
           for i in range(BATCH_BUDGET // 60 + 5) for pid in range(4) for k in range(15)]
    c.tick(0.5, 500_000)
    behind(c, 0.0)
    c.sensor_datagrams(big, 1.0, 1_000_000)  # on time: all of it decoded
    assert c.stats.shed_sensor_datagrams == 0 and c.performers[0].hub.samples == len(big) // 4
    later = [(pid, k, encode_sample(k, 20 + i, REC.counts[i, k]), a) for i, (pid, k, _, a) in
             ((j // 60, b) for j, b in enumerate(big))]
    behind(c, SHED_BEHIND + 0.5)
    c.sensor_datagrams(later, 3.0, 3_000_000)
    keep = BATCH_BUDGET // 60
    assert c.stats.shed_sensor_datagrams == len(later) - 60 * keep
    assert c.performers[0].hub.samples == len(big) // 4 + 15 * keep
    assert c.status(3.0).shed_sensor_datagrams == c.stats.shed_sensor_datagrams


def test_a_server_of_thirty_two_performers_welcomes_its_clients_and_shows_every_sensor():
    """Ten performers' welcome was 4,548 bytes, past the 4,096-byte control limit: the server raised on
    every login and no client got in. A server's messages may take the u16 length's 65,535 bytes."""
    names = [f"performer-{k:02d}" for k in range(E.MAX_PERFORMERS)]
    c = core(performers=tuple(PerformerSpec(n, 9000 + 20 * k) for k, n in enumerate(names)), panel_interval=0.5)
    p = Peer(c, 0.0).stream(0.01)
    assert list(p.conn.layout.roster.names) == names
    # the panel, every sensor of every performer (the clients get it in slices over its interval)
    told = [m for k in range(PANEL_SLICES) for m in control(c.tick(1.0 + 0.051 * k, 0), p.session)]
    panel = [m for m in told if m["type"] == "sensors"]
    assert panel and len(panel[0]["rows"]) == 15 * len(names)
    with pytest.raises(HanimError, match="at most 32"):
        ServerConfig(performers=tuple((f"p{k}", 9000 + 20 * k) for k in range(E.MAX_PERFORMERS + 1))).performer_specs()


def test_late_and_out_of_step_datagrams_do_not_shorten_the_walk():
    """Issue 31: on a machine at load 4 to 8 the live walk came out 10.88 m for 12.00 m. A loaded machine
    delivers a suit's datagrams late and out of step (here each 0 to 50 ms late, each port in its order,
    the timers every 2 ms): instants went out 2 ms after their first sample, the body solved half of
    them on sensors one sample old, and the walk came out 1.3 m short. Instants now wait to be whole."""
    from hanim_tools.mutup.offline import pose_arrays

    rec = sim.simulate(sim.builtin_motion("walk"), duration=8.0, model=sim.SensorModel(seed=1))
    grams = [(float(rec.t[i]), k, d) for i, items in sim.udp_datagrams(rec, "sensor") for k, d in items]
    rng = np.random.default_rng(0)

    def walked(jitter: float) -> float:
        c = core(calibration=rec.calibration, status_interval=1e9)
        frames, last, events = [], {}, []
        for t, k, d in grams:
            t = max(t + rng.uniform(0.0, jitter), last.get(k, 0.0))  # one port's datagrams stay in order
            last[k] = t
            events.append((t, 1, k, d))
        events += [(t, 0, 0, b"") for t in np.arange(0.0, 8.5, 0.002)]
        reset = False
        for t, kind, k, d in sorted(events, key=lambda e: (e[0], e[1])):
            if not reset and t >= 1.0:
                c.take_reset(0, "full", "test", t)
                reset = True
            acts = c.tick(t, int(t * 1e6)) if kind == 0 else c.sensor_datagram(0, k, d, ("127.0.0.1", 1), t,
                                                                                int(t * 1e6))
            frames += [D.decode_frame(f, 15) for a in acts if isinstance(a, SendFrames) for f in a.frames]
        root = pose_arrays(frames)["root"]
        return float(np.hypot(*(root[-1] - root[0])[[0, 2]]))

    steady, late = walked(0.0), walked(0.05)
    assert steady > 5.0 and abs(late - steady) < 0.01 * steady, (steady, late)
