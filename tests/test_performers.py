"""Several performers on one hanim-serve: each suit its own sensor ports, hub and resets; every frame
names its performer (byte 5); a client follows one or all; the page shows each as its own humanoid."""

from __future__ import annotations

import asyncio
import json
import subprocess

import numpy as np
import pytest

from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.server import MutupServer, ServerConfig
from hanim_tools.stream import stream

from .browser import open_viewer, playwright
from .helpers import BIN, Frames, Process, Sensors, free_ports, reset_over, until


def test_two_suits_each_with_its_frames_its_followers_and_its_resets():
    async def main():
        base = free_ports(41)
        server = MutupServer(ServerConfig(port=base + 40, performers=(("alice", base, None), ("bob", base + 20, None)),
                                          status_interval=60, reset_delay=0))
        await server.start()
        alice, bob = Sensors(base, motion="arm-raise"), Sensors(base + 20, sensors=range(4), motion="walk")
        alice.start()
        bob.start()
        everyone = MutupClient("127.0.0.1", base + 40, name="all")
        only_bob = MutupClient("127.0.0.1", base + 40, name="bob-fan", performers=["bob"])
        got = [Frames(everyone), Frames(only_bob)]
        await got[1].until(50)
        await only_bob.request_reset("full")  # bob's client resets: only bob's frames are calibrated anew
        await until(lambda: bool(only_bob._resets), what="the reset notice")
        await got[0].until(lambda fs: sum(1 for f in fs if f.performer == 0) > 150
                           and sum(1 for f in fs if f.performer == 1) > 150)
        await got[1].until(151)
        for s in (alice, bob):
            await s.stop()
            s.close()
        layout = everyone.layout
        resets_all, resets_bob = everyone.take_resets(), only_bob.take_resets()
        stats = (everyone.receiver.gaps, everyone.receiver.old, only_bob.receiver.gaps)
        got_all, got_bob = await got[0].close(), await got[1].close()
        await server.close()
        return layout, got_all, got_bob, resets_all, resets_bob, stats, alice, bob

    layout, got_all, got_bob, resets_all, resets_bob, stats, alice, bob = asyncio.run(asyncio.wait_for(main(), 40))
    assert layout.roster.to_json() == [{"id": 0, "name": "alice"}, {"id": 1, "name": "bob"}]
    by = {0: [f for f in got_all if f.performer == 0], 1: [f for f in got_all if f.performer == 1]}
    assert len(by[0]) > 150 and len(by[1]) > 150  # both suits, about 100 frames a second each
    assert {f.performer for f in got_bob} == {1} and len(got_bob) > 150  # the follower of bob gets bob only
    # Each performer numbers its own frames: the gaps counted are the frames of each that did not come
    # (none on a quiet machine; a loaded one loses some), not one per change of performer.
    def missing(frames) -> int:
        seqs = sorted({f.seq for f in frames})
        return seqs[-1] - seqs[0] + 1 - len(seqs)

    assert stats == (missing(by[0]) + missing(by[1]), 0, missing(got_bob))
    # Each performer's frames come from its own suit: bob wears 4 sensors, alice all 15.
    from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN

    seen = {p: ~(by[p][-1].status & STATUS_NOT_SEEN).astype(bool) for p in (0, 1)}
    assert seen[0].sum() == 15 and list(np.flatnonzero(seen[1])) == [0, 1, 2, 3]
    # The reset asked by bob's client is bob's: relayed to both clients (both follow bob), named bob.
    assert [(r.kind, r.performer, r.by) for r in resets_bob] == [("full", "bob", "bob-fan")]
    assert [(r.kind, r.performer) for r in resets_all] == [("full", "bob")]
    assert resets_bob[0].seq in {f.seq for f in by[1]}


