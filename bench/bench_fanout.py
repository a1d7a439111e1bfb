#!/usr/bin/env python3
"""Fan-out benchmark: one hanim-serve, 15 simulated sensors at 100 Hz, N clients on loopback.

The server and the sensor simulator run as their own processes (the real
command-line tools), and so do the clients: ``--workers`` processes (the
benchmark's own, ``--worker`` mode) hold N/W clients each. Each client does the
real handshake (the sans-I/O ClientConnection over a TCP socket), proves its
UDP socket by return routability (probe, token, prove), answers pings and
probes every second, from the moment it is connected, so the server never
drops a client while the others are still being set up. Measured over
``--seconds`` after a warm-up, in the same wall-clock window in every worker:

* frames delivered, against what the server sent in the window (the span of
  frame sequence numbers any client saw), for every client: a client that got
  nothing lost everything;
* sensor-to-client latency: the kernel's receive timestamp at the client's
  socket (SO_TIMESTAMPNS) minus the frame's timestamp (when the server got the
  sensor data);
* CPU time of each process, as a share of one core (from /proc).

Run ``python bench/bench_fanout.py`` (``--clients 1 20 100 1000``); it rewrites
its section of docs/benchmarks.md. ``--load N`` runs N busy processes beside it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools.processes import stop_processes  # noqa: E402
from hanim_tools.mutup import datagrams as D  # noqa: E402
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P  # noqa: E402
from hanim_tools.adapters.serving import raise_file_limit  # noqa: E402

BIN = Path(sys.executable).parent
WARMUP = 2.0  # seconds of receiving, once every client is connected, before measuring
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # 35 on Linux
_HEAD = D._HEAD


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and of its live descendants (a server's data plane runs
    in a process of its own from 64 clients: it is the server's CPU too)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    total = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
        children = {int(c) for t in tasks for c in (t / "children").read_text().split()}
    except OSError:
        return total
    for child in children:
        try:
            total += cpu_seconds(child)
        except OSError:  # it ended between the listing and the reading
            pass
    return total


class Client:
    def __init__(self, port: int, k: int) -> None:
        self.tcp = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.conn = P.ClientConnection(name=f"bench{k}")
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
        self.udp.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.udp_port = 0
        self.next_probe = 0.0
        self.count = 0
        self.first = self.last = -1

    def handshake(self) -> None:
        deadline = time.monotonic() + 20
        while self.conn.state is not P.State.STREAMING:
            if time.monotonic() > deadline:
                raise RuntimeError("handshake timed out")
            self.tcp.settimeout(0.05)
            try:
                data = self.tcp.recv(4096)
            except TimeoutError:
                data = None
            if data == b"":
                raise RuntimeError("server closed the connection")
            if data:
                for ev in self.conn.receive(data):
                    if isinstance(ev, E.Welcome):
                        self.udp_port = ev.udp_port
                    elif isinstance(ev, E.Refused):
                        raise RuntimeError(f"refused: {ev.code}: {ev.reason}")
            if self.conn.probe_key is not None and self.conn.state is P.State.WELCOMED:
                self.udp.sendto(self.conn.probe_datagram(), ("127.0.0.1", self.udp_port))
                time.sleep(0.005)
                try:
                    while True:
                        self.conn.token(self.udp.recv(2048))
                except BlockingIOError:
                    pass
            out = self.conn.data_to_send()
            if out:
                self.tcp.sendall(out)
        self.tcp.setblocking(False)

    def read_control(self) -> None:
        """Answer what came on the control link (pings)."""
        try:
            data = self.tcp.recv(4096)
            if data:
                self.conn.receive(data)
        except (BlockingIOError, InterruptedError):
            pass
        out = self.conn.data_to_send()
        if out:
            self.tcp.send(out)

    def service(self, now: float) -> None:
        """Answer pings and probe once a second: what keeps a real client's slot."""
        self.read_control()
        if now >= self.next_probe:
            self.udp.sendto(self.conn.probe_datagram(), ("127.0.0.1", self.udp_port))
            self.next_probe = now + 1.0
        out = self.conn.data_to_send()
        if out:
            self.tcp.send(out)


