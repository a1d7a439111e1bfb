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
