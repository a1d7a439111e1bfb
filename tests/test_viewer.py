"""The live avatar in a real browser: hanim-sim -> hanim-serve -> hanim-stream --view -> X_ITE in Chromium."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import time

import numpy as np
import pytest

from hanim_tools.processes import stop_processes
from hanim_tools.skeleton import ANDY15_NAMES

from .browser import launch, open_viewer, playwright
from .helpers import BIN, ROOT, free_ports, start, stop, wait_port, wait_url


def png_array(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)


@pytest.mark.browser
def test_live_avatar_follows_the_simulated_arm_raise(tmp_path):
    base = free_ports(17)
    port, http = base + 15, base + 16
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    serve = start(["hanim-serve", "--port", str(port), "--sensor-port", str(base), "--calibration", str(cal), "-q"])
    simp = view = None
    try:
        wait_port(port)
        simp = start(["hanim-sim", "--motion", "arm-raise", "--loop", "--port", str(base), "-q"])
        view = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--view", "--http-port", str(http),
                      "-q"], stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 960, "height": 720})
            page.wait_for_function("window.hanimViewer.applied > 50", timeout=30000)

            def counter() -> int:
                return page.evaluate("window.hanimViewer.lastFrame.counter") % 800

            # Pose calibration with the arm down (from 7 s to 1 s of each 8 s cycle): the button, pressed
            # with the arm still up, 3 s (the server's countdown) before it is down. The page picks the moment
            # from the frames it has shown; on a loaded machine it can show them seconds late, and the reset
            # then lands with the arm up: once, the test asks again at the next cycle.
            for attempt in range(3):
                # The page shows each frame some time after the server solved it (on a loaded machine, up to
                # seconds): the click is timed by the server's clock, the page's counter plus that lag.
                lag = int(round(page.evaluate("(() => { const l = window.hanimViewer.latencies.slice(-50);"
                                              " return l.length ? l.sort((a, b) => a - b)[l.length >> 1] : 0; })()")
                                / 10.0))
                lag = min(max(lag, 0), 300)
                deadline = time.time() + 20
                while not (415 <= (counter() + lag) % 800 <= 440) and time.time() < deadline:
                    time.sleep(0.01)
                before = page.text_content("#resetinfo")
                page.click("#reset")
                clicked = time.monotonic()
                page.wait_for_function("(b) => { const t = document.querySelector('#resetinfo').textContent;"
                                       " return t !== b && t.includes(' in '); }", arg=before, timeout=10000)
                countdown = page.text_content("#resetinfo")
                if attempt == 0:
                    assert not page.evaluate("window.hanimViewer.lastFrame.calibrated")
                # The result: "full reset by NAME at HH:MM:SS (frame N)" (the pose's words have an " at " too).
                page.wait_for_function("(c) => { const t = document.querySelector('#resetinfo').textContent;"
                                       " return window.hanimViewer.lastFrame.calibrated && t !== c"
                                       r" && / at \d\d:\d\d:\d\d \(frame \d+\)$/.test(t); }", arg=countdown,
                                       timeout=20000)
                waited = time.monotonic() - clicked
                taken_at = counter()
                done = page.text_content("#resetinfo")
                if not (taken_at >= 700 or taken_at < 100):
                    continue
                # Taken with the arm down, it reads about 0 degrees in the middle of the next down part
                # (7.5 s to 7.9 s); taken as it came down (the page's frames late), it does not: again.
                deadline = time.time() + 12
                while not (750 <= counter() <= 790) and time.time() < deadline:
                    time.sleep(0.01)
                if np.degrees(page.evaluate("window.hanimViewer.rotationOf('l_shoulder')")[3]) < 10.0:
                    break
            # Every sensor live on the panel (on a starved machine one may be stale for a moment first).
            page.wait_for_function("(window.hanimViewer.sensors || []).length === 15 &&"
                                   " window.hanimViewer.sensors.every((r) => r.state === 'live')", timeout=10000)
            panel = page.evaluate("window.hanimViewer.sensors")
            panel_rows = page.locator("#sensor-rows .sensor.live").count()
            down = png_array(page.screenshot())
            angles, up = [], None
            t0 = time.time()
            # Watch the arm, until it has been seen down and up and the picture taken (one 8 s cycle and a bit;
            # on a loaded machine the page samples more coarsely, so up to two cycles).
            while time.time() - t0 < 18.0 and not (up is not None and max(angles) >= 84.0 and min(angles) < 10.0):
                r = page.evaluate("window.hanimViewer.rotationOf('l_shoulder')")
                angles.append(np.degrees(r[3]))
                if up is None and 380 <= counter() <= 440:
                    up = png_array(page.screenshot())
                    if os.environ.get("HANIM_SCREENSHOT"):
                        page.screenshot(path=os.environ["HANIM_SCREENSHOT"])
                time.sleep(0.05)
            state = page.evaluate("({frames: window.hanimViewer.frames, applied: window.hanimViewer.applied,"
                                  " errors: window.hanimViewer.errors, lat: window.hanimViewer.latencies.slice(-300)})")
            status = page.text_content("#connection")
            browser.close()
    finally:
        stop(view, simp, serve)
    # The reset counted down on the page and was taken after the countdown, with the arm down.
    assert countdown.startswith("full reset by hanim-stream in ") and "default pose" in countdown, countdown
    # ... at least the 3 s countdown after the click, and (seen by the page, later under load) in the
    # arm-down part of the cycle: from 7 s to 1 s.
    # (The test's clock starts when the click returns, which on a loaded machine is late: 2.8 s seen.)
    assert waited >= 2.5 and (taken_at >= 700 or taken_at < 100), (waited, taken_at)
    assert done.startswith("full reset by hanim-stream at "), done
    # The arm goes up by 90 degrees about -x and back (tolerance 6 degrees).
    assert 84.0 <= max(angles) <= 96.0, max(angles)
    assert min(angles) < 10.0
    assert state["applied"] > 500 and status == "connected"
    # The picture changes as the avatar moves.
    assert up is not None and down.shape == up.shape
    changed = np.mean(np.abs(up - down).sum(axis=2) > 30)
    assert changed > 0.005, changed  # the arm raised forward shows from the default (three-quarter) view
    # The sensor panel: the 15 MARG sensors, each on its joint, live.
    assert [r["joint"] for r in panel] == list(ANDY15_NAMES) and {r["state"] for r in panel} == {"live"}
    assert panel_rows == 15
    # No errors in the page.
    assert state["errors"] == []
    assert [c for c in console if c[0] in ("error", "pageerror")] == []
    # Frames are shown as they come, not queued (a queue shows as seconds); the figure itself is
    # bench_viewer's (docs/benchmarks.md): under 10 ms alone, 140 ms seen beside a second browser test.
    assert np.percentile(state["lat"], 50) < 500.0


@pytest.mark.browser
def test_hanim_view_turns_a_joint_with_its_control(tmp_path, nancy_path):
    http = free_ports(1)
    view = start(["hanim-view", str(nancy_path), "--http-port", str(http)], stdout=subprocess.PIPE, text=True)
    try:
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url)
            names = page.evaluate("window.hanimViewer.config.joints")
            assert "sacroiliac" in names and len(names) == 17  # Nancy's own skeleton
            before = page.evaluate("window.hanimViewer.rotationOf('l_elbow')")
            page.evaluate("""() => {
                const el = document.querySelector('input[data-joint="l_elbow"][data-axis="x"]');
                el.value = 90; el.dispatchEvent(new Event('input'));
            }""")
            after = page.evaluate("window.hanimViewer.rotationOf('l_elbow')")
            assert page.is_hidden("#reset")  # a model alone: nothing to reset
            browser.close()
    finally:
        stop(view)
    assert before[3] == 0.0
    np.testing.assert_allclose(after, [1, 0, 0, np.pi / 2], atol=1e-5)
    assert [c for c in console if c[0] == "pageerror"] == []


@pytest.mark.browser
def test_a_humanoid_without_the_script_and_a_page_that_reconnects(tmp_path):
    """--x3d with no MotionUpdater: the page sets each joint's rotation itself. Then the
    viewer process is restarted and the page reconnects on its own."""
    base = free_ports(17)
    port, http = base + 15, base + 16
    plain = tmp_path / "Andy-noscript.x3d"
    assert subprocess.run([str(BIN / "hanim-rebase"), str(ROOT / "models" / "AndyLow.wrl"), "--no-script",
                           "-o", str(plain)]).returncode == 0
    serve = start(["hanim-serve", "--port", str(port), "--sensor-port", str(base), "-q"])
    simp = view = None
    view_cmd = ["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--view", "--x3d", str(plain),
                "--http-port", str(http), "-q"]
    try:
        wait_port(port)
        simp = start(["hanim-sim", "--motion", "arm-raise", "--loop", "--mount", "none", "--port", str(base), "-q"])
        view = start(view_cmd, stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url)
            assert page.evaluate("window.hanimViewer.config.script") is False
            page.wait_for_function("window.hanimViewer.applied > 20", timeout=30000)
            # The joints carry exactly the rotations of the last frame (set directly, no Script).
            joint, sent = page.evaluate("[window.hanimViewer.rotationOf('l_shoulder'),"
                                        " window.hanimViewer.lastFrame.rot[9]]")
            stop(view)
            page.wait_for_function("!window.hanimViewer.connected", timeout=10000)
            view = start(view_cmd, stdout=subprocess.PIPE, text=True)
            wait_url(view)
            page.wait_for_function("window.hanimViewer.connected", timeout=20000)
            applied = page.evaluate("window.hanimViewer.applied")
            page.wait_for_function(f"window.hanimViewer.applied > {applied + 50}", timeout=20000)
            # The page tells the truth: sensors silent, then the server gone.
            stop(simp)
            simp = None
            page.wait_for_function("window.hanimViewer.status === 'no data: all sensors are stale'", timeout=10000)
            stale = page.text_content("#stale")
            serve.kill()
            serve.wait()
            page.wait_for_function("window.hanimViewer.status.startsWith('no data: no connection')", timeout=10000)
            down = page.text_content("#connection")
            browser.close()
    finally:
        stop(view, simp, serve)
    assert stale.startswith("stale: HumanoidRoot, l_hip, l_knee")  # named by joint, not by number
    assert down == f"no data: no connection to the hanim-serve at 127.0.0.1:{port}"
    np.testing.assert_allclose(joint, sent, atol=1e-5)
    assert sent[3] > 0.0  # a real rotation, not the identity
    assert [c for c in console if c[0] == "pageerror"] == []


@pytest.mark.browser
def test_x_ite_loads_every_converted_corpus_humanoid(tmp_path):
    """Each corpus humanoid, converted, opens in X_ITE without an error (missing Inline files of the
    corpus aside: they are not shipped with it), with its humanoid and joints: one page loads each."""
    from hanim_tools import files
    from hanim_tools.humanoid.rebase import rebase

    from .browser import SITE_BASE, open_site, serve_site, x_ite_site
    from .helpers import CORPUS, FILES

    if not CORPUS.exists():
        pytest.skip(f"{CORPUS} is absent (it comes with ../shared)")
    site = x_ite_site(tmp_path / "site")
    for name in FILES:
        files.write_humanoid(rebase(files.read_humanoid(CORPUS / name)), str(site / f"{name}.x3d"))
    problems = {}
    with playwright() as pw:
        browser = launch(pw)
        page = browser.new_page()
        serve_site(page, site)
        console: list = []
        page.on("console", lambda m: console.append((m.type, m.text)))
        page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
        open_site(page)
        for name in FILES:
            del console[:]
            joints = page.evaluate("""async (url) => {
                const browser = X3D.getBrowser(document.querySelector("x3d-canvas"));
                await browser.loadURL(new X3D.MFString(url));
                let n = 0;
                const seen = new Set();
                const walk = (node) => {
                    if (!node || seen.has(node)) return;
                    seen.add(node);
                    if (node.getNodeTypeName() === "HAnimHumanoid") n += node.joints.length;
                    for (const fd of node.getFieldDefinitions()) {
                        const v = node[fd.name];
                        if (fd.dataType === X3D.X3DConstants.SFNode) walk(v);
                        else if (fd.dataType === X3D.X3DConstants.MFNode && v) for (const c of v) walk(c);
                    }
                };
                for (const r of browser.currentScene.rootNodes) walk(r);
                return n;
            }""", f"{SITE_BASE}/{name}.x3d")
            bad = [c for c in console if c[0] in ("pageerror", "error") and not re.search(
                r"Inline|\.wrl|404|Not Found|Failed to load resource|Couldn't load URL|File not found", c[1])]
            if bad or not joints:
                problems[name] = bad[:3] or "no joints"
        browser.close()
    assert problems == {}


def _rotation_at(page, t: float, joint: str, want, timeout: float = 10.0):
    """Set the page's timeline to ``t`` and read the joint's rotation (x, y, z, angle) once it shows the
    server's frame of that time (``want``, w x y z), which reaches the page a moment after the timeline
    moves; the last reading after ``timeout`` seconds otherwise (the caller's assert then says so)."""
    from hanim_tools import quat
    from hanim_tools.motion.clip import angle_between

    page.evaluate(f"window.hanimViewer.timeline.setTime({t})")
    page.wait_for_function(f"Math.abs(window.hanimViewer.timeline.t - {t}) < 1e-6", timeout=5000)
    deadline = time.monotonic() + timeout
    while True:
        r = page.evaluate(f"""async () => {{
            await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
            return window.hanimViewer.rotationOf('{joint}');
        }}""")
        q = quat.from_axis_angle(np.array(r[:3], dtype=float), float(r[3]))
        if angle_between(q, want) < 2e-4 or time.monotonic() > deadline:
            return r


@pytest.mark.browser
def test_hanim_view_plays_a_recording_on_its_timeline(tmp_path):
    """hanim-view on hanim-sim ground truth: the page shows a timeline; setting a time puts the joints
    where the motion has them at that time; play moves the time on; the speed and slider exist."""
    from hanim_tools import quat
    from hanim_tools.motion.clip import Clip, angle_between

    truth = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--duration", "3", "--no-send",
                           "--out", str(truth), "-q"]).returncode == 0
    with np.load(truth) as npz:
        clip = Clip.from_truth({k: npz[k] for k in npz.files})
    http = free_ports(1)
    view = start(["hanim-view", str(truth), "--http-port", str(http)], stdout=subprocess.PIPE, text=True)
    try:
        with playwright() as pw:
            browser, page, console = open_viewer(pw, wait_url(view))
            page.wait_for_function("window.hanimViewer.timeline !== undefined", timeout=20000)
            tl = page.evaluate("({d: window.hanimViewer.timeline.duration, n: window.hanimViewer.timeline.frames})")
            got = {}
            k = clip.names.index("l_shoulder")
            for t in (0.5, 1.2, 2.0):
                # Set the time: the server sends the frame of that time, the page shows it; read the joint.
                got[t] = _rotation_at(page, t, "l_shoulder", clip.rotations[int(round(t * clip.rate)), k])
            title = page.text_content("#title")
            visible = page.is_visible("#timeline") and page.is_visible("#scrub") and page.is_visible("#speed")
            # A quarter speed: 2.0 s to the end (3 s) is 4 s of play, time enough to pause on a busy machine.
            page.select_option("#speed", "0.25")
            page.click("#play")
            page.wait_for_function("window.hanimViewer.timeline.t > 2.1", timeout=15000)  # playing moves on
            page.click("#play")
            page.wait_for_function("!window.hanimViewer.timeline.playing", timeout=5000)
            moved = page.evaluate("window.hanimViewer.timeline.t")
            browser.close()
    finally:
        stop(view)
    assert visible and tl["n"] == clip.frames and abs(tl["d"] - clip.duration) < 1e-6
    assert title == "truth — recording"  # the recording's own name, not a temporary file's
    k = clip.names.index("l_shoulder")
    for t, r in got.items():
        q = quat.from_axis_angle(np.array(r[:3], dtype=float), float(r[3]))
        assert angle_between(q, clip.rotations[int(round(t * clip.rate)), k]) < 2e-4, t
    assert 2.1 < moved <= clip.duration  # played on from 2.0 s, then paused by the same button
    assert [c for c in console if c[0] in ("error", "pageerror")] == []


