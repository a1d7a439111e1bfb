"""Fan-out on NATS, against real nats-server nodes started here (a three-node cluster on loopback):
an origin publishes every frame unchanged, edges serve MUTUP clients from it, a direct subscriber reads
the subject; killing a node keeps every edge streaming, an origin's restart shows as stale sensors and
then recovery, an edge that loses NATS says so and recovers; NATS logins are enforced."""

from __future__ import annotations

import asyncio
import json
import subprocess
import time

import nats
import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.adapters.nats_edge import Edge, NatsClient
from hanim_tools.adapters.nats_trust import Signer
from hanim_tools.adapters.natsbus import NatsOptions, Publisher, connect, fetch_layout
from hanim_tools.errors import HanimError
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.core import ServerCore
from hanim_tools.mutup.datagrams import STATUS_STALE, encode_frame
from hanim_tools.mutup.server import MutupServer, PerformerSpec, ServerConfig

from .helpers import BIN, Frames, Sensors, free_ports, run_together, until, wait_port
from .nats_cluster import Cluster, self_signed


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path, 3).start()
    try:
        yield c
    finally:
        c.stop()


async def _origin(nats_urls, performers=(("alice", None),)):
    base = free_ports(21 * len(performers) + 1)
    specs = tuple((name, base + 20 * k, None) for k, (name, _) in enumerate(performers))
    server = MutupServer(ServerConfig(port=base + 21 * len(performers), performers=specs, status_interval=60,
                                      reset_delay=0.3))
    await server.start()
    nc = await connect(NatsOptions(nats_urls, name="origin"))
    pub = Publisher(server.feed, nc)
    await pub.start()
    sensors = [Sensors(base + 20 * k) for k in range(len(performers))]
    return server, pub, sensors


async def _edge(nats_urls, performers=("alice",)):
    watchers: list = []
    nc = await connect(NatsOptions(nats_urls, name="edge"), watchers=watchers)
    layouts = [await fetch_layout(nc, "hanim", p) for p in performers]
    port = free_ports(1)
    lay = layouts[0]
    edge = Edge(nc, list(performers), watchers=watchers,
                origin_ids={p: la.roster.id_of(p) for p, la in zip(performers, layouts)})
    server = MutupServer(ServerConfig(port=port, layout="none", names=lay.names, parents=lay.parents,
                                      rate_hz=lay.rate, estimator=lay.estimator, calibrated=lay.calibrated,
                                      performers=tuple(PerformerSpec(p, shape=la.body_of(p))
                                                       for p, la in zip(performers, layouts)),
                                      status_interval=60), [edge])
    await server.start()
    return server, edge, port


async def _collect(client, frames, stamp=True):
    async for f in client.frames():
        frames.append((time.monotonic(), f) if stamp else f)


def test_the_origin_publishes_every_frame_unchanged_and_its_layout(cluster):
    async def main():
        server, pub, sensors = await _origin(cluster.urls[:1])
        sub_nc = await connect(NatsOptions([cluster.urls[2]], name="listener"))  # another node of the cluster
        on_nats = []

        async def on(msg):
            on_nats.append(msg.data)

        await sub_nc.subscribe("hanim.alice.frames", cb=on)
        layout = await fetch_layout(sub_nc, "hanim", "alice")
        direct = MutupClient("127.0.0.1", server.ports[0], name="direct")
        mutup = []
        task = asyncio.ensure_future(_collect(direct, mutup, stamp=False))
        sensors[0].start()
        await until(lambda: len(mutup) > 220, what="frames on MUTUP")
        await sensors[0].stop()
        await until(lambda: len({f.raw for f in mutup} - set(on_nats)) <= 5, 5, "the same frames on NATS")
        task.cancel()
        await direct.close()
        await sub_nc.close()
        await pub.close()
        sensors[0].close()
        await server.close()
        return layout, on_nats, mutup

    layout, on_nats, mutup = asyncio.run(asyncio.wait_for(main(), 40))
    assert layout.names == server_names() and layout.roster.names == ["alice"]
    assert len(on_nats) > 200
    # Byte for byte the datagrams the origin's own MUTUP clients get.
    raw = {f.raw for f in mutup}
    common = [d for d in on_nats if d in raw]
    assert len(common) >= len(mutup) - 5 and len(common) > 200


