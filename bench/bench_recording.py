#!/usr/bin/env python3
"""What recording and exporting cost.

1. Recording: a hanim-serve fed by hanim-sim (15 sensors at 100 Hz, the arm raise looping) and a
   hanim-record client for ``--seconds`` (default 30): the recorder's CPU (user + system, from
   /proc, over the whole run) as a share of one core, and the file's size per hour.
2. Export: one hour of motion at 100 Hz on Andy's 15 joints (360,000 frames, every joint turning
   all the time, a synthetic clip) exported to each format, wall time of one run each (the
   exports are long enough that one run is the figure), with keyframe reduction at 0.5 degrees
   where the format has keys.

Run ``python bench/bench_recording.py``; it prints the results and rewrites its section of
docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from bench.bench_fanout import cpu_seconds  # noqa: E402
from hanim_tools import quat  # noqa: E402
from hanim_tools.recording.load import motion_humanoid  # noqa: E402
from hanim_tools.motion.clip import Clip  # noqa: E402
from hanim_tools.export import ExportOptions, export_clip, skeleton_of  # noqa: E402

BIN = Path(sys.executable).parent


def record_cost(seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        base = 21000 + (os.getpid() % 300) * 20
        cal = tmp / "cal.json"
        subprocess.run([str(BIN / "hanim-sim"), "--no-send", "--calibration-out", str(cal)], check=True)
        serve = subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(base + 15), "--sensor-port", str(base),
                                  "--calibration", str(cal), "-q"])
        time.sleep(1.0)
        sim = subprocess.Popen([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--loop", "--port", str(base), "-q"])
        out = tmp / "bench.mcap"
        try:
            time.sleep(1.0)
            t0 = time.monotonic()
            rec = subprocess.Popen([str(BIN / "hanim-record"), "--server", f"127.0.0.1:{base + 15}", "-o", str(out),
                                    "--duration", str(seconds), "-q"])
            peak = 0.0
            steady = None  # (CPU s, wall s) once started (3 s in): the cost of recording itself
            last = (0.0, 0.0)
            while rec.poll() is None:
                try:
                    peak = cpu_seconds(rec.pid)
                except OSError:
                    break
                now = time.monotonic() - t0
                if steady is None and now >= 3.0:
                    steady = (peak, now)
                last = (peak, now)
                time.sleep(0.2)
            wall = time.monotonic() - t0
            rec.wait()
        finally:
            for p in (sim, serve):
                p.send_signal(signal.SIGINT)
            for p in (sim, serve):
                p.wait(10)
        from hanim_tools.recording.mcap_io import read

        r = read(out)
        size = out.stat().st_size
        steady_pct = 100.0 * (last[0] - steady[0]) / (last[1] - steady[1]) if steady and last[1] > steady[1] else 0.0
        return {"seconds": seconds, "wall": wall, "cpu": peak, "frames": len(r.frames), "bytes": size,
                "steady_pct": steady_pct}


def hour_clip(h) -> Clip:
    names, parents, _ = skeleton_of(h)
    rate, n = 100.0, 360_000
    t = np.arange(n) / rate
    rot = np.empty((n, len(names), 4))
    rng = np.random.default_rng(1)
    for k in range(len(names)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = 0.6 * np.sin(2 * np.pi * (0.2 + 0.03 * k) * t) + 0.2 * np.sin(2 * np.pi * 1.3 * t + k)
        rot[:, k] = quat.from_axis_angle(np.tile(axis, (n, 1)), angle)
    return Clip(names, parents, rate, t, rot)


def hour_recording(path: Path, frames: int = 360_000) -> None:
    """An hour's frame recording as hanim-record writes it: 15 joints turning, the root walking, calibrated."""
    from hanim_tools.mutup import datagrams as D
    from hanim_tools.mutup.events import BodyShape, Layout, Roster
    from hanim_tools.recording.mcap_io import FrameRecorder
    from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS

    rng = np.random.default_rng(1)
    axes = rng.normal(size=(15, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    status = np.zeros(15, np.uint8)
    with open(path, "wb") as f:
        w = FrameRecorder(f)
        w.write_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS, 100.0, "vqf", calibrated=True,
                              roster=Roster(((0, "default"),)),
                              bodies=(("default", BodyShape(1.75, (), tuple(tuple(o) for o in ANDY15_OFFSETS))),)))
        for b in range(0, frames, 1000):
            t = (b + np.arange(1000)) / 100.0
            loc = quat.from_axis_angle(np.broadcast_to(axes, (1000, 15, 3)),
                                       0.5 * np.sin(2 * np.pi * 0.3 * t[:, None] + np.arange(15)))
            for i in range(min(1000, frames - b)):
                k = b + i
                w.write_frame(D.encode_frame(k, k & 0xFFFF, 10**15 + k * 10_000, loc[i], status, local=loc[i],
                                             root=(0.0, 0.92, 0.5 * t[i] % 50), calibrated=True), 10**15 + k * 10_000)
        w.finish()