@pytest.mark.browser
def test_the_page_says_when_the_server_runs_on_nominal_calibration(tmp_path):
    """hanim-serve without a calibration file: hanim-stream warns and the page shows the red badge;
    with one, the badge stays hidden."""
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    seen = {}
    for name, extra in (("nominal", []), ("file", ["--calibration", str(cal)])):
        base = free_ports(17)
        port, http = base + 15, base + 16
        serve = start(["hanim-serve", "--port", str(port), "--sensor-port", str(base), "-q", *extra])
        simp = view = None
        try:
            wait_port(port)
            simp = start(["hanim-sim", "--motion", "still", "--loop", "--port", str(base), "-q"])
            view = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--view", "--http-port",
                          str(http)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            url = wait_url(view)
            with playwright() as pw:
                browser, page, console = open_viewer(pw, url)
                page.wait_for_function("!!window.hanimViewer.sensorCalibration", timeout=20000)
                seen[name] = (page.is_visible("#sensorcal"), page.evaluate("window.hanimViewer.sensorCalibration"))
                browser.close()
        finally:
            stop(simp, serve)
            if view is not None:
                stop_processes([view])
                err = view.stderr.read()
                view.stdout.close()
                view.stderr.close()
                seen[name + "_warned"] = "nominal sensor calibration" in err
    assert seen["nominal"] == (True, "nominal") and seen["nominal_warned"]
    assert seen["file"] == (False, "file") and not seen["file_warned"]