def server_names():
    from hanim_tools.skeleton import ANDY15_NAMES

    return ANDY15_NAMES


def test_edges_keep_streaming_when_a_cluster_node_dies_and_see_the_origin_restart(cluster):
    async def main():
        server, pub, sensors = await _origin([cluster.urls[0]])
        edges = [await _edge([cluster.urls[1], cluster.urls[2]]), await _edge([cluster.urls[2], cluster.urls[1]])]
        clients = [MutupClient("127.0.0.1", port, name=f"viewer{k}") for k, (_, _, port) in enumerate(edges)]
        got = [[] for _ in clients]
        tasks = [asyncio.ensure_future(_collect(c, g)) for c, g in zip(clients, got)]
        sensors[0].start()
        await until(lambda: all(len(g) > 100 for g in got), what="both edges streaming")
        t_kill = time.monotonic()
        cluster.nodes[1].kill()  # edge 0's node; edge 1 is on node 2

        def live_since(g, t0, n):
            return sum(1 for t, f in g if t > t0 and not np.any(f.status & STATUS_STALE)) >= n

        await until(lambda: all(live_since(g, t_kill + 0.5, 100) for g in got), 10, "live frames after the kill")
        # The origin restarts: its publisher and server go, then come back (new frame numbers).
        t_down = time.monotonic()
        await pub.close()
        await sensors[0].stop()
        sensors[0].close()
        await server.close()

        def stale_since(g, t0):
            return any(t > t0 + 0.5 and np.all(f.status[f.present] & STATUS_STALE) for t, f in g)

        await until(lambda: all(stale_since(g, t_down) for g in got), 5, "stale frames from every edge")
        server2, pub2, sensors2 = await _origin([cluster.urls[0]])
        t_up = time.monotonic()
        sensors2[0].start()
        await until(lambda: all(live_since(g, t_up, 101) for g in got), 10, "live frames after the restart")
        await sensors2[0].stop()
        for t in tasks:
            t.cancel()
        for c in clients:
            await c.close()
        for s, e, _ in edges:
            await e.close()
            await s.close()
        await pub2.close()
        sensors2[0].close()
        await server2.close()
        return got, t_kill, t_down, t_up

    got, t_kill, t_down, t_up = asyncio.run(asyncio.wait_for(main(), 60))
    for frames in got:
        times = np.array([t for t, _ in frames])
        live = [(t, f) for t, f in frames if not np.any(f.status & STATUS_STALE)]
        # Killing a NATS node: the longest gap in live frames around it is under 2 s.
        around = np.array([t for t, _ in live if t_kill - 1 < t < t_down])
        assert len(around) > 100 and np.diff(around).max() < 2.0, np.diff(around).max()
        # The origin's restart: every sensor stale while it is gone, then live frames again.
        gone = [f for t, f in frames if t_down + 0.5 < t < t_up]
        assert gone and all(np.all(f.status[f.present] & STATUS_STALE) for f in gone)
        assert sum(1 for t, _ in live if t > t_up) > 100
        # The edge numbers frames itself: no jump back at the restart for its clients.
        assert np.all(np.diff([f.seq for _, f in frames]) > 0) and len(times) > 300


def test_an_edge_client_that_joins_after_a_reset_gets_the_calibrated_pose(cluster):
    """The origin solves the body: an edge's client present at a full reset (asked for through the edge)
    and one that connects to the edge after it get the same rotations on the same frames."""
    async def main():
        server, pub, sensors = await _origin([cluster.urls[0]])
        eserver, edge, port = await _edge([cluster.urls[1]])
        sensors[0].start()
        early = Frames(MutupClient("127.0.0.1", port, name="early"))
        await early.until(30)
        await early.client.request_reset("full")
        notices: list = []
        await until(lambda: bool(notices.extend(early.client.take_resets()) or notices), 10, "the reset")
        late = Frames(MutupClient("127.0.0.1", port, name="late"))
        await late.until(100)
        await sensors[0].stop()
        got = await early.close(), await late.close()
        await edge.close()
        await eserver.close()
        await pub.close()
        sensors[0].close()
        await server.close()
        return notices[0], *got

    notice, early, late = asyncio.run(asyncio.wait_for(main(), 60))
    assert notice.kind == "full" and notice.by == "early"
    assert all(f.calibrated for f in late) and not any(f.calibrated for f in early if f.seq < notice.seq)
    a = {f.seq: f for f in early}
    common = [f for f in late if f.seq in a]
    assert len(common) >= 50
    for f in common:
        assert np.degrees(quat.angle_between(a[f.seq].local, f.local)).max() < 0.1
        np.testing.assert_allclose(a[f.seq].root, f.root, atol=1e-4)


