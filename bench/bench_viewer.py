#!/usr/bin/env python3
"""End-to-end latency to the browser: sensor datagram -> hanim-serve -> hanim-stream --view -> X_ITE.

Runs the real tools on loopback (hanim-sim at 100 Hz, hanim-serve, hanim-stream
--view) and headless Debian Chromium through Playwright. The page records, for
every frame, the time at which it set the MotionUpdater's ``set_pose`` minus
the frame's timestamp (when the server received the sensor datagram; on
loopback the datagram's own transit is a few microseconds). Reports p50/p99
over ``--seconds`` after a warm-up, and the frames the page applied per second.

Run ``python bench/bench_viewer.py``; it rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import machine, write_section  # noqa: E402
from tests.browser import open_viewer  # noqa: E402
from tests.test_viewer import BIN, start, stop, wait_url  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--port", type=int, default=17200)
    ap.add_argument("--sensor-port", type=int, default=18200)
    ap.add_argument("--http-port", type=int, default=18300)
    ap.add_argument("--size", default="640x480", help="page size in CSS pixels (software rendering costs per pixel)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        cal = Path(tmp) / "cal.json"
        subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal), "-q"], check=True)
        serve = start(["hanim-serve", "--port", str(args.port), "--sensor-port", str(args.sensor_port),
                       "--calibration", str(cal), "-q"])
        simp = view = None
        try:
            time.sleep(1.0)
            simp = start(["hanim-sim", "--motion", "walk", "--loop", "--port", str(args.sensor_port), "-q"])
            view = start(["hanim-stream", "--server", "127.0.0.1", "--port", str(args.port), "--view",
                          "--http-port", str(args.http_port), "-q"], stdout=subprocess.PIPE, text=True)
            url = wait_url(view)
            with sync_playwright() as pw:
                w, h = (int(v) for v in args.size.split("x"))
                browser, page, _ = open_viewer(pw, url, {"width": w, "height": h})
                time.sleep(3.0)
                page.evaluate("window.hanimViewer.latencies = []")
                a0 = page.evaluate("window.hanimViewer.applied")
                t0 = time.time()
                lat: list[float] = []
                while time.time() - t0 < args.seconds:
                    time.sleep(1.0)
                    lat += page.evaluate("window.hanimViewer.latencies.splice(0)")
                rate = (page.evaluate("window.hanimViewer.applied") - a0) / (time.time() - t0)
                browser.close()
        finally:
            stop(view, simp, serve)
    lat_a = np.array(lat)
    p50, p99 = np.percentile(lat_a, 50), np.percentile(lat_a, 99)
    lines = ["## Latency to the browser", "",
             f"Command: `python bench/bench_viewer.py --seconds {args.seconds:g} --size {args.size}` on {machine()}, headless Debian",
             "Chromium (software WebGL, SwiftShader) driven by Playwright; hanim-sim `walk` at 100 Hz, hanim-serve",
             "(vqf), hanim-stream --view, all on loopback. Latency: the page's time of setting MotionUpdater.set_pose",
             "minus the frame's timestamp (the server's receipt of the sensor datagram).", "",
             "| frames | frames applied per second | latency p50 | latency p99 |", "| ---: | ---: | ---: | ---: |",
             f"| {len(lat_a):,} | {rate:.1f} | {p50:.2f} ms | {p99:.2f} ms |", "",
             f"Target: p99 under 30 ms on loopback (got {p99:.2f} ms)."]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_viewer", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