def _yellow(img: np.ndarray) -> int:
    """Pixels of the skeleton overlay's yellow (emissive 1, 0.8, 0.1) in the middle of the picture (X_ITE's
    viewpoint notice, top right, has a yellow icon)."""
    h, w = img.shape[:2]
    img = img[h // 8:h - h // 8, w // 5:w - w // 5]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.sum((r > 180) & (g > 130) & (b < 90) & (r - b > 120)))


@pytest.mark.browser
def test_the_stage_camera_presets_grid_skeleton_and_joint_names_on_hover(tmp_path):
    http = free_ports(1)
    view = start(["hanim-view", "--http-port", str(http)], stdout=subprocess.PIPE, text=True)
    try:
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 960, "height": 720})
            active = "X3D.getBrowser(document.querySelector('x3d-canvas')).activeViewpoint.description"

            def still():
                """The canvas once two shots in a row are alike: the viewpoint transition is over."""
                last = None
                for _ in range(60):
                    shot = page.locator("x3d-canvas").screenshot()
                    if shot == last:
                        return png_array(shot)
                    last = shot
                    page.wait_for_timeout(100)
                raise AssertionError("the picture did not settle within 6 s")

            def settled(name: str):
                page.wait_for_function(f"{active} === '{name}'", timeout=5000)
                page.mouse.move(5, 5)  # off the camera's buttons (over the stage): no hover colour in the shot
                return still()

            shots = {"default": settled("default")}
            for name in ("front", "side", "top"):
                page.click(f"#view-{name}")
                shots[name] = settled(name)
            page.click("#view-reset")
            shots["reset"] = settled("default")
            page.click("#show-grid")
            shots["no grid"] = still()
            page.click("#show-grid")
            page.click("#show-skeleton")
            page.wait_for_function("window.hanimViewer.skeletonShown()", timeout=5000)
            shots["skeleton"] = still()
            shown = page.evaluate("window.hanimViewer.skeletonShown()")
            bones = page.evaluate("window.hanimViewer.bones")
            # The pointer over the middle of the canvas (the trunk in the default view) names its joint.
            box = page.locator("x3d-canvas").bounding_box()
            hovered = None
            for dx, dy in ((0, 0), (0, -30), (0, 30), (5, 10)):
                page.mouse.move(box["x"] + box["width"] / 2 + dx, box["y"] + box["height"] / 2 + dy)
                try:
                    page.wait_for_function("window.hanimViewer.hover", timeout=1500)
                except Exception:  # noqa: BLE001 - not over a joint here: the next point
                    continue
                hovered = page.evaluate("window.hanimViewer.hover")
                break
            label = page.text_content("#hover")
            page.mouse.move(box["x"] + 5, box["y"] + 5)  # off the body: the name goes
            page.wait_for_selector("#hover", state="hidden", timeout=3000)
            gone = page.is_hidden("#hover")
            joints = page.evaluate("window.hanimViewer.config.joints")
            browser.close()
    finally:
        stop(view)

    def differ(a, b) -> float:
        return float(np.mean(np.abs(shots[a] - shots[b]).sum(axis=2) > 30))

    for a, b in (("default", "front"), ("front", "side"), ("side", "top"), ("front", "top")):
        assert differ(a, b) > 0.01, (a, b, differ(a, b))
    assert differ("reset", "default") < 0.002  # reset view is the default view again
    assert differ("default", "no grid") > 0.005  # the grid is a visible part of the picture
    assert shown and bones == 10  # a line from every joint with children
    assert _yellow(shots["skeleton"]) > 300 and _yellow(shots["default"]) < 20
    assert hovered in joints and label == hovered and gone
    assert [c for c in console if c[0] in ("error", "pageerror", "warning")] == []


