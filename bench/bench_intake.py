#!/usr/bin/env python3
"""Sensor intake per performer: the CPU a hanim-serve takes for 1, 2, 5, 10 and 20 performers.

Each performer is a suit of 15 MARG sensors at 100 Hz in the 'sensor' layout (a UDP port per sensor,
two samples a datagram: 750 datagrams a second a performer), on the simulator's walk. Every datagram
is made beforehand; one sender process replays them on their times to every performer's ports (the
same walk for each, numbered as its own), so twenty suits do not need twenty simulators and the
figure is the server's alone. One MUTUP client follows every performer and counts the frames whose
status has a stale sensor (the stale share).

The server's CPU (user + system, /proc) is taken over ``--seconds`` after two seconds of warm-up;
``--repeat`` runs give the median. ``--load N`` runs N busy loops beside it. ``--profile`` profiles
one performer's intake in-process (the core on the same datagrams) and prints its top entries.

Run ``python bench/bench_intake.py``; it rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from bench.bench_fanout import cpu_seconds  # noqa: E402
from hanim_tools.marg import sim  # noqa: E402
from hanim_tools.marg.calibration import dumps  # noqa: E402
from hanim_tools.mutup.client import MutupClient  # noqa: E402
from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN, STATUS_STALE  # noqa: E402
from hanim_tools.processes import stop_processes  # noqa: E402

BIN = Path(sys.executable).parent
SPACING = 20  # sensor ports between performers (hanim-serve's default)
WARMUP = 2.0

# The sender: the datagrams (time, port offset, bytes) of one suit, sent to every suit's ports on their
# times; a batch every 5 ms. It runs as its own process, so the server's CPU is the server's.
SENDER = r"""
import pickle, socket, sys, time
path, base, n, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
with open(path, "rb") as f:
    times, ports, data = pickle.load(f)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
span = times[-1] + 0.01
start = time.monotonic()
i = lap = 0
total = len(times)
while True:
    now = time.monotonic() - start
    if now >= seconds:
        break
    while i < total and times[i] + lap * span <= now:
        for k in range(n):
            try:
                sock.sendto(data[i], ("127.0.0.1", base + 20 * k + ports[i]))
            except OSError:
                pass
        i += 1
        if i == total:
            i, lap = 0, lap + 1
    time.sleep(0.005)
"""


def _datagrams(seconds: float):
    rec = sim.simulate(sim.builtin_motion("walk"), duration=seconds, model=sim.SensorModel(seed=1))
    items = [(float(rec.t[i]), k, d) for i, group in sim.udp_datagrams(rec, "sensor") for k, d in group]
    return rec, items


async def _stale_share(port: int, seconds: float) -> tuple[float, int]:
    """Over ``seconds``: the share of frames with a stale sensor, and the frames seen."""
    client = MutupClient("127.0.0.1", port, name="bench-intake")
    frames = stale = 0
    end = None

    async def count():
        nonlocal frames, stale, end
        async for f in client.frames():
            now = time.monotonic()
            if end is None:
                end = now + seconds
            if now >= end:
                return
            frames += 1
            heard = (f.status & STATUS_NOT_SEEN) == 0
            stale += bool(np.any((f.status & STATUS_STALE).astype(bool) & heard))

    try:
        await asyncio.wait_for(count(), seconds + 10.0)
    except asyncio.TimeoutError:
        pass
    finally:
        await client.close()
    return (stale / frames if frames else 1.0), frames


def run(n: int, seconds: float, base: int, tmp: Path, pickled: Path) -> dict:
    cal = tmp / "cal.json"
    args = [str(BIN / "hanim-serve"), "--port", str(base), "--sensor-port", str(base + 100), "--calibration", str(cal),
            "--status-interval", "3600", "-q", "--max-clients", "8"]
    for k in range(n):
        args += ["--performer", f"p{k}:{base + 100 + SPACING * k}"]
    serve = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    sender = None
    try:
        time.sleep(1.5)
        if serve.poll() is not None:
            raise SystemExit(f"hanim-serve did not start: {serve.stderr.read().decode()[-500:]}")
        sender = subprocess.Popen([sys.executable, "-c", SENDER, str(pickled), str(base + 100), str(n),
                                   str(seconds + WARMUP + 8)])
        time.sleep(WARMUP)
        c0, t0 = cpu_seconds(serve.pid), time.monotonic()
        share, frames = asyncio.run(_stale_share(base, seconds))
        c1, t1 = cpu_seconds(serve.pid), time.monotonic()
    finally:
        stop_processes([p for p in (sender, serve) if p is not None])
    cpu = (c1 - c0) / (t1 - t0)
    return {"performers": n, "cpu": cpu, "per_performer": cpu / n, "stale": share, "frames_per_s": frames / seconds}


def profile(items, rec) -> str:
    """The top entries of one performer's intake, in-process (the core on the same datagrams)."""
    from hanim_tools.mutup.config import ServerConfig
    from hanim_tools.mutup.core import ServerCore

    cfg = ServerConfig(calibration=rec.calibration, status_interval=1e9, layout="sensor")

    def feed():
        core = ServerCore(cfg)
        core.take_reset(0, "full", "bench", 0.5)
        src = ("127.0.0.1", 1)
        for now, k, d in items:
            us = int(now * 1e6)
            core.tick(now, us)
            core.sensor_datagram(0, k, d, src, now, us)

    feed()  # warm
    t0 = time.process_time()
    feed()
    share = (time.process_time() - t0) / (items[-1][0] + 0.01)
    prof = cProfile.Profile()
    prof.runcall(feed)
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(12)
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip() and ("(" in ln or "ncalls" in ln)]
    return f"in-process, one performer: {100 * share:.2f}% of a core\n" + "\n".join(lines[:14])


