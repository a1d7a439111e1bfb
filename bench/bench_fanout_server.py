#!/usr/bin/env python3
"""The server's own fan-out capacity: receipt of a sensor datagram to the last client's frame in the kernel.

The client-side benchmark (bench_fanout.py) measures what clients see, and at 1,000 clients on two
cores its Python receivers take more CPU than the server, so its tail measures them. Here nothing
reads the clients' sockets. Each N runs in a fresh process holding one real ``MutupServer`` (its
core, its fan-out with sendmmsg, its timers) on loopback, with:

* N clients made through the core's real handshake (hello, welcome, probe, token, prove), each on a
  UDP socket of its own that a sink process binds and never reads (a small receive buffer, so the
  kernel drops what does not fit, after the server has handed it over); each has a task that wakes
  at the core's deadline for it and runs ``expire`` (the pings), as the server's own session task
  does, and a pong goes back to the core for every ping (the core's work, counted; what the control
  link writes is handed to no socket, so the kernel's TCP cost is not in the figures);
* hanim-sim sending 15 sensors at 100 Hz (the walk, looping) to the server's sensor ports, read by
  the server's own MARG source with the kernel's receive timestamp (SO_TIMESTAMPNS) enabled.

Latency: the kernel's receipt timestamp of the datagram that completed a frame, to the return of
the last ``sendmmsg`` (in the data plane's thread) that handed the frame to the kernel for the last client (CLOCK_REALTIME
both). CPU: this process's user + system time over the window, as a share of one core; *per
1,000 clients* is the share above the same server with no client, scaled.

Run ``python bench/bench_fanout_server.py`` (``--clients 0 1000 5000 10000``); it rewrites its section
of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from bench.bench_fanout import cpu_seconds  # noqa: E402
from hanim_tools.processes import stop_processes  # noqa: E402
from hanim_tools.mutup import protocol as P  # noqa: E402
from hanim_tools.mutup.core import SendControl, SendDatagram  # noqa: E402
from hanim_tools.mutup.server import MutupServer, ServerConfig  # noqa: E402
from hanim_tools.mutup.sources import MargSensors  # noqa: E402
from hanim_tools.adapters.serving import raise_file_limit  # noqa: E402

BIN = Path(sys.executable).parent
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
PONG = P.encode_control({"type": "pong"})


def sink(n: int) -> int:
    """Bind n UDP sockets that are never read; print their ports, hold them until stdin closes."""
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    sys.stdout.write(json.dumps([s.getsockname()[1] for s in socks]) + "\n")
    sys.stdout.flush()
    sys.stdin.read()
    return 0


class TimedSensors(MargSensors):
    """The server's MARG source, reading with the kernel's receipt time of each datagram."""

    def __init__(self) -> None:
        super().__init__()
        self.t0: int | None = None  # the receipt (ns, CLOCK_REALTIME) of the datagram being handled

    async def start(self, feed) -> None:
        await super().start(feed)
        for s in self._socks:
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)

    def _readable(self, sock, feed, pid: int, k: int) -> None:
        while True:
            try:
                data, anc, _, addr = sock.recvmsg(2048, 64)
            except (BlockingIOError, InterruptedError):
                return
            ts = None
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                    sec, nsec = struct.unpack("qq", value[:16])
                    ts = sec * 1_000_000_000 + nsec
            self.t0 = ts
            feed.sensor_datagram(pid, k, data, addr)
            self.t0 = None


def kernel_alone(ports: list[int], repeat: int = 100) -> float:
    """The median time (ms) this machine's kernel takes to take one 535-byte frame for every one of
    ``ports`` from one sendmmsg loop with nothing else running (no server, no GIL shared): the floor
    under the data plane's latency."""
    from hanim_tools.mutup.fanout import Fanout

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    sock.setblocking(False)
    fan, addrs, data = Fanout(sock), tuple(("127.0.0.1", p) for p in ports), bytes(535)
    times = []
    try:
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            fan.send(data, addrs)
            times.append(time.perf_counter_ns() - t0)
            time.sleep(0.01)
    finally:
        sock.close()
    return float(np.median(times)) / 1e6


