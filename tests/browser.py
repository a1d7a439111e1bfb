"""Helpers to drive the viewer in headless Debian Chromium with Playwright (tests and tooling)."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import os
import shutil
from pathlib import Path

import pytest

CHROMIUM = os.environ.get("HANIM_CHROMIUM", "/usr/bin/chromium")
ARGS = [
    "--no-sandbox",  # root, as in CI
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",  # software WebGL
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-quic",  # no network here
    # the page composited in software too: compositing through SwiftShader kept the GPU process at 0.7
    # of a core beside a streaming page (0.3 this way; the whole machine 1.36 cores, 0.83 this way)
    "--disable-gpu-compositing",
]


def require_browser():
    """Skip (locally) or fail (in CI) when Chromium, Playwright or X_ITE are missing."""
    from hanim_tools.errors import HanimError
    from hanim_tools.viewer.server import xite_dir

    missing = []
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        missing.append(f"Chromium ({CHROMIUM}; apt-get install chromium)")
    if importlib.util.find_spec("playwright") is None:
        missing.append("Playwright for Python (pip install playwright)")
    try:
        xite_dir()
    except HanimError as exc:
        missing.append(str(exc))
    if missing:
        message = "browser test needs " + "; ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(message + " (CI must install them: see .ci/run)")
        pytest.skip(message)


# One Playwright driver and one Chromium per test process, started by the first browser test and
# stopped when the session ends (conftest.py): starting both took 1.6 s of every browser test. Each
# test still gets pages of its own, each in a fresh browser context (no cookies, storage or routes
# shared), closed when the test closes its "browser".
#
# Playwright's sync API marks its event loop as the thread's running loop between its calls, which
# makes asyncio.run() refuse to start: the loop is marked only inside ``playwright()`` and unmarked
# after every test (:func:`after_test`, from conftest.py).
_SESSION: dict = {}


@contextlib.contextmanager
def playwright():
    """The test process's Playwright (sync API), in place of ``sync_playwright()``."""
    if "pw" not in _SESSION:
        from playwright.sync_api import sync_playwright

        manager = sync_playwright()
        _SESSION["pw"], _SESSION["manager"] = manager.start(), manager
        _SESSION["loop"] = asyncio._get_running_loop()
    asyncio._set_running_loop(_SESSION["loop"])
    yield _SESSION["pw"]


def after_test() -> None:
    """After a test: the pages a failed test left open closed (each would go on drawing, on the CPU,
    beside every later test), and Playwright's loop no longer marked running, for the next test's
    asyncio."""
    if "loop" in _SESSION:
        asyncio._set_running_loop(_SESSION["loop"])
        for shared in _SESSION.pop("open", []):
            shared.close()
        asyncio._set_running_loop(None)


def stop_session() -> None:
    """Close the shared Chromium and stop the driver (at the end of the session)."""
    if "loop" in _SESSION:
        asyncio._set_running_loop(_SESSION.pop("loop"))
    browser, manager = _SESSION.pop("browser", None), _SESSION.pop("manager", None)
    _SESSION.pop("pw", None)
    with contextlib.suppress(Exception):
        if browser is not None:
            browser.close()
    with contextlib.suppress(Exception):
        if manager is not None:
            manager.__exit__(None, None, None)


class _Browser:
    """A test's share of the process's Chromium: ``new_page`` opens a page in a context of its own
    (``viewport``, default :data:`VIEWPORT`, and the other context options apply to it), ``close``
    closes them all."""

    def __init__(self, browser) -> None:
        self._browser, self._contexts = browser, []

    def new_page(self, **options):
        # Software WebGL draws every pixel on the CPU, every frame: a test page is 640x360 (a quarter of
        # Playwright's 1280x720) unless the test asks for its size.
        options["viewport"] = options.get("viewport") or VIEWPORT
        context = self._browser.new_context(**options)
        self._contexts.append(context)
        return context.new_page()

    def close(self) -> None:
        while self._contexts:
            with contextlib.suppress(Exception):  # a context the test closed itself, or a crashed page
                self._contexts.pop().close()


def launch(playwright):
    browser = _SESSION.get("browser")
    if browser is None or not browser.is_connected():  # the first test, or after a crash
        browser = _SESSION["browser"] = playwright.chromium.launch(executable_path=CHROMIUM, args=ARGS,
                                                                   headless=True)
    shared = _Browser(browser)
    _SESSION.setdefault("open", []).append(shared)
    return shared


def open_viewer(playwright, url: str, viewport: dict | None = None):
    """Chromium on the viewer page, once X_ITE has loaded the humanoid.

    Returns (browser, page, console): ``console`` collects (type, text) of the
    page's console messages and uncaught errors (type "pageerror").
    """
    browser = launch(playwright)
    page = browser.new_page(viewport=viewport) if viewport else browser.new_page()
    console: list[tuple[str, str]] = []
    page.on("console", lambda m: console.append((m.type, m.text)))
    page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
    page.goto(url)
    page.wait_for_function("window.hanimViewer && window.hanimViewer.ready", timeout=60000)
    return browser, page, console


VIEWPORT = {"width": 640, "height": 360}
SITE_BASE = "http://x3d.test"  # served by Playwright from a folder: no socket of the test's own


def x_ite_site(folder: Path) -> Path:
    """A folder with X_ITE and a page holding one x3d-canvas, for :func:`open_site`."""
    from hanim_tools.viewer.server import xite_dir

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "x_ite").symlink_to(Path(xite_dir()).resolve())
    (folder / "index.html").write_text(
        '<!DOCTYPE html><html><head><script src="x_ite/x_ite.min.js"></script></head>'
        '<body><x3d-canvas style="width:320px;height:240px"></x3d-canvas></body></html>', encoding="utf-8")
    return folder


def serve_site(page, folder: Path) -> None:
    """Answer the page's requests under SITE_BASE from ``folder`` (404 for what is not there)."""
    def serve(route) -> None:
        path = (folder / route.request.url[len(SITE_BASE) + 1:].split("?")[0].split("#")[0]).resolve()
        if path.is_file():
            route.fulfill(path=str(path))
        else:
            route.fulfill(status=404, body="File not found", headers={"Content-Type": "text/plain"})

    page.route(SITE_BASE + "/**", serve)


def open_site(page) -> None:
    """Load the site's page and wait until X_ITE's browser is up."""
    page.goto(SITE_BASE + "/index.html")
    page.wait_for_function("window.X3D && document.querySelector('x3d-canvas').browser", timeout=60000)