def test_an_edge_that_loses_nats_tells_its_clients_and_recovers(cluster):
    async def main():
        server, pub, sensors = await _origin([cluster.urls[0]])
        eserver, edge, port = await _edge([cluster.urls[1]])
        client = MutupClient("127.0.0.1", port, name="viewer")
        got = []
        task = asyncio.ensure_future(_collect(client, got))
        sensors[0].start()
        await until(lambda: len(got) > 100, what="the edge streaming")
        states = []

        def upstream(want: str) -> bool:
            states.append((time.monotonic(), client.upstream.state))
            return states[-1][1] == want

        t_kill = time.monotonic()
        for node in cluster.nodes:  # NATS is gone (a client fails over to any node it learnt of: all go)
            node.kill()
        await until(lambda: upstream("down"), 6, "the client told NATS is down")
        await until(lambda: any(t > states[-1][0] + 0.3 and np.all(f.status[f.present] & STATUS_STALE)
                                for t, f in got), 5, "stale frames while NATS is gone")
        for node in cluster.nodes:
            node.start()
        t_back = time.monotonic()
        await until(lambda: upstream("connected"), 15, "the client told NATS is back")
        await until(lambda: sum(1 for t, f in got if t > t_back and not np.any(f.status & STATUS_STALE)) > 100,
                    10, "live frames again")
        await sensors[0].stop()
        task.cancel()
        await client.close()
        await edge.close()
        await eserver.close()
        await pub.close()
        sensors[0].close()
        await server.close()
        return got, states, t_kill, t_back

    got, states, t_kill, t_back = asyncio.run(asyncio.wait_for(main(), 60))
    down = [t for t, s in states if s == "down"]
    assert down and down[0] - t_kill < 4.0  # the clients are told
    assert states[-1][1] == "connected"  # and told when it is back
    live_after = [t for t, f in got if t > t_back and not np.any(f.status & STATUS_STALE)]
    assert len(live_after) > 100  # frames flow again
    during = [f for t, f in got if down[0] < t < t_back]
    assert during and all(np.all(f.status[f.present] & STATUS_STALE) for f in during)


def test_the_command_line_origin_edge_and_direct_subscriber(cluster, tmp_path):
    from .helpers import start, stop

    base = free_ports(18)
    origin_port, edge_port = base + 15, base + 16
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    origin = start(["hanim-serve", "--port", str(origin_port), "--sensor-port", str(base), "--calibration", str(cal),
                    "--publish", cluster.urls[0], "--reset-delay", "0.5", "-q"])
    edge = sim = None
    try:
        wait_port(origin_port)
        sim = start(["hanim-sim", "--motion", "arm-raise", "--loop", "--port", str(base), "-q"])
        edge = start(["hanim-serve", "--source", f"{cluster.urls[1]},{cluster.urls[2]}", "--port", str(edge_port),
                      "-q"])
        wait_port(edge_port)
        via_edge = subprocess.Popen([str(BIN / "hanim-stream"), "--server", "127.0.0.1", "--port", str(edge_port),
                                     "--events", "--format", "jsonl", "--count", "300", "--reset", "--no-reconnect",
                                     "-o", str(tmp_path / "edge.jsonl"), "-q"], stderr=subprocess.PIPE, text=True)
        direct = subprocess.run([str(BIN / "hanim-stream"), "--nats", cluster.urls[2], "--events", "--format",
                                 "jsonl", "--count", "300", "-o", str(tmp_path / "direct.jsonl"), "-q"],
                                capture_output=True, text=True, timeout=60)
        _, err = via_edge.communicate(timeout=60)
    finally:
        stop(sim, edge, origin)
    assert direct.returncode == 0, direct.stderr
    assert via_edge.returncode == 0, err
    for name in ("edge.jsonl", "direct.jsonl"):
        lines = [json.loads(x) for x in (tmp_path / name).read_text().splitlines()]
        # live: most frames with every sensor fresh (250 of 300 on a quiet machine, 152 seen with four
        # test workers on two cores, the simulator starved)
        assert len(lines) == 300 and sum(1 for x in lines if not x["stale"]) > 120
    # The edge's client asked for a reset: the origin's countdown took it, and it came back through NATS
    # to every subscriber: the edge's client and the direct one are both calibrated by the end.
    edge_lines = [json.loads(x) for x in (tmp_path / "edge.jsonl").read_text().splitlines()]
    assert edge_lines[-1]["calibrated"]