def worker(port: int, first: int, count: int, out: str) -> int:
    """Connect ``count`` clients, say 'ready', read the window (start end, wall clock) from stdin,
    receive until it ends, and save counts and latencies to ``out`` (.npz)."""
    clients: list[Client] = []
    for k in range(first, first + count):
        c = Client(port, k)
        c.handshake()
        c.next_probe = time.monotonic() + (k % 100) / 100.0  # not all in one burst
        clients.append(c)
        now = time.monotonic()
        for other in clients:  # keep the ones connected so far alive while the rest connect
            other.service(now)
            drain(other)
    print("ready", flush=True)
    ep = select.epoll()
    by_fd = {}
    for c in clients:
        ep.register(c.udp.fileno(), select.EPOLLIN)
        ep.register(c.tcp.fileno(), select.EPOLLIN)
        by_fd[c.udp.fileno()] = c
        by_fd[c.tcp.fileno()] = c
    window: list[float] = []
    os.set_blocking(sys.stdin.fileno(), False)
    buf = b""
    lat: list[float] = []
    gc.collect()
    gc.disable()
    while True:
        now_wall = time.time()
        if not window:
            try:
                buf += os.read(sys.stdin.fileno(), 100) or b""
            except BlockingIOError:
                pass
            if b"\n" in buf:
                window = [float(v) for v in buf.split()[:2]]
        elif now_wall >= window[1]:
            break
        now = time.monotonic()
        for c in clients:
            if now >= c.next_probe:
                c.udp.sendto(c.conn.probe_datagram(), ("127.0.0.1", c.udp_port))
                c.next_probe = now + 1.0
        for fd, _ in ep.poll(0.005):
            c = by_fd[fd]
            if fd == c.tcp.fileno():
                c.read_control()
                continue
            while True:
                try:
                    data, anc, _, _ = c.udp.recvmsg(2048, 64)
                except BlockingIOError:
                    break
                if data[:4] != D.FRAME_MAGIC:
                    continue
                _, _, _, seq, _, ts, _ = _HEAD.unpack_from(data)
                arrival = time.time_ns() // 1000
                for level, kind, value in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                        sec, nsec = struct.unpack("qq", value[:16])
                        arrival = sec * 1_000_000 + nsec // 1000
                if not window or not window[0] * 1e6 <= arrival < window[1] * 1e6:
                    continue
                c.count += 1
                c.first = seq if c.first < 0 else c.first
                c.last = seq
                lat.append((arrival - ts) / 1000.0)
    np.savez(out, counts=np.array([c.count for c in clients]), first=np.array([c.first for c in clients]),
             last=np.array([c.last for c in clients]), lat=np.array(lat))
    for c in clients:
        c.tcp.close()
        c.udp.close()
    return 0


def drain(c: Client) -> None:
    try:
        while True:
            c.udp.recv(2048)
    except BlockingIOError:
        pass