def _plane_cpu(server) -> float:
    """CPU seconds of the data plane's process so far (0 while the frames go from the server's thread)."""
    proc = getattr(server._fanout._plane, "process", None)
    return cpu_seconds(proc.pid) if proc is not None and proc.poll() is None else 0.0


async def measure(n: int, seconds: float, port: int, base: int, plane: str = "auto") -> dict:
    sinkp = None
    if n:
        sinkp = subprocess.Popen([sys.executable, __file__, "--sink", str(n)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE)
        ports = json.loads(sinkp.stdout.readline())
    floor = kernel_alone(ports) if n else 0.0
    sensors = TimedSensors()
    cfg = ServerConfig(port=port, sensor_port=base, max_clients=n + 1, per_address=n + 1, max_pending=64,
                       pending_per_address=64, status_interval=3600.0, data_plane=plane)
    server = MutupServer(cfg, [sensors])
    await server.start()
    core = server.core
    fakes: dict[int, P.ClientConnection] = {}
    answer: set[int] = set()
    write = server._write

    def to_fake(session: int, data: bytes) -> None:
        if session not in fakes:
            write(session, data)
        elif fakes[session].state is not P.State.STREAMING:  # the handshake's last step
            fakes[session].receive(data)
        elif b'"ping"' in data:  # the client answers; the rest (panels) it would read and ignore here
            answer.add(session)

    server._write = to_fake
    lat: list[int] = []
    window = [float("inf"), 0.0]
    # The data plane's thread sends the frames: the time each was handed over for the last client, from
    # the kernel's receipt of the datagram that completed it (noted when the loop queued it).
    received: dict[int, int] = {}
    submit = server._fanout.submit

    def queued(frames, targets, performer: int = 0) -> None:
        if sensors.t0 is not None and window[0] <= time.monotonic() < window[1]:
            received[id(frames)] = sensors.t0
        submit(frames, targets, performer)

    def sent(frames, ns: int) -> None:
        t0 = received.pop(id(frames), None)
        if t0 is not None:
            lat.append(ns - t0)

    server._fanout.submit = queued
    server._fanout.on_sent = sent
    simp = None
    try:
        async def pongs() -> None:
            while True:
                await asyncio.sleep(0.1)
                now = time.monotonic()
                for session in list(answer):
                    server._run(core.receive(session, PONG, now))
                answer.clear()

        async def keep(session: int) -> None:  # what the server's session task does between reads
            while core.has(session):
                await asyncio.sleep(max(0.0, core.deadline(session) - time.monotonic()))
                server._run(core.expire(session, time.monotonic()))

        # The clients, through the core's handshake: tokens are rate-limited (1,000/s in all), so a
        # refused probe is tried again a moment later, as a client would. Each is kept (pinged, its
        # pongs answered) from the moment it streams, as the server's session task keeps a real one:
        # kept only once all 10,000 were in, the first ones had been silent past the client timeout.
        answering = [asyncio.ensure_future(pongs())]
        for k in range(n):
            conn = P.ClientConnection(name=f"sink{k}")
            addr = ("127.0.0.1", ports[k])
            session, acts = core.accept("127.0.0.1", time.monotonic())
            fakes[session] = conn
            for a in acts:
                if isinstance(a, SendControl):
                    conn.receive(a.data)
            for a in core.receive(session, conn.data_to_send(), time.monotonic()):  # hello -> welcome
                if isinstance(a, SendControl) and a.session == session:
                    conn.receive(a.data)
            while True:
                got = [a for a in core.datagram(conn.probe_datagram(), addr, time.monotonic())
                       if isinstance(a, SendDatagram)]
                if got:
                    conn.token(got[0].data)
                    break
                await asyncio.sleep(0.002)
            server._run(core.receive(session, conn.data_to_send(), time.monotonic()))  # prove -> streaming
            if conn.state is not P.State.STREAMING:
                raise RuntimeError(f"client {k} did not get to streaming ({conn.state})")
            answering.append(asyncio.ensure_future(keep(session)))
        simp = subprocess.Popen([str(BIN / "hanim-sim"), "--motion", "walk", "--loop", "--port", str(base),
                                 "--packet-size", "0", "-q"])

        await asyncio.sleep(3.0)  # the sensors live, the frames flowing
        r0, c0, p0 = time.monotonic(), resource.getrusage(resource.RUSAGE_SELF), _plane_cpu(server)
        sent0 = core.stats.datagrams_out
        window[:] = [r0, r0 + seconds]
        await asyncio.sleep(seconds)
        c1, r1, p1 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic(), _plane_cpu(server)
        in_process = server._fanout.in_process
        sent = core.stats.datagrams_out - sent0
        for t in answering:
            t.cancel()
        streaming = sum(1 for s in fakes if core.has(s))
    finally:
        stop_processes([simp])
        await server.close()
        if sinkp is not None:
            sinkp.stdin.close()
            sinkp.wait(timeout=30)
    cpu = (c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime + p1 - p0) / (r1 - r0)
    arr = np.array(lat, dtype=float) / 1e6 if lat else np.full(1, np.nan)
    return {"clients": n, "kept": streaming, "frames": len(lat), "datagrams_per_s": sent / (r1 - r0),
            "p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)),
            "max": float(np.max(arr)), "cpu": 100.0 * cpu, "floor": floor, "plane": "process" if in_process else "thread"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--sink":
        return sink(int(argv[1]))
    if argv and argv[0] == "--one":
        n, seconds, port, base, plane = int(argv[1]), float(argv[2]), int(argv[3]), int(argv[4]), argv[5]
        print(json.dumps(asyncio.run(measure(n, seconds, port, base, plane))), flush=True)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[0, 1000, 5000, 10000])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=17100)
    ap.add_argument("--sensor-port", type=int, default=18100)
    ap.add_argument("--data-plane", choices=("auto", "thread", "process"), default="auto")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    raise_file_limit(65536)
    rows = []
    for n in args.clients:
        out = subprocess.run([sys.executable, __file__, "--one", str(n), str(args.seconds), str(args.port),
                              str(args.sensor_port), args.data_plane], stdout=subprocess.PIPE, check=True, text=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    idle = next((r["cpu"] for r in rows if r["clients"] == 0), None)
    lines = ["## MUTUP fan-out, server side", "",
             f"Command: `python bench/bench_fanout_server.py --seconds {args.seconds:g} --clients "
             f"{' '.join(map(str, args.clients))}"
             f"{'' if args.data_plane == 'auto' else ' --data-plane ' + args.data_plane}` on {machine()}.",
             "One MutupServer in its own process, hanim-sim's walk at 100 Hz into its sensor ports, N clients made",
             "through the core's handshake on UDP sockets nobody reads (their pings answered in the server's",
             "process). *Latency*: the kernel's receipt of the sensor datagram that completed a frame to the",
             "return of the last sendmmsg handing that frame to the kernel for the last client. *Data plane*:",
             "who sent the frames (`--data-plane`: auto sends from a process of its own from 64 clients).",
             "*CPU*: the server process's share of one core, with its data plane's process; *per 1,000",
             "clients*: its share above the server with no client, per 1,000. *Kernel alone*: the median time",
             "one sendmmsg loop with nothing else running takes to hand one frame to the kernel for every client",
             "(the floor under the latency; on loopback the kernel also delivers each datagram to its receiver).", "",
             "| clients | data plane | kept | frames timed | datagrams/s out | kernel alone | latency p50 | latency p99 | max | CPU | CPU per 1,000 clients |",
             "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        per = (f"{(r['cpu'] - idle) * 1000 / r['clients']:.1f}%" if idle is not None and r["clients"] else "")
        lines.append(f"| {r['clients']:,} | {r['plane']} | {r['kept']:,} | {r['frames']:,} | {r['datagrams_per_s']:,.0f} | {r['floor']:.2f} ms | "
                     f"{r['p50']:.3f} ms | {r['p99']:.3f} ms | {r['max']:.2f} ms | {r['cpu']:.1f}% | {per} |")
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_fanout_server", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