def test_stream_keeps_a_pose_solver_per_performer():
    async def main():
        base = free_ports(41)
        server = MutupServer(ServerConfig(port=base + 40, performers=(("alice", base, None), ("bob", base + 20, None)),
                                          status_interval=60, reset_delay=0))
        await server.start()
        feeds = [Sensors(base).start(), Sensors(base + 20).start()]
        out = []
        client = MutupClient("127.0.0.1", base + 40, name="solver")
        asked = None
        async for f in stream(client):
            out.append((f.performer, f.calibrated))
            if asked is None and len(out) > 100:
                asked = len(out)
                await client.request_reset("full", "alice")
            if f.calibrated and len(out) > asked + 50:
                break
        for s in feeds:
            await s.stop()
            s.close()
        await server.close()
        return out

    out = asyncio.run(asyncio.wait_for(main(), 30))
    assert {p for p, _ in out} == {0, 1}
    last = {p: c for p, c in out}
    assert last == {0: True, 1: False}  # alice's reset calibrated alice's solver only


def test_bad_performers_on_the_command_line_are_one_clear_error():
    done = subprocess.run([str(BIN / "hanim-serve"), "--performer", "a b", "--port", str(free_ports(1))],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "--performer 'a b': a name of letters" in done.stderr
    assert "Traceback" not in done.stderr
    done = subprocess.run([str(BIN / "hanim-serve"), "--performer", "a", "--performer", "a", "--port", str(free_ports(1))],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "performers need distinct names" in done.stderr and "Traceback" not in done.stderr
    done = subprocess.run([str(BIN / "hanim-stream"), "--server", "127.0.0.1", "--port", "1", "--no-reconnect",
                           "--performer", "zed", "--count", "1"], capture_output=True, text=True, timeout=30)
    assert done.returncode != 0 and "Traceback" not in done.stderr


@pytest.mark.browser
def test_hanim_stream_follows_one_performer_and_the_page_shows_each_side_by_side(tmp_path):
    from .helpers import start, stop, wait_url

    base = free_ports(43)
    port, http = base + 40, base + 41
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    serve = Process("hanim-serve", "--port", port, "--calibration", cal, "--performer", f"alice:{base}",
                    "--performer", f"bob:{base + 20}", "--reset-delay", "0")
    sims = view = None
    events = tmp_path / "bob.jsonl"
    try:
        serve.wait_line("listening on")
        sims = [start(["hanim-sim", "--motion", m, "--loop", "--port", str(p), "-q"])
                for m, p in (("arm-raise", base), ("walk", base + 20))]
        serve.wait_line(r"\(bob\): sensor 14 \(r_wrist\) is live")
        follow = subprocess.run([str(BIN / "hanim-stream"), "--server", "127.0.0.1", "--port", str(port),
                                 "--performer", "bob", "--events", "--format", "jsonl", "-o", str(events),
                                 "--count", "100", "--no-reconnect", "-q"], capture_output=True, text=True,
                                timeout=60)
        assert follow.returncode == 0, follow.stderr
        view = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--view", "--http-port",
                      str(http), "-q"], stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 960, "height": 720})
            # Each phase waits on its own, so that a starved machine's failure says which one it was.
            # Both copies of the humanoid loaded: X_ITE loads the second as the first did (seconds on a busy
            # machine, and the suite runs three browsers on two cores).
            page.wait_for_function("window.hanimViewer.performers.names.length === 2", timeout=30000)
            names = page.evaluate("window.hanimViewer.performers.names")
            legend = page.text_content("#performers")
            _page_waits(page, "bob's copy loaded", "!!window.hanimViewer.performers.others[1]", 60000)
            # bob's copy of the humanoid moves: its hip joint turns while walking (the angle's range as the
            # page shows it, watched frame by frame, once alice's copy has had 20 frames, until it spans
            # 0.05 rad, or 30 s).
            _page_waits(page, "bob's hip turning", """() => {
                if (window.hanimViewer.applied <= 20) return false;
                const copy = window.hanimViewer.performers.others[1];
                const a = copy[window.hanimViewer.config.joints.indexOf('l_hip')].rotation.angle;
                const seen = (window.bobHip = window.bobHip || { lo: a, hi: a });
                seen.lo = Math.min(seen.lo, a);
                seen.hi = Math.max(seen.hi, a);
                return seen.hi - seen.lo > 0.05; }""", 30000)
            hips = page.evaluate("[window.bobHip.lo, window.bobHip.hi]")
            alice_seen = page.evaluate("window.hanimViewer.applied")
            browser.close()
    finally:
        stop(view, *(sims or []))
        serve.stop()
    lines = [json.loads(x) for x in events.read_text().splitlines()]
    assert len(lines) == 100 and {x["performer"] for x in lines} == {"bob"}
    assert names == ["alice", "bob"] and legend == "performers, left to right: alice, bob"
    assert np.ptp(hips) > 0.05 and alice_seen > 20
    assert [c for c in console if c[0] in ("error", "pageerror")] == []