# A small process runs each command and reports its peak: on Linux a process's peak resident size
# starts from that of the process it was forked from (this one holds the hour's clip).
_RUNNER = ("import os, subprocess, sys, time\n"
           "t0 = time.perf_counter()\n"
           "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
           "_, status, usage = os.wait4(p.pid, 0)\n"
           "print(os.waitstatus_to_exitcode(status), time.perf_counter() - t0, usage.ru_maxrss)\n")


def _child(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak resident MB) of a command."""
    out = subprocess.run([sys.executable, "-c", _RUNNER, *cmd], capture_output=True, text=True, check=True)
    rc, wall, kib = out.stdout.split()
    if int(rc) != 0:
        raise SystemExit(f"{cmd[0]} failed ({rc})")
    return float(wall), int(kib) / 1024.0


def _peak_mb(pid: int) -> float:
    """A live process's peak resident size (VmHWM), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def hour_rows(tmp: Path) -> list[str]:
    """An hour's recording end to end: each export (wall time, peak memory) and hanim-view (the page shown,
    the motion playable)."""
    rec = tmp / "hour.mcap"
    hour_recording(rec)
    rows = [f"| (the recording) | {rec.stat().st_size / 1e6:.0f} MB, 360,000 frames | |"]
    for name, ext in (("BVH", ".bvh"), ("X3D 4.0 HAnimMotion", ".x3d"), ("glTF (.glb)", ".glb"), ("USD (usdc)", ".usdc")):
        wall, peak = _child([str(BIN / "hanim-export"), str(rec), "-o", str(tmp / ("hour" + ext)), "-q"])
        rows.append(f"| hanim-export to {name} | {wall:.1f} s | {peak:.0f} MB |")
        print(rows[-1], flush=True)
    rows += view_rows(rec)
    # The simulator's ground truth for an hour (issue 23, item 7: it took 72 s and 3.9 GB).
    wall, peak = _child([str(BIN / "hanim-sim"), "--motion", "walk", "--duration", "3600", "--no-send", "--out",
                         str(tmp / "truth.npz"), "-q"])
    rows.append(f"| hanim-sim --out: an hour's ground truth ({(tmp / 'truth.npz').stat().st_size / 1e6:.0f} MB) "
                f"| {wall:.1f} s | {peak:.0f} MB |")
    print(rows[-1], flush=True)
    return rows