@pytest.mark.browser
def test_the_page_lists_an_unassigned_slimevr_tracker_and_one_click_assigns_it(tmp_path):
    """hanim-serve --input slimevr with an emulated tracker -> hanim-stream --view: the tracker shows on
    the panel as not assigned; choosing a joint and clicking assign makes it drive that joint for every
    client, and the server saves the assignment to its trackers file."""
    import threading

    from .slimevr_emulator import EmulatedTracker, run_trackers

    base = free_ports(3)
    port, tracker_port, http = base, base + 1, base + 2
    trackers = tmp_path / "trackers.json"
    serve = start(["hanim-serve", "--input", "slimevr", "--port", str(port), "--tracker-port", str(tracker_port),
                   "--trackers", str(trackers), "-q"])
    view = None
    stop_flag = threading.Event()
    tracker = EmulatedTracker(bytes.fromhex("AABBCC000001"), 1, ("127.0.0.1", tracker_port))
    q = (float(np.cos(0.4)), float(np.sin(0.4)), 0.0, 0.0)
    feeder = threading.Thread(target=run_trackers, args=([tracker], 60.0, lambda tr, t: {0: q}),
                              kwargs={"stop": stop_flag.is_set}, daemon=True)
    try:
        wait_port(port)
        feeder.start()
        view = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(port), "--view", "--http-port",
                      str(http), "-q"], stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 1100, "height": 720})
            row = "#sensor-rows .sensor[data-id='AA:BB:CC:00:00:01/0']"
            page.wait_for_selector(row + ".unassigned", timeout=10000)
            before = page.text_content(row + " .state")
            stale_before = page.evaluate("window.hanimViewer.lastFrame.stale")
            page.select_option(row + " select", "l_elbow")
            page.click(row + " button")
            page.wait_for_selector(row + ".live", timeout=5000)
            k = ANDY15_NAMES.index("l_elbow")
            page.wait_for_function(f"!window.hanimViewer.lastFrame.stale.includes({k})", timeout=5000)
            after = page.text_content(row + " .state")
            joint = page.eval_on_selector(row + " select", "s => s.value")
            browser.close()
    finally:
        stop_flag.set()
        feeder.join(5)
        tracker.close()
        stop(view, serve)
    assert before == "not assigned · 80%" and k in stale_before  # its battery, as the tracker sent it
    assert after.startswith("live") and joint == "l_elbow"
    assert json.loads(trackers.read_text()) == {"trackers": [{"tracker": "AA:BB:CC:00:00:01/0", "joint": "l_elbow"}]}
    assert [c for c in console if c[0] in ("error", "pageerror")] == []