def test_nats_logins_are_enforced_and_a_refusal_is_one_clear_error(tmp_path):
    c = Cluster(tmp_path, 1, users={"origin": "s3cret"}).start()
    try:
        port = free_ports(16)
        bad = subprocess.run([str(BIN / "hanim-serve"), "--port", str(port + 15), "--sensor-port", str(port),
                              "--publish", c.urls[0], "--nats-user", "origin", "--nats-password", "wrong"],
                             capture_output=True, text=True, timeout=30)
        assert bad.returncode == 2 and "cannot connect to NATS" in bad.stderr and "Traceback" not in bad.stderr
        assert "authorization" in bad.stderr.lower()

        async def main():
            with pytest.raises(HanimError, match="cannot connect to NATS"):
                await connect(NatsOptions(c.urls, name="anonymous"))
            nc = await connect(NatsOptions(c.urls, user="origin", password="s3cret", name="ok"))
            ok = nc.is_connected
            await nc.close()
            return ok

        assert asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        c.stop()


def test_tls_and_token_logins_from_the_command_line(tmp_path):
    """A NATS node that speaks only TLS and wants a token: a direct subscriber with the CA and the token
    streams; without the CA or the token it is refused at once, with one clear line."""
    cert, key = self_signed(tmp_path)
    c = Cluster(tmp_path, 1, token="t0ken", tls=(cert, key)).start_tls()
    base = free_ports(16)
    url = f"tls://127.0.0.1:{c.nodes[0].port}"
    origin = subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(base + 15), "--sensor-port", str(base),
                               "--publish", url, "--nats-tls-ca", str(cert), "--nats-token", "t0ken", "-q"],
                              stderr=subprocess.PIPE, text=True)
    try:
        wait_port(base + 15)
        assert origin.poll() is None, origin.communicate()[1]
        # the three subscribers at once
        ok, no_ca, no_token = run_together(
            ["hanim-stream", "--nats", url, "--nats-tls-ca", cert, "--nats-token", "t0ken", "--events", "--format",
             "jsonl", "--count", "5", "-q"],
            ["hanim-stream", "--nats", url, "--nats-token", "t0ken", "--count", "1"],
            ["hanim-stream", "--nats", url, "--nats-tls-ca", cert, "--count", "1"], timeout=30)
    finally:
        origin.send_signal(2)
        origin.communicate(timeout=10)
        c.stop()
    assert ok.returncode == 0, ok.stderr
    assert len(ok.stdout.splitlines()) == 5  # heartbeat frames: the origin has no sensors, its frames still flow
    for bad in (no_ca, no_token):  # one line each, at once (neither is retried), no asyncio chatter
        assert bad.returncode == 2 and bad.stderr.startswith("hanim-stream: error: cannot connect to NATS"), bad.stderr
        assert len(bad.stderr.splitlines()) == 1, bad.stderr
    assert "its TLS certificate is not trusted (self-signed certificate)" in no_ca.stderr
    assert "authorization" in no_token.stderr.lower()


