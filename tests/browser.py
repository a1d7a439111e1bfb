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
