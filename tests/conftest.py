"""Shared fixtures (the helpers they use, and every other shared helper, are in helpers.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from hypothesis import settings

from .helpers import ANDYLOW, BIN, NANCY, Process, free_ports

# Hypothesis's per-example deadline (200 ms) is a timed assertion: on a loaded machine an example of
# test_quat took 262 ms and failed the suite. What the properties check is correctness; speed is the
# benchmarks'.
settings.register_profile("hanim", deadline=None)
settings.load_profile("hanim")


def pytest_sessionfinish(session, exitstatus):
    # the process's shared Chromium, if a browser test started it
    from .browser import stop_session

    stop_session()


def pytest_runtest_teardown(item, nextitem):
    # see browser.py: the pages a test left open closed, asyncio.run() free to start in the next
    from .browser import after_test

    after_test()


@pytest.fixture
def andylow_text() -> str:
    return ANDYLOW.read_text(encoding="utf-8")


@pytest.fixture
def nancy_path() -> Path:
    if not NANCY.exists():
        pytest.skip(f"{NANCY} is absent (it comes with ../shared, beside the checkout)")
    return NANCY


@pytest.fixture
def live(tmp_path):
    """A hanim-serve on free ports with hanim-sim streaming the arm raise into it (every sensor live);
    its resets are taken 0.2 s after they are asked for."""
    base = free_ports(16)
    port = base + 15
    cal = tmp_path / "cal.json"
    assert subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)]).returncode == 0
    serve = Process("hanim-serve", "--port", port, "--sensor-port", base, "--calibration", cal, "--reset-delay", 0.2)
    sim = None
    try:
        serve.wait_line("listening on")
        sim = Process("hanim-sim", "--motion", "arm-raise", "--loop", "--port", base, "-q")
        serve.wait_line(r"sensor 14 \(r_wrist\) is live")  # a client that connects now gets samples
        yield port
    finally:
        if sim is not None:
            sim.stop()
        serve.stop()


def pytest_runtest_setup(item):
    # a browser test needs Chromium, Playwright and X_ITE: skipped without them, failed in CI (browser.py)
    if item.get_closest_marker("browser"):
        from .browser import require_browser

        require_browser()


def pytest_collection_modifyitems(config, items):
    # The browser tests are one xdist group (make test runs --dist loadgroup): one worker runs them, one
    # at a time. Software WebGL draws on the CPU: two pages streaming at once took most of both cores
    # and slowed every test beside them; the other workers take the tests that wait on sockets.
    for item in items:
        if item.get_closest_marker("browser"):
            item.add_marker(pytest.mark.xdist_group("browser"))