@pytest.mark.browser
def test_the_page_streams_a_performer_read_straight_from_nats(tmp_path):
    from .browser import open_viewer, playwright
    from .helpers import start, stop, wait_url

    c = Cluster(tmp_path, 1).start()
    base = free_ports(17)
    origin = start(["hanim-serve", "--port", str(base + 15), "--sensor-port", str(base), "--publish", c.urls[0],
                    "-q"])
    sim = view = None
    try:
        wait_port(base + 15)
        sim = start(["hanim-sim", "--motion", "arm-raise", "--loop", "--port", str(base), "-q"])
        view = start(["hanim-stream", "--nats", c.urls[0], "--view", "--http-port", str(base + 16), "-q"],
                     stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url)
            page.wait_for_function("window.hanimViewer.applied > 50", timeout=20000)
            status = page.text_content("#connection")
            stale = page.evaluate("window.hanimViewer.lastFrame.stale")
            browser.close()
    finally:
        stop(view, sim, origin)
        c.stop()
    assert status == "connected" and stale == []
    assert [x for x in console if x[0] in ("error", "pageerror")] == []


def _rogue_frame(seq: int, performer: int, ts: int | None = None) -> bytes:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (15, 1))
    return encode_frame(seq, seq & 0xFFFF, ts or time.time_ns() // 1000, q, np.zeros(15, np.uint8),
                        performer=performer, local=q, root=(9.0, 9.0, 9.0), calibrated=True)


def test_nats_without_permissions_cannot_drive_an_edge_or_a_subscriber(cluster, caplog):
    """Issue 21, item 12: with no permissions on NATS, a rogue's 300 well-formed frames for an unknown
    performer reached edge clients, 5,000 reset events became 5,000 relayed resets, 2,000 .control
    requests became 3,751 countdown notices, and one 3-joint layout event crashed the direct subscriber."""
    async def main():
        server, pub, sensors = await _origin([cluster.urls[0]])
        eserver, edge, port = await _edge([cluster.urls[1]])
        direct = NatsClient(NatsOptions([cluster.urls[2]], name="direct"), "alice")
        sensors[0].start()
        viewer = Frames(MutupClient("127.0.0.1", port, name="viewer"))
        got_direct = Frames(direct)
        await viewer.until(30)
        await got_direct.until(30)
        rogue = await nats.connect(cluster.urls[1])
        for k in range(300):  # well-formed frames of a performer the origin does not have
            await rogue.publish("hanim.alice.frames", _rogue_frame(10_000 + k, 7))
        for k in range(5000):
            await rogue.publish("hanim.alice.events", json.dumps(
                {"type": "reset", "seq": k, "by": "rogue", "kind": "full", "performer": "alice"}).encode())
        three = ServerConfig(names=("hips", "spine", "head"), parents=(-1, 0, 1), layout="none",
                             performers=(PerformerSpec("alice"),))
        await rogue.publish("hanim.alice.events", json.dumps(
            {"type": "layout", **ServerCore(three).layout().to_json()}).encode())  # a valid one, of 3 joints
        for _ in range(2000):
            await rogue.publish("hanim.alice.control", b'{"type": "reset", "kind": "full", "by": "rogue"}')
        await rogue.flush()
        await rogue.close()
        n0, d0 = len(viewer.items), len(got_direct.items)
        await viewer.until(n0 + 150)
        await got_direct.until(d0 + 150)  # the direct subscriber streams on, with the origin's layout
        layout = direct.layout
        resets = viewer.client.take_resets()
        pending = viewer.client.take_pending()
        await sensors[0].stop()
        frames, dframes = await viewer.close(), await got_direct.close()
        await direct.close()
        await edge.close()
        await eserver.close()
        await pub.close()
        sensors[0].close()
        await server.close()
        return frames, dframes, resets, pending, layout, edge, pub

    with caplog.at_level("WARNING"):
        frames, dframes, resets, pending, layout, edge, pub = asyncio.run(asyncio.wait_for(main(), 60))
    assert not [f for f in frames + dframes if f.root is not None and np.allclose(f.root, 9.0)]
    assert len(resets) <= 8 and len(pending) <= 8  # 5,000 forged resets and 2,000 requests: a handful
    assert layout.sensors == 15 and len(layout.names) == 15
    assert edge.complain.total >= 5000 and pub.refused.total >= 1900
    assert "Traceback" not in caplog.text
    lines = [r for r in caplog.records if r.name.startswith("hanim_tools.adapters")]
    assert len(lines) < 20  # one line per kind of refusal, not one per message


