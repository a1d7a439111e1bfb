"""The page straight from NATS: hanim-view --nats, the page subscribing on NATS's own WebSocket listener
with read-only credentials, showing the same pose a MUTUP client gets from the same frames."""

from __future__ import annotations

import asyncio
import json
import subprocess

import numpy as np
import pytest

from .browser import open_viewer, playwright, require_browser
from .helpers import free_ports, start, wait_port, wait_url
from .nats_cluster import nats_server

VIEWER_PERMISSIONS = {"publish": {"allow": ["hanim.*.layout"]}, "subscribe": {"allow": ["hanim.*.frames",
                                                                                        "hanim.*.events", "_INBOX.>"]}}


def _nats_conf(path, port: int, ws: int) -> None:
    """A NATS server with a WebSocket listener: the origin may do anything, a viewer only read frames and
    events and ask for the layout."""
    users = [{"user": "origin", "password": "origin-pw"},
             {"user": "viewer", "password": "viewer-pw", "permissions": VIEWER_PERMISSIONS}]
    path.write_text(f"listen: 127.0.0.1:{port}\n"
                    f"websocket {{ listen: \"127.0.0.1:{ws}\", no_tls: true }}\n"
                    f"authorization {{ users: {json.dumps(users)} }}\n")


def _rotations(lines: list[str]) -> dict[int, dict[str, list]]:
    """hanim-stream's JSON lines (each the joints that changed) as every joint's rotation at each frame."""
    now: dict[str, list] = {}
    out = {}
    for line in lines:
        ev = json.loads(line)
        now.update(ev["set_rotation"])
        out[ev["seq"]] = dict(now)
    return out


async def _publish_as_viewer(port: int) -> str:
    import nats

    errors: list[str] = []

    async def on_error(exc) -> None:
        errors.append(str(exc))

    nc = await nats.connect(f"nats://127.0.0.1:{port}", user="viewer", password="viewer-pw", error_cb=on_error,
                            allow_reconnect=False)
    try:
        await nc.publish("hanim.default.frames", b"MUTD forged")
        await nc.flush()
        for _ in range(50):
            if errors:
                break
            await asyncio.sleep(0.05)
    finally:
        await nc.close()
    return " ".join(errors)


@pytest.mark.browser
def test_a_page_reads_nats_itself_and_shows_what_a_mutup_client_gets(tmp_path):
    require_browser()
    base = free_ports(20)
    sensors, port, nport, wsport, http = base, base + 15, base + 16, base + 17, base + 18
    conf = tmp_path / "nats.conf"
    _nats_conf(conf, nport, wsport)
    natsd = subprocess.Popen([nats_server(), "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [natsd]
    try:
        wait_port(nport)
        wait_port(wsport)
        # the page's credentials read and cannot write: a viewer publishing frames is refused by NATS
        assert "permissions violation" in asyncio.run(_publish_as_viewer(nport)).lower()
        procs.append(start(["hanim-serve", "--port", str(port), "--sensor-port", str(sensors), "-q", "--publish",
                            f"nats://127.0.0.1:{nport}", "--nats-user", "origin", "--nats-password", "origin-pw"]))
        wait_port(port)
        procs.append(start(["hanim-sim", "--motion", "arm-raise", "--loop", "--port", str(sensors), "-q"]))
        view = start(["hanim-view", "--nats", f"ws://127.0.0.1:{wsport}", "--nats-user", "viewer", "--nats-password",
                      "viewer-pw", "--http-port", str(http), "-q"], stdout=subprocess.PIPE, text=True)
        procs.append(view)
        url = wait_url(view)
        events = tmp_path / "events.jsonl"
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 640, "height": 480})
            page.wait_for_function("window.hanimViewer.applied > 50", timeout=30000)
            stream = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--events", "--format",
                            "jsonl", "--output", str(events), "--duration", "6", "-q"])
            procs.append(stream)
            shown = []  # a frame the page shows, each time it has moved on 30 frames, while the stream runs
            while stream.poll() is None and len(shown) < 20:
                shown.append(page.evaluate("(() => { const f = window.hanimViewer.lastFrame;"
                                           " return {seq: f.seq, rot: f.rot, performer: f.performer}; })()"))
                page.wait_for_function(f"window.hanimViewer.lastFrame.seq >= {shown[-1]['seq'] + 30}", timeout=10000)
            joints = page.evaluate("window.hanimViewer.frameJoints")
            connected = page.evaluate("window.hanimViewer.connected")
            browser.close()
        assert stream.wait(30) == 0
        assert connected and [c for c in console if c[0] in ("error", "pageerror")] == []
        got = _rotations(events.read_text().splitlines())
        same = [s for s in shown if s["seq"] in got]
        assert len(same) >= 5, (len(shown), len(got))
        for s in same:
            theirs = got[s["seq"]]
            for k, name in enumerate(joints):
                np.testing.assert_allclose(s["rot"][k], theirs[f"hanim_{name}"], atol=2e-6)
        # the arm moves: the page shows the motion, not one pose
        elbows = {round(s["rot"][joints.index("l_shoulder")][3], 3) for s in same}
        assert len(elbows) > 2
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()
