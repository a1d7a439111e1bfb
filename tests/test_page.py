"""The page at 1280x720, in each of its states (a model, a model with its motion, a recording on its
timeline, a replay streamed live): one header line whose controls all show, a timeline only where
there is time, no X_ITE bubble under the side panels, joint controls that follow the motion, and a
replay shown as a replay with what its recording says of calibration. Each state is screenshotted
into the test's folder."""

from __future__ import annotations

import contextlib
import subprocess

import numpy as np
import pytest

from hanim_tools.marg import sim
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.events import Layout, ResetNotice
from hanim_tools.recording import mcap_io as recording
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

from .browser import launch, playwright
from .helpers import BIN, ROOT, free_ports, start, stop, wait_port, wait_url

VIEWPORT = {"width": 1280, "height": 720}

# Where each of the header's shown parts is, and whether the header holds them on one line.
_HEADER_JS = """() => {
  const h = document.querySelector('header'), hb = h.getBoundingClientRect();
  const parts = [...h.children].filter((e) => e.getClientRects().length && e.className !== 'spacer'
                                         && e.textContent.trim() !== '');
  const boxes = parts.map((e) => ({ id: e.id || e.className, box: e.getBoundingClientRect(),
                                    control: e.matches('button, .group, .toggle, .badge') }));
  const lowestTop = Math.max(...boxes.map((b) => b.box.top)), highestBottom = Math.min(...boxes.map((b) => b.box.bottom));
  // Only the lists (stale sensors, inferred joints, performers) may be cut short: they have tooltips.
  const lists = ['stale', 'inferred', 'performers'];
  const clipped = parts.filter((e) => !lists.includes(e.id) && e.scrollWidth > e.clientWidth + 1).map((e) => e.id || e.className);
  return { oneLine: lowestTop < highestBottom, height: hb.height, clipped,
           cut: boxes.filter((b) => b.control && (b.box.right > hb.right + 0.5 || b.box.width < 4)).map((b) => b.id) };
}"""

_BUBBLE_JS = """() => {
  const c = document.querySelector('x3d-canvas'), root = c.shadowRoot || c;
  return [...root.querySelectorAll('.x_ite-private-notification')].map((e) => e.textContent).join('');
}"""


def _open(pw, url):
    browser = launch(pw)
    page = browser.new_page(viewport=VIEWPORT)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(url)
    page.wait_for_function("window.hanimViewer && window.hanimViewer.ready", timeout=60000)
    return browser, page, errors


def _header_fits(page, what: str) -> None:
    got = page.evaluate(_HEADER_JS)
    assert got["oneLine"] and got["height"] < 45, (what, got)
    assert got["cut"] == [] and got["clipped"] == [], (what, got)


def _viewed(pw, *args, wait_for: str):
    """hanim-view on ``args`` in a 1280x720 page, once ``wait_for`` holds there."""
    http = free_ports(1)
    view = start(["hanim-view", *map(str, args), "--http-port", str(http), "-q"], stdout=subprocess.PIPE, text=True)
    try:
        browser, page, errors = _open(pw, wait_url(view))
        page.wait_for_function(wait_for, timeout=20000)
        return view, browser, page, errors
    except BaseException:
        stop(view)
        raise


@contextlib.contextmanager
def _page_of(pw, *args, wait_for: str, shot):
    """A hanim-view page of ``args``; after the block, its screenshot in ``shot`` and no page errors."""
    view, browser, page, errors = _viewed(pw, *args, wait_for=wait_for)
    try:
        yield page
        page.screenshot(path=str(shot))
        assert errors == []
    finally:
        browser.close()
        stop(view)


def _euler(q: np.ndarray) -> np.ndarray:
    """Degrees about x, then y, then z (q = qz qy qx), by this test's own matrix."""
    w, x, y, z = q
    r00, r10, r20 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return np.degrees([np.arctan2(r21, r22), np.arcsin(np.clip(-r20, -1, 1)), np.arctan2(r10, r00)])


def _replayed_recording(path, truth) -> None:
    """A recording a server on nominal sensor calibration made: the arm raise, calibrated from its first
    frame (the replay loops: a frame before a reset would come round again)."""
    status = np.zeros(15, dtype=np.uint8)
    with open(path, "wb") as fh:
        w = recording.FrameRecorder(fh)
        w.write_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS, 100.0, "vqf", calibrated=False))
        for i in range(len(truth.t)):
            if i == 0:
                w.write_reset(ResetNotice(i, "someone", "full", "default"))
            w.write_frame(D.encode_frame(i, i, 1_000_000 + i * 10_000, None, status, local=truth.q_local[i],
                                         root=(0.0, 0.92, 0.0), calibrated=True), 1_000_000 + i * 10_000)
        w.finish()