def test_with_the_origins_key_an_edge_takes_only_what_the_origin_signed(cluster):
    key = b"k" * 32

    async def main():
        base = free_ports(22)
        server = MutupServer(ServerConfig(port=base + 21, sensor_port=base, status_interval=60, reset_delay=0.2))
        await server.start()
        nc = await connect(NatsOptions([cluster.urls[0]], name="origin", key=key))
        pub = Publisher(server.feed, nc, signer=Signer(key))
        await pub.start()
        sensors = Sensors(base)
        watchers: list = []
        enc = await connect(NatsOptions([cluster.urls[1]], name="edge"), watchers=watchers)
        lay = await fetch_layout(enc, "hanim", "default", signer=Signer(key))
        with pytest.raises(HanimError, match="signed"):  # a wrong key never gets a layout it trusts
            await fetch_layout(enc, "hanim", "default", timeout=2.5, signer=Signer(b"x" * 32))
        eport = free_ports(1)
        edge = Edge(enc, ["default"], watchers=watchers, origin_ids={"default": 0}, signer=Signer(key))
        eserver = MutupServer(ServerConfig(port=eport, layout="none", names=lay.names, parents=lay.parents,
                                           rate_hz=lay.rate, calibrated=lay.calibrated, status_interval=60), [edge])
        await eserver.start()
        sensors.start()
        viewer = Frames(MutupClient("127.0.0.1", eport, name="viewer"))
        await viewer.until(20)
        rogue = await nats.connect(cluster.urls[2])
        for k in range(100):  # the right performer, well-formed, unsigned
            await rogue.publish("hanim.default.frames", _rogue_frame(50_000 + k, 0))
        await rogue.request("hanim.default.control", b'{"type": "reset", "kind": "full", "by": "rogue"}',
                            timeout=2)
        await rogue.close()
        n0 = len(viewer.items)
        await viewer.until(n0 + 50)
        await viewer.client.request_reset("full")  # through the edge: signed with the key, taken
        notices: list = []
        await until(lambda: bool(notices.extend(viewer.client.take_resets()) or notices), 10, "the reset")
        await sensors.stop()
        frames = await viewer.close()
        for x in (edge, eserver, pub):
            await x.close()
        sensors.close()
        await server.close()
        return frames, notices, edge, pub

    frames, notices, edge, pub = asyncio.run(asyncio.wait_for(main(), 60))
    assert frames and not [f for f in frames if f.root is not None and np.allclose(f.root, 9.0)]
    assert edge.complain.counts.get("frames not signed with the origin's key refused") == 100
    assert pub.refused.counts.get("unsigned or badly signed requests refused") == 1
    assert notices[0].by == "viewer"


def test_an_edge_places_a_reset_told_after_its_frames_at_the_first_of_them():
    """Beside another suite an edge's client saw a calibrated frame numbered before the relayed reset: the
    origin's calibrated frames came over NATS before the event telling of the reset (two subjects, no
    order between them), and the edge took the reset at its next frame. It is now placed at the first
    frame from the origin's reset on."""
    from collections import deque

    from hanim_tools.adapters.nats_edge import frames_since

    assert frames_since(deque([10, 11, 12, 13]), 12) == 2  # 12 and 13 came before the word
    assert frames_since(deque([10, 11, 12, 13]), 14) == 0  # the word came first: the next frame
    assert frames_since(deque([900000, 1, 49, 50, 51]), 50) == 2  # an origin that restarted
    assert frames_since(deque([5, 6, None]), 6) == 2 and frames_since(deque([5, None]), 6) == 0
    core = ServerCore(ServerConfig(layout="none", performers=(PerformerSpec("default"),)))
    frames = [encode_frame(s, s, 0, np.tile([1.0, 0, 0, 0], (15, 1)), np.zeros(15, np.uint8),
                           local=np.tile([1.0, 0, 0, 0], (15, 1)), root=np.zeros(3)) for s in range(1, 6)]
    core.frames(0, frames, 0.0, renumber=True)  # the edge's frames 1 to 5
    notice = next(a.event for a in core.relay_reset(0, "full", "origin", 2) if hasattr(a, "event"))
    assert notice.seq == 4  # frames 4 and 5 were the origin's first after its reset