@pytest.mark.browser
def test_the_avatar_walks_over_the_grid_the_camera_follows_and_inferred_joints_are_named(tmp_path):
    """Six trackers' worth of sensors (lower6) walking: the page's root joint walks with the frames' root,
    the camera rig follows it (and stays when "follow" is off), and the header names the inferred joints."""
    from playwright.sync_api import TimeoutError as PageTimeout

    base = free_ports(17)
    port, http = base + 15, base + 16
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    serve = start(["hanim-serve", "--port", str(port), "--sensor-port", str(base), "--calibration", str(cal),
                   "--reset-delay", "0.2", "-q"])
    simp = view = None
    try:
        wait_port(port)
        # --reset: the stream asks for the reset once the six sensors are live (the page's button would ask
        # when the page has shown the frames, seconds late on a starved machine: the walk had begun)
        view = start(["hanim-stream", "--server", f"127.0.0.1:{port}", "--view", "--http-port", str(http), "--reset",
                      "-q"], stdout=subprocess.PIPE, text=True)
        url = wait_url(view)
        with playwright() as pw:
            browser, page, console = open_viewer(pw, url, {"width": 1280, "height": 720})
            page.wait_for_function("window.hanimViewer.ready", timeout=30000)
            # standing 3 s in the default pose, then the walk: the reset is taken while it stands
            simp = start(["hanim-sim", "--motion", "walk", "--hold", "3", "--port", str(base), "--sensors", "lower6",
                          "-q"])
            page.wait_for_function("window.hanimViewer.lastFrame && window.hanimViewer.lastFrame.calibrated",
                                   timeout=20000)
            start_z = page.evaluate("window.hanimViewer.translationOf('HumanoidRoot')[2]")
            # the page's move, the quantity checked below (the root joint's field can be a frame ahead of it)
            page.wait_for_function("window.hanimViewer.moved && window.hanimViewer.moved[2] > 2.5", timeout=60000)
            moved = page.evaluate("window.hanimViewer.moved")
            root = page.evaluate("window.hanimViewer.lastFrame.root")
            rig = page.evaluate("[window.hanimViewer.rig.translation.x, window.hanimViewer.rig.translation.z]")
            # the header names the joints without a sensor, and not l_hip, which has one. Read once the last frame
            # says so, within 10 s: beside two busy loops the suite once caught a frame in which l_hip's sensor
            # had been a second without data (so inferred for that moment), which is the body's rule, not a fault.
            try:
                page.wait_for_function("""() => { const t = document.getElementById('inferred').textContent;
                    return t.includes('l_ankle') && !t.includes('l_hip'); }""", timeout=10000)
            except PageTimeout:
                pass  # the assertions below say what the header held
            inferred = page.text_content("#inferred")
            page.uncheck("#follow")
            page.wait_for_function("window.hanimViewer.rig.translation.z === 0", timeout=2000)
            errors = page.evaluate("window.hanimViewer.errors")
            browser.close()
    finally:
        stop(view, simp, serve)
    assert abs(start_z) < 0.1
    assert abs(moved[2] - (root[2] - 0.0)) < 0.3 and moved[2] > 2.5  # the page's move is the frame's root's
    assert abs(rig[1] - moved[2]) < 0.5  # the camera rig followed (within a frame or two of walking)
    assert inferred.startswith("inferred (no sensor): ") and "l_ankle" in inferred and "l_shoulder" in inferred
    assert "l_hip" not in inferred
    assert errors == [] and [c for c in console if c[0] in ("error", "pageerror")] == []