@pytest.mark.browser
def test_each_page_state_at_1280x720(tmp_path):
    truth_path = tmp_path / "take.npz"
    motion = tmp_path / "motion.x3d"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--duration", "3", "--no-send",
                           "--out", str(truth_path), "-q"]).returncode == 0
    assert subprocess.run([str(BIN / "hanim-export"), str(truth_path), "-o", str(motion), "-q"]).returncode == 0
    truth = sim.simulate(sim.builtin_motion("arm-raise"), duration=2.0)
    rec = tmp_path / "stage take 3.mcap"
    _replayed_recording(rec, truth)
    shots = tmp_path / "shots"
    shots.mkdir()
    base = free_ports(2)
    replay = stream = None
    with playwright() as pw:
        # A model: no time, so no timeline; the view buttons say which view is on, X_ITE's bubble stays away.
        with _page_of(pw, ROOT / "models" / "AndyLow.wrl", wait_for="true", shot=shots / "model.png") as page:
            _header_fits(page, "model")
            assert not page.is_visible("#timeline") and page.is_visible("#joints")
            page.click("#view-side")
            page.wait_for_function("window.hanimViewer.view === 'side'")
            page.wait_for_timeout(200)  # X_ITE would show its bubble now, for seconds
            assert page.evaluate(_BUBBLE_JS) == ""
            assert page.evaluate("[...document.querySelectorAll('#views button.active')].map((b) => b.id)") \
                == ["view-side"]
        # A model with its motion: the timeline shows, and the joint controls follow the pose it sets.
        with _page_of(pw, motion, wait_for="window.hanimViewer.timeline !== undefined", shot=shots / "motion.png") as page:
            _header_fits(page, "motion")
            assert page.is_visible("#timeline") and page.is_visible("#joints")
            with np.load(truth_path) as npz:
                t_key = npz["t"]
                q_local = npz["q_local"]
            k = list(ANDY15_NAMES).index("l_shoulder")
            for t in (1.5, 2.5):
                page.evaluate(f"window.hanimViewer.timeline.setTime({t})")
                page.wait_for_function("""([t, want]) => {
                    const i = [...document.querySelectorAll('#joints input[data-joint=l_shoulder]')];
                    return i.length === 3 && i.some((x) => Number(x.value) !== 0) && i.every((x, k) => Number(x.value) === want[k]);
                }""", arg=[t, [round(v) for v in _euler(q_local[int(np.argmin(abs(t_key - t)))][k])]], timeout=5000)
        # A recording on its timeline: titled by its own name.
        with _page_of(pw, truth_path, wait_for="window.hanimViewer.timeline !== undefined",
                      shot=shots / "recording.png") as page:
            _header_fits(page, "recording")
            assert page.is_visible("#timeline") and page.text_content("#title") == "take — recording"
        # A replay streamed as live: the page names the recording and says what it says of calibration; no
        # sensor panel (a replay has none) and no reset buttons (its resets are the recording's).
        try:
            replay = start(["hanim-replay", str(rec), "--port", str(base), "--loop", "-q"])
            wait_port(base)
            http = base + 1
            log = open(tmp_path / "stream.log", "w")
            stream = start(["hanim-stream", "--server", f"127.0.0.1:{base}", "--view", "--http-port", str(http)],
                           stdout=subprocess.PIPE, stderr=log, text=True)
            log.close()
            browser, page, errors = _open(pw, wait_url(stream))
            page.wait_for_function("window.hanimViewer.lastFrame && window.hanimViewer.lastFrame.calibrated",
                                   timeout=20000)
            page.wait_for_function("document.querySelector('#connection').textContent.startsWith('replay of')")
            _header_fits(page, "replay")
            assert page.text_content("#connection") == "replay of stage take 3.mcap"
            assert page.text_content("#calibration") == "calibrated when recorded"
            assert page.is_visible("#sensorcal") and page.text_content("#sensorcal") == \
                "recorded on nominal sensor calibration"
            assert not page.is_visible("#sensors") and not page.is_visible("#timeline")
            assert not any(page.is_visible(f"#{b}") for b in ("reset", "reset-yaw", "reset-mounting"))
            page.screenshot(path=str(shots / "replay.png"))
            assert errors == []
            browser.close()
        finally:
            stop(replay, stream)
    # hanim-stream says it streams a replay, and advises no option the replay does not have.
    said = (tmp_path / "stream.log").read_text()
    assert "the server replays the recording stage take 3.mcap (made on nominal sensor calibration)" in said, said
    assert "--calibration" not in said and "Traceback" not in said
    assert sorted(p.name for p in shots.iterdir()) == ["model.png", "motion.png", "recording.png", "replay.png"]