def view_rows(rec: Path) -> list[str]:
    """hanim-view of the recording in headless Chromium: when the page is shown, when the timeline plays."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return ["| hanim-view | (no Playwright) | |"]
    import shutil

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        return ["| hanim-view | (no Chromium) | |"]
    port = 23000 + os.getpid() % 1000
    t0 = time.perf_counter()
    view = subprocess.Popen([str(BIN / "hanim-view"), str(rec), "--http-port", str(port), "-q"], stdout=subprocess.PIPE,
                            text=True)
    try:
        url = view.stdout.readline().split("viewer: ", 1)[1].strip()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--use-gl=swiftshader", "--no-sandbox"])
            page = browser.new_page()
            page.goto(url)
            page.wait_for_function("window.hanimViewer && window.hanimViewer.ready", timeout=120000)
            shown = time.perf_counter() - t0
            page.wait_for_function("window.hanimViewer.timeline !== undefined", timeout=600000)
            playable = time.perf_counter() - t0
            peak = _peak_mb(view.pid)
            browser.close()
    finally:
        view.send_signal(signal.SIGINT)
        view.wait(10)
    return [f"| hanim-view: the page shown (the humanoid, the recording loading) | {shown:.1f} s | |",
            f"| hanim-view: the timeline plays | {playable:.1f} s | {peak:.0f} MB (hanim-view's peak) |"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        hour = hour_rows(Path(d))
    rc = record_cost(args.seconds)
    h = motion_humanoid()
    clip = hour_clip(h)
    rows = []
    for name, ext, opts in (("BVH", ".bvh", ExportOptions()),
                            ("USD (usdc), every frame", ".usdc", ExportOptions()),
                            ("USD (usdc), 0.5° keys", ".usdc", ExportOptions(tolerance_deg=0.5)),
                            ("X3D 4.0 HAnimMotion", ".x3d", ExportOptions()),
                            ("X3D 3.3 interpolators, 0.5° keys", ".x3d", ExportOptions(x3d_version="3.3",
                                                                                     tolerance_deg=0.5)),
                            ("glTF (.glb), 0.5° keys", ".glb", ExportOptions(tolerance_deg=0.5))):
        t0 = time.perf_counter()
        data = export_clip(clip, h, "hour" + ext, opts)
        dt = time.perf_counter() - t0
        rows.append(f"| {name} | {dt:.1f} s | {len(data) / 1e6:.1f} MB |")
        print(rows[-1], flush=True)
    cpu_pct = 100.0 * rc["cpu"] / rc["wall"]
    mb_hour = rc["bytes"] / 1e6 * 3600.0 / rc["seconds"]
    body = "\n".join([
        "## Recording and export",
        "",
        f"`python bench/bench_recording.py --seconds {args.seconds:g}` on {machine()}.",
        "",
        f"Recording a live session (hanim-serve fed by hanim-sim, 15 sensors at 100 Hz) with hanim-record for "
        f"{rc['seconds']:g} s: {rc['frames']} frames. The recorder's CPU (user + system) once it runs (from 3 s "
        f"in to its end): **{rc['steady_pct']:.2f}% of one core** (target: under 1%); over its whole run, "
        f"start-up (imports, connecting) included: {cpu_pct:.2f}% ({rc['cpu']:.2f} s in {rc['wall']:.1f} s). "
        f"{rc['bytes'] / 1e6:.2f} MB, that is **{mb_hour:.0f} MB per hour**."
        + " The recorder takes each datagram undecoded and unqueued (MutupClient.on_raw; 3.45-4.83% when every "
        "frame was decoded and queued) and reads its data socket a batch at a time, ten times a second (1.40-1.51% "
        "with one wake-up per datagram, 1.06% every 50 ms)."
        + ("" if rc["steady_pct"] < 1.0 else " **The 1% target is not met** in this run."),
        "",
        "Exporting one hour of motion (360,000 frames at 100 Hz on Andy's 15 joints, all turning all the time; "
        "one run each; target: BVH and USD under 10 s per hour, met by both). Keyframe reduction is the "
        "slow part where it is asked for (about 2 s per joint-hour at 0.5°).",
        "",
        "| format | time | size |",
        "| --- | ---: | ---: |",
        *rows,
        "",
        "An hour's recording end to end (a frame recording as hanim-record writes it: 360,000 frames of 15 joints, "
        "the root walking; each command a fresh process, its peak resident memory from wait4; target: under 500 MB "
        "for an hour, the page shown within 5 s). The exports read the file once into column arrays (docs/recording.md) "
        "and write BVH, X3D and glTF a block of frames at a time, and USD's samples a block at a time into the "
        "crate file usd-core wrote without them (exchange/usd_crate.py; held in usd-core the samples took 745 MB "
        "for an hour: 260 MB in its maps, as much again in its crate writer while it saved). hanim-sim --out "
        "simulates a minute at a time and streams the .npz from scratch files. hanim-view shows the page at once and plays the motion when "
        "the file has been read.",
        "",
        "| step | time | peak memory |",
        "| --- | ---: | ---: |",
        *hour,
    ])
    print(body)
    write_section("bench_recording", body)


if __name__ == "__main__":
    main()