def test_the_page_frames_a_humanoid_by_its_own_scale(tmp_path):
    """A humanoid modelled in inches (every number 39.37 times, its scale 0.0254) is framed as the 1.8 m
    figure it is, and its root moves in its own units."""
    from hanim_tools.exchange.x3d_writer import to_x3d
    from hanim_tools.viewer.server import load_model

    from .helpers import andy
    from .test_export_body import _scaled

    h = andy()
    path = tmp_path / "inches.x3d"
    path.write_bytes(to_x3d(_scaled(h, 39.37)))
    plain, inches = load_model(None), load_model(str(path))
    np.testing.assert_allclose(inches.bounds, plain.bounds, atol=2e-3)
    assert 1.6 < inches.bounds[1][1] - inches.bounds[0][1] < 1.9
    assert inches.placement["scale"] == pytest.approx(1 / 39.37)
    assert inches.placement["hip"] == pytest.approx(plain.placement["hip"], abs=1e-4)
    np.testing.assert_allclose(inches.placement["root"], np.array(plain.placement["root"]) * 39.37, atol=1e-3)


def test_a_missing_x_ite_names_the_one_command_to_run_in_the_checkout(tmp_path, monkeypatch):
    """Issue 23, item 1: the error suggested an npm command in the home folder; in a checkout it is
    'make viewer' there (which make demo runs too)."""
    import pytest as _pytest

    from hanim_tools.errors import HanimError
    from hanim_tools.viewer import server as vs

    (tmp_path / "package-lock.json").write_text("{}")
    monkeypatch.delenv("HANIM_XITE_DIR", raising=False)
    monkeypatch.setattr(vs, "_CHECKOUT", tmp_path)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    with _pytest.raises(HanimError, match=f"run 'make viewer' in {tmp_path}"):
        vs.xite_dir()