def _page_waits(page, what: str, predicate: str, timeout_ms: int) -> None:
    """Wait for ``predicate`` on the page; past ``timeout_ms``, fail saying what the page had seen (its frames,
    of each performer, the copies loaded, bob's hip), not only that the time ran out."""
    from playwright.sync_api import TimeoutError as PageTimeout

    try:
        page.wait_for_function(predicate, timeout=timeout_ms)
    except PageTimeout:
        seen = page.evaluate("""() => { const v = window.hanimViewer;
            return { frames: v.frames, applied: v.applied, last_performer: v.lastFrame && v.lastFrame.performer,
                     last_stale: v.lastFrame && v.lastFrame.stale, copies: Object.keys(v.performers.others),
                     bob_hip: window.bobHip || null, connected: v.connected }; }""")
        raise AssertionError(f"{what}: not within {timeout_ms / 1000:g} s; the page had {seen}") from None


def test_a_recording_of_two_performers_exports_each(tmp_path):
    from hanim_tools.recording import mcap_io as recording

    from .helpers import start, stop

    base = free_ports(41)
    port = base + 40
    serve = Process("hanim-serve", "--port", port, "--performer", f"alice:{base}", "--performer", f"bob:{base + 20}",
                    "--reset-delay", 0.2)
    sims = []
    try:
        serve.wait_line("listening on")
        sims = [start(["hanim-sim", "--motion", m, "--loop", "--port", str(p), "-q"])
                for m, p in (("arm-raise", base), ("walk", base + 20))]
        serve.wait_line(r"\(alice\): sensor 14 \(r_wrist\) is live")
        serve.wait_line(r"\(bob\): sensor 14 \(r_wrist\) is live")
        for name in ("alice", "bob"):  # each calibrated before the recorder joins: it records the calibrated pose
            assert reset_over(port, performer=name).performer == name
        out = tmp_path / "two.mcap"
        done = subprocess.run([str(BIN / "hanim-record"), "--server", f"127.0.0.1:{port}", "-o", str(out),
                               "--duration", "2", "-q"], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
    finally:
        stop(*sims)
        serve.stop()
    rec = recording.read(out)
    assert rec.layout.roster.names == ["alice", "bob"] and all(f.calibrated for f in rec.frames)
    counts = {pid: sum(1 for f in rec.frames if f.performer == pid) for pid in (0, 1)}
    # 2 s of each at 100 Hz; on a loaded machine the sims send late and datagrams are lost (130 of bob's
    # seen with the suite beside it): what is checked is that each performer's frames are there, in order
    assert min(counts.values()) > 60
    for pid in (0, 1):
        seqs = [f.seq for f in rec.frames if f.performer == pid]
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
    for name, pid in (("alice", 0), ("bob", 1)):
        bvh = tmp_path / f"{name}.bvh"
        done = subprocess.run([str(BIN / "hanim-export"), str(out), "--performer", name, "-o", str(bvh), "-q"],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        frames = int(next(x for x in bvh.read_text().splitlines() if x.startswith("Frames:")).split()[1])
        assert counts[pid] - 5 <= frames <= counts[pid]
    done = subprocess.run([str(BIN / "hanim-export"), str(out), "--performer", "zed", "-o", str(tmp_path / "z.bvh")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "no performer 'zed'" in done.stderr and "alice, bob" in done.stderr
