#!/usr/bin/env python3
"""Pages straight from NATS: sensor-to-page latency through NATS's WebSocket listener beside the MUTUP
path's, and how many WebSocket readers one NATS server feeds.

One nats-server (a WebSocket listener, a read-only viewer user), hanim-serve --publish to it, hanim-sim
``walk`` at 100 Hz. Latency: headless Chromium on ``hanim-view --nats`` (the page's own NATS client)
and on ``hanim-stream --view`` (the MUTUP path, a process beside the browser), each for ``--seconds``:
the page's time of applying a frame minus the frame's timestamp (the server's receipt of the sensor
datagram). Readers: N WebSocket connections to the NATS server in one process of this benchmark
(the NATS protocol spoken by hand over ``websockets``), each subscribed to the performer's frames,
counted over ``--seconds``; the NATS server's CPU (/proc) over the same window.

Run ``python bench/bench_nats_page.py``; it rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import machine, write_section  # noqa: E402
from bench.bench_fanout import cpu_seconds  # noqa: E402
from tests.browser import open_viewer  # noqa: E402
from tests.nats_cluster import nats_server  # noqa: E402
from tests.test_nats_page import _nats_conf  # noqa: E402
from tests.test_viewer import start, stop, wait_url  # noqa: E402


def page_latency(pw, cmd: list[str], seconds: float) -> tuple[np.ndarray, float]:
    view = start(cmd, stdout=subprocess.PIPE, text=True)
    try:
        url = wait_url(view)
        browser, page, _ = open_viewer(pw, url, {"width": 640, "height": 480})
        page.wait_for_function("window.hanimViewer.applied > 50", timeout=30000)
        time.sleep(2.0)
        page.evaluate("window.hanimViewer.latencies = []")
        a0, t0 = page.evaluate("window.hanimViewer.applied"), time.time()
        lat: list[float] = []
        while time.time() - t0 < seconds:
            time.sleep(1.0)
            lat += page.evaluate("window.hanimViewer.latencies.splice(0)")
        rate = (page.evaluate("window.hanimViewer.applied") - a0) / (time.time() - t0)
        browser.close()
    finally:
        stop(view)
        if view.stdout is not None:
            view.stdout.close()
    return np.array(lat), rate


async def _reader(url: str, subject: str, counts: list, k: int, ready: asyncio.Event) -> None:
    import websockets

    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(b'CONNECT {"verbose":false,"pedantic":false,"user":"viewer","pass":"viewer-pw","protocol":1}\r\n'
                      + f"SUB {subject} 1\r\nPING\r\n".encode())
        buf = b""
        async for data in ws:
            buf += data if isinstance(data, bytes) else data.encode()
            while True:
                end = buf.find(b"\r\n")
                if end < 0:
                    break
                line = buf[:end]
                if line.startswith(b"MSG "):
                    size = int(line.split()[-1])
                    if len(buf) < end + 2 + size + 2:
                        break
                    buf = buf[end + 2 + size + 2:]
                    counts[k] += 1
                    continue
                buf = buf[end + 2:]
                if line == b"PING":
                    await ws.send(b"PONG\r\n")
                elif line == b"PONG":
                    ready.set()


async def readers(url: str, subject: str, n: int, seconds: float, nats_pid: int) -> dict:
    counts = [0] * n
    readies = [asyncio.Event() for _ in range(n)]
    tasks = [asyncio.ensure_future(_reader(url, subject, counts, k, readies[k])) for k in range(n)]
    try:
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in readies)), 60)
        await asyncio.sleep(1.0)
        c0, before, t0 = cpu_seconds(nats_pid), list(counts), time.monotonic()
        await asyncio.sleep(seconds)
        c1, after, t1 = cpu_seconds(nats_pid), list(counts), time.monotonic()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    got = np.array(after) - np.array(before)
    return {"readers": n, "per_reader": float(np.median(got)) / (t1 - t0), "least": float(got.min()) / (t1 - t0),
            "nats_cpu": 100.0 * (c1 - c0) / (t1 - t0)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--readers", type=int, nargs="+", default=[1, 50, 200])
    ap.add_argument("--base-port", type=int, default=28000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    base = args.base_port
    sensors, port, nport, wsport, http = base, base + 15, base + 16, base + 17, base + 18
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "nats.conf"
        _nats_conf(conf, nport, wsport)
        natsd = subprocess.Popen([nats_server(), "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        serve = simp = None
        try:
            time.sleep(1.0)
            serve = start(["hanim-serve", "--port", str(port), "--sensor-port", str(sensors), "-q", "--publish",
                           f"nats://127.0.0.1:{nport}", "--nats-user", "origin", "--nats-password", "origin-pw"])
            time.sleep(1.5)
            simp = start(["hanim-sim", "--motion", "walk", "--loop", "--port", str(sensors), "-q"])
            with sync_playwright() as pw:
                nats_lat, nats_rate = page_latency(pw, ["hanim-view", "--nats", f"ws://127.0.0.1:{wsport}", "--nats-user",
                                                        "viewer", "--nats-password", "viewer-pw", "--http-port",
                                                        str(http), "-q"], args.seconds)
                mutup_lat, mutup_rate = page_latency(pw, ["hanim-stream", "--server", "127.0.0.1", "--port", str(port),
                                                          "--view", "--http-port", str(http + 1), "-q"], args.seconds)
            rows = [asyncio.run(readers(f"ws://127.0.0.1:{wsport}", "hanim.default.frames", n, args.seconds, natsd.pid))
                    for n in args.readers]
        finally:
            stop(simp, serve)
            natsd.terminate()
            natsd.wait(10)
    lat = [("NATS WebSocket, the page's own client (hanim-view --nats)", nats_lat, nats_rate),
           ("MUTUP, through hanim-stream --view", mutup_lat, mutup_rate)]
    lines = ["## Pages straight from NATS", "",
             f"Command: `python bench/bench_nats_page.py --seconds {args.seconds:g}` on {machine()}; one nats-server",
             "with a WebSocket listener, hanim-serve --publish to it, hanim-sim `walk` at 100 Hz; headless Chromium",
             "(software WebGL). Latency: the page's time of applying a frame minus the frame's timestamp (the server's",
             "receipt of the sensor datagram).", "",
             "| path | frames | frames applied per second | latency p50 | latency p99 |", "| --- | ---: | ---: | ---: | ---: |"]
    lines += [f"| {name} | {len(a):,} | {r:.1f} | {np.percentile(a, 50):.2f} ms | {np.percentile(a, 99):.2f} ms |"
              for name, a, r in lat]
    lines += ["", "WebSocket readers of the performer's frames on the one NATS server (in one process of the benchmark):", "",
              "| readers | frames/s each (median) | the least served | nats-server CPU |", "| ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['readers']} | {r['per_reader']:.1f} | {r['least']:.1f} | {r['nats_cpu']:.1f}% |" for r in rows]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_nats_page", body)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