def test_an_ipv6_page_address_is_printed_in_brackets():
    """Issue 23, item 6: --http-host ::1 printed http://::1:PORT/."""
    from hanim_tools.viewer.server import ViewerServer

    assert ViewerServer(b"", [], False, mode="model", host="::1", port=8081).url == "http://[::1]:8081/"
    assert ViewerServer(b"", [], False, mode="model", host="127.0.0.1", port=8081).url == "http://127.0.0.1:8081/"


def test_a_page_that_never_answers_does_not_hold_hanim_view_on_ctrl_c():
    """A WebSocket peer that never reads (a frozen tab): hanim-view ends on SIGINT within 3 s (it waited
    websockets' default 10 s for the closing handshake)."""
    import base64
    import os
    import signal
    import socket
    import time

    http = free_ports(1)
    view = start(["hanim-view", "--http-port", str(http), "-q"], stdout=subprocess.PIPE, text=True)
    try:
        wait_url(view)
        with socket.create_connection(("127.0.0.1", http)) as s:
            key = base64.b64encode(os.urandom(16)).decode()
            s.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{http}\r\nOrigin: http://127.0.0.1:{http}\r\n"
                       f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                       "Sec-WebSocket-Version: 13\r\n\r\n").encode())
            assert s.recv(100).startswith(b"HTTP/1.1 101 ")
            t0 = time.monotonic()
            view.send_signal(signal.SIGINT)
            rc = view.wait(30)
            took = time.monotonic() - t0
    finally:
        stop(view)
    assert rc == 0 and took < 3.0, took