def _verdict(rows: list[dict]) -> str:
    """What the table says against the targets: 3% of a core a performer, and none stale."""
    first, last = rows[0], rows[-1]
    span = last["performers"] - first["performers"]
    marginal = (last["cpu"] - first["cpu"]) / span if span else first["cpu"]
    worst = max(r["stale"] for r in rows)
    met = [int(r["performers"]) for r in rows if r["per_performer"] <= 0.03]
    return (f"Each performer past the first adds {100 * marginal:.2f}% of a core (from {int(first['performers'])} "
            f"to {int(last['performers'])}); the first pays the server's own {100 * (first['cpu'] - marginal):.1f}% "
            "too (its timers, the client's pings and panel). Target, at most 3% of a core a performer: "
            + (f"met at {', '.join(map(str, met))} performers, **not met** below" if met and met[0] != first["performers"]
               else "met everywhere" if met else "**not met**")
            + f". Stale share at worst {100 * worst:.2f}% (target: none stale at 20 performers).")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--performers", default="1,2,5,10,20")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--load", type=int, default=0, help="busy loops beside it")
    ap.add_argument("--base-port", type=int, default=24000)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    rec, items = _datagrams(args.seconds + 20.0)  # no wrap-around inside the window
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    rows, notes = [], ""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            (tmp / "cal.json").write_text(dumps(rec.calibration))
            pickled = tmp / "datagrams.pickle"
            import pickle

            with open(pickled, "wb") as f:
                pickle.dump(([t for t, _, _ in items], [k for _, k, _ in items], [d for _, _, d in items]), f)
            for n in (int(x) for x in args.performers.split(",")):
                runs = [run(n, args.seconds, args.base_port, tmp, pickled) for _ in range(args.repeat)]
                med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
                rows.append(med)
                print(f"{n:>3} performers: server {100 * med['cpu']:.1f}% of a core, {100 * med['per_performer']:.2f}% "
                      f"per performer, stale share {100 * med['stale']:.2f}%, {med['frames_per_s']:.0f} frames/s",
                      flush=True)
            if args.profile:
                notes = profile(items, rec)
                print(notes)
    finally:
        stop_processes(busy)
    if not args.no_write:
        load = f", with {args.load} busy loop(s) beside it" if args.load else ""
        table = "\n".join(f"| {int(r['performers'])} | {100 * r['cpu']:.1f}% | {100 * r['per_performer']:.2f}% | "
                          f"{100 * r['stale']:.2f}% | {r['frames_per_s']:.0f} |" for r in rows)
        body = (f"## Sensor intake per performer{load}\n\n"
                f"Command: `python bench/bench_intake.py{' --load %d' % args.load if args.load else ''}"
                f"{' --profile' if args.profile else ''}` on {machine()}; median of {args.repeat} runs of "
                f"{args.seconds:g} s each.\n\n"
                "One sender process replays prebuilt datagrams (15 sensors at 100 Hz, 750 datagrams a second a "
                "performer) to every performer's sensor ports; the server's CPU is its own, over the window. "
                "The stale share is the share of frames, seen by one client following everyone, with a stale "
                "sensor.\n\n"
                "| performers | server CPU | per performer | stale share | frames/s to the client |\n"
                "| ---: | ---: | ---: | ---: | ---: |\n" + table + "\n")
        body += "\n" + _verdict(rows) + "\n"
        if notes:
            body += "\nProfile (one performer, in-process, by own time):\n\n```\n" + notes + "\n```\n"
        write_section("bench_intake" + (f"_load{args.load}" if args.load else ""), body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