def run(n: int, seconds: float, port: int, base: int, workers: int, tmp: Path) -> dict:
    serve = subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(port), "--sensor-port", str(base),
                              "--max-clients", str(n + 10), "--per-address", str(n + 10), "-q"])
    simp = None
    procs: list[subprocess.Popen] = []
    try:
        time.sleep(1.5)
        simp = subprocess.Popen([str(BIN / "hanim-sim"), "--motion", "walk", "--loop", "--port", str(base),
                                 "--packet-size", "0", "-q"])
        w = max(1, min(workers, n))
        shares = [n // w + (1 if k < n % w else 0) for k in range(w)]
        starts = np.cumsum([0, *shares[:-1]])
        outs = [tmp / f"worker{k}.npz" for k in range(w)]
        for k in range(w):
            procs.append(subprocess.Popen([sys.executable, __file__, "--worker", str(port), str(starts[k]),
                                           str(shares[k]), str(outs[k])], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE))
        for p in procs:
            line = p.stdout.readline()
            if line.strip() != b"ready":
                raise RuntimeError(f"a worker failed to connect its clients (exit {p.wait()})")
        t0 = time.time() + WARMUP
        t1 = t0 + seconds
        for p in procs:
            p.stdin.write(f"{t0} {t1}\n".encode())
            p.stdin.flush()
        time.sleep(max(0.0, t0 - time.time()))
        cpu0 = {name: cpu_seconds(p.pid) for name, p in [("server", serve), ("sim", simp)] +
                [(f"worker{k}", p) for k, p in enumerate(procs)]}
        time.sleep(max(0.0, t1 - time.time()))
        cpu = {name: 100.0 * (cpu_seconds(p.pid) - cpu0[name]) / seconds for name, p in
               [("server", serve), ("sim", simp)] + [(f"worker{k}", p) for k, p in enumerate(procs)]}
        for p in procs:
            if p.wait(timeout=60):
                raise RuntimeError("a worker failed")
    finally:
        stop_processes([*procs, simp, serve])
    data = [np.load(o) for o in outs]
    counts = np.concatenate([d["counts"] for d in data])
    firsts = np.concatenate([d["first"] for d in data])
    lasts = np.concatenate([d["last"] for d in data])
    lat = np.concatenate([d["lat"] for d in data])
    got = int(counts.sum())
    seen = counts > 0
    sent = int(lasts[seen].max() - firsts[seen].min() + 1) if seen.any() else 0
    expected = n * max(sent, 1)
    lat = lat if len(lat) else np.full(1, np.nan)
    return {"clients": n, "workers": w, "delivered": got, "expected": expected, "loss": 1 - got / expected,
            "sent_rate": sent / seconds, "starved": int((~seen).sum()),
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "cpu": cpu}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--worker":
        port, first, count, out = argv[1:5]
        return worker(int(port), int(first), int(count), out)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 20, 100, 1000])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=4, help="client processes (default 4)")
    ap.add_argument("--load", type=int, default=0, help="busy processes to run beside it (default 0)")
    ap.add_argument("--port", type=int, default=17000)
    ap.add_argument("--sensor-port", type=int, default=18000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    raise_file_limit(65536)
    import tempfile

    load = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.load)]
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for n in args.clients:
                r = run(n, args.seconds, args.port, args.sensor_port, args.workers, Path(tmp))
                rows.append(r)
                print(json.dumps(r), flush=True)
    finally:
        for p in load:
            p.kill()
            p.wait()
    lines = ["## MUTUP fan-out" + (f", with {args.load} busy process(es) beside it" if args.load else ""), "",
             f"Command: `python bench/bench_fanout.py --seconds {args.seconds:g} --workers {args.workers} "
             f"--load {args.load} --clients {' '.join(map(str, args.clients))}` on {machine()}.",
             "One hanim-serve (vqf), hanim-sim sending 15 sensors at 100 Hz (one datagram per sample), N clients",
             f"in {args.workers} client processes on loopback, {args.load} busy process(es) beside them. *Delivered / "
             "expected*: frames received in the window against what the server sent in it (the span of sequence",
             "numbers seen) times the number of clients, so clients that got nothing count in full; *starved*:",
             "clients that got nothing. Latency: the kernel's receive timestamp at the client socket minus the",
             "frame's timestamp (the server's receipt of the sensor data). CPU: share of one core per process.", "",
             "| clients | delivered / expected | loss | starved | server frames/s | latency p50 | latency p99 "
             "| CPU: server | sim | clients (all workers) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        clients_cpu = sum(v for k, v in r["cpu"].items() if k.startswith("worker"))
        lines.append(f"| {r['clients']} | {r['delivered']:,} / {r['expected']:,} | {100 * r['loss']:.2f}% | "
                     f"{r['starved']} | {r['sent_rate']:.1f} | {r['p50']:.2f} ms | {r['p99']:.2f} ms | "
                     f"{r['cpu']['server']:.1f}% | {r['cpu']['sim']:.1f}% | {clients_cpu:.1f}% |")
    lines += ["", "Targets: 20 clients under 10% of one core; 1000 clients at 100 Hz with under 1% loss and p99",
              "latency under 10 ms on loopback."]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_fanout" if not args.load else "bench_fanout_load", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