@pytest.mark.browser
@pytest.mark.parametrize("humanoid", ["andy", "nancy"])
def test_hanim_view_plays_a_captured_clip_on_andy_and_nancy(tmp_path, humanoid):
    """hanim-view on a captured BVH clip (retargeted onto the humanoid the page shows): at set times the
    page's joints are the retargeted clip's, and the screenshot shows the humanoid (HANIM_SCREENSHOT_DIR
    keeps it for looking at)."""
    from hanim_tools import files, quat
    from hanim_tools.humanoid.rebase import RebaseOptions, rebase
    from hanim_tools.motion.clip import angle_between
    from hanim_tools.recording.load import load_clip

    from .helpers import NANCY, SHARED

    clip_path = SHARED / "data" / "motion" / "bandai" / "dataset-2_raise-up-left-hand_normal_001.bvh"
    if not clip_path.exists() or (humanoid == "nancy" and not NANCY.exists()):
        pytest.skip("../shared's captured clips (and Nancy) are absent")
    model = str(NANCY) if humanoid == "nancy" else None
    h = rebase(files.read_humanoid(model or files.bundled_model()), RebaseOptions(layout="local"))
    clip = load_clip(str(clip_path), onto=h)
    http = free_ports(1)
    cmd = ["hanim-view", str(clip_path), "--http-port", str(http)] + (["--humanoid", model] if model else [])
    view = start(cmd, stdout=subprocess.PIPE, text=True)
    try:
        with playwright() as pw:
            browser, page, console = open_viewer(pw, wait_url(view))
            page.wait_for_function("window.hanimViewer.timeline !== undefined", timeout=30000)
            frames = page.evaluate("window.hanimViewer.timeline.frames")
            got = {}
            joint = "l_shoulder"
            k = clip.names.index(joint)
            for t in (0.0, 1.0, 1.5):
                want = clip.rotations[int(np.searchsorted(clip.times, t + 1e-9, side="right") - 1), k]
                got[t] = _rotation_at(page, t, joint, want)
                if t == 1.0:
                    shot = page.screenshot()  # the arm raised
            browser.close()
    finally:
        stop(view)
    assert frames == clip.frames
    for t, r in got.items():
        q = quat.from_axis_angle(np.array(r[:3], dtype=float), float(r[3]))
        i = int(np.searchsorted(clip.times, t + 1e-9, side="right") - 1)
        best = int(np.argmin(angle_between(q, clip.rotations[:, k])))
        assert angle_between(q, clip.rotations[i, k]) < 2e-4, (t, i, best)
    # the arm raised at 1 s (the shoulder turned 1.66 rad), lowered again by 1.5 s
    assert float(got[1.0][3]) > 1.5 and float(got[1.5][3]) < 0.6 and float(got[0.0][3]) < 0.4
    picture = png_array(shot)
    assert picture.std() > 5  # a humanoid drawn, not a blank canvas
    keep = os.environ.get("HANIM_SCREENSHOT_DIR")
    if keep:
        (__import__("pathlib").Path(keep) / f"bvh_{humanoid}.png").write_bytes(shot)
    # (Nancy's file names textures and a script that are not beside it: X_ITE's complaints are not the page's)
    assert [c for c in console if c[0] == "pageerror"] == []
