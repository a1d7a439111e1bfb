"""Helpers to drive the viewer in headless Debian Chromium with Playwright (tests and tooling)."""

from __future__ import annotations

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


def launch(playwright):
    return playwright.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)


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

