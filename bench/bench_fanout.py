#!/usr/bin/env python3
"""Fan-out benchmark: one hanim-serve, 15 simulated sensors at 100 Hz, N clients on loopback.

The server and the sensor simulator run as their own processes (the real
command-line tools). The N clients live in this process: each does the real
handshake (the sans-I/O ClientConnection over a TCP socket), proves its UDP
socket by return routability (probe, token, prove), answers pings and probes every second;
one epoll loop receives all their frames. Measured over ``--seconds``:
frames delivered, loss (frames missing by sequence number, per client),
sensor-to-client latency (receive time minus the frame's timestamp, which is
when the server received the sensor data), and the server's CPU time as a
share of one core (from /proc).

Run ``python bench/bench_fanout.py`` (``--clients 1 20 100 1000``); it rewrites
its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools.mutup import datagrams as D  # noqa: E402
from hanim_tools.mutup import protocol as P  # noqa: E402

BIN = Path(sys.executable).parent
WARMUP = 3.0  # seconds of receiving before measuring
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # 35 on Linux
_HEAD = D._HEAD


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Client:
    def __init__(self, port: int, k: int) -> None:
        self.tcp = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.conn = P.ClientConnection(name=f"bench{k}")
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
        # Kernel receive timestamps: when each datagram reached this socket, whatever this
        # (single-threaded) harness was doing at that moment.
        self.udp.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.udp_port = 0
        self.seqs: list[int] = []
        self.lat: list[float] = []  # kernel arrival - frame timestamp, ms
        self.read_lat: list[float] = []  # harness read time - frame timestamp, ms

    def handshake(self) -> None:
        deadline = time.monotonic() + 20
        while self.conn.state is not P.State.STREAMING:
            if time.monotonic() > deadline:
                raise RuntimeError("handshake timed out")
            self.tcp.settimeout(0.2)
            try:
                data = self.tcp.recv(4096)
            except TimeoutError:
                data = None
            if data == b"":
                raise RuntimeError("server closed the connection")
            if data:
                for ev in self.conn.receive(data):
                    if isinstance(ev, P.Welcome):
                        self.udp_port = ev.udp_port
                    elif isinstance(ev, P.Refused):
                        raise RuntimeError(f"refused: {ev.code}: {ev.reason}")
            if self.conn.probe_key is not None:
                # Return routability (protocol v2): probe, take the token, prove it over TCP.
                self.udp.sendto(self.conn.probe_datagram(), ("127.0.0.1", self.udp_port))
                time.sleep(0.01)
                try:
                    while True:
                        self.conn.token(self.udp.recv(2048))
                except BlockingIOError:
                    pass
            out = self.conn.data_to_send()
            if out:
                self.tcp.sendall(out)
        self.tcp.setblocking(False)

    def service_tcp(self) -> None:
        try:
            data = self.tcp.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        if data:
            self.conn.receive(data)
            out = self.conn.data_to_send()
            if out:
                self.tcp.send(out)

    def close(self) -> None:
        self.tcp.close()
        self.udp.close()


def run(n: int, seconds: float, port: int, base: int) -> dict:
    serve = subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(port), "--sensor-port", str(base),
                              "--max-clients", str(n + 10), "--per-address", str(n + 10), "-q"])
    simp = None
    clients: list[Client] = []
    try:
        time.sleep(1.5)
        simp = subprocess.Popen([str(BIN / "hanim-sim"), "--motion", "walk", "--loop", "--port", str(base),
                                 "--packet-size", "0", "-q"])
        for k in range(n):
            c = Client(port, k)
            c.handshake()
            clients.append(c)
        time.sleep(1.0)
        ep = select.epoll()
        by_fd = {}
        for c in clients:
            ep.register(c.udp.fileno(), select.EPOLLIN)
            ep.register(c.tcp.fileno(), select.EPOLLIN)
            by_fd[c.udp.fileno()] = (c, True)
            by_fd[c.tcp.fileno()] = (c, False)
        # drain what queued during setup
        for c in clients:
            while True:
                try:
                    c.udp.recv(2048)
                except BlockingIOError:
                    break
        gc.collect()
        gc.disable()  # the harness makes no cycles; its own collections must not show up as latency
        warm_until = time.monotonic() + WARMUP
        t0 = warm_until
        end = t0 + seconds
        cpu0 = None
        # Each client probes (a keepalive) once a second, at its own phase (real clients
        # are not synchronised; a burst of 1000 at once would be a test artefact).
        phase = {id(c): time.monotonic() + (k + 0.5) / max(n, 1) for k, c in enumerate(clients)}
        next_idx = 0
        while True:
            now = time.monotonic()
            if now >= end:
                break
            recording = now >= warm_until
            if recording and cpu0 is None:
                cpu0 = cpu_seconds(serve.pid)
                t0 = now
            while True:
                c = clients[next_idx]
                if phase[id(c)] > now:
                    break
                c.udp.sendto(c.conn.probe_datagram(), ("127.0.0.1", c.udp_port))
                phase[id(c)] += 1.0
                next_idx = (next_idx + 1) % n
            for fd, _ in ep.poll(0.002):
                c, is_udp = by_fd[fd]
                if not is_udp:
                    c.service_tcp()
                    continue
                while True:
                    try:
                        data, anc, _, _ = c.udp.recvmsg(2048, 64)
                    except BlockingIOError:
                        break
                    if not recording:
                        continue  # the warm-up drains what queued while the clients were set up
                    rx = time.time_ns() // 1000
                    _, _, _, seq, _, ts, _ = _HEAD.unpack_from(data)
                    arrival = rx
                    for level, kind, value in anc:
                        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                            sec, nsec = struct.unpack("qq", value[:16])
                            arrival = sec * 1_000_000 + nsec // 1000
                    c.seqs.append(seq)
                    c.lat.append((arrival - ts) / 1000.0)
                    c.read_lat.append((rx - ts) / 1000.0)
        cpu = cpu_seconds(serve.pid) - cpu0
        elapsed = time.monotonic() - t0
        gc.enable()
        ep.close()
    finally:
        for c in clients:
            c.close()
        for p in (simp, serve):
            if p is not None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    got = sum(len(c.seqs) for c in clients)
    # Loss against what the server sent in the window, for every client (one that got nothing
    # lost everything): the window's frames are the span of sequence numbers any client saw.
    seen = [q for c in clients if c.seqs for q in (min(c.seqs), max(c.seqs))]
    expected = n * (max(seen) - min(seen) + 1) if seen else n
    lat = np.concatenate([np.array(c.lat) for c in clients if c.lat]) if got else np.zeros(1)
    read = np.concatenate([np.array(c.read_lat) for c in clients if c.read_lat]) if got else np.zeros(1)
    rate = np.mean([len(c.seqs) / elapsed for c in clients])
    return {"clients": n, "frames": got, "loss": 1 - got / max(expected, 1), "rate": rate,
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "read_p50": float(np.percentile(read, 50)), "read_p99": float(np.percentile(read, 99)),
            "cpu": 100.0 * cpu / elapsed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 20, 100, 1000])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=17000)
    ap.add_argument("--sensor-port", type=int, default=18000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))
    rows = []
    for n in args.clients:
        r = run(n, args.seconds, args.port, args.sensor_port)
        rows.append(r)
        print(f"{n:5d} clients: {r['frames']} frames, {r['rate']:.1f} frames/s each, loss {100 * r['loss']:.2f}%, "
              f"latency p50 {r['p50']:.2f} ms p99 {r['p99']:.2f} ms (read by the harness: p99 {r['read_p99']:.2f} ms), "
              f"server CPU {r['cpu']:.1f}% of a core",
              flush=True)
    lines = ["## MUTUP fan-out", "",
             f"Command: `python bench/bench_fanout.py --seconds {args.seconds:g} --clients "
             f"{' '.join(map(str, args.clients))}` on {machine()}.",
             "One hanim-serve (vqf), hanim-sim sending 15 sensors at 100 Hz (one datagram per sample), N clients",
             "in the benchmark process on loopback. Latency: the kernel's receive timestamp of the datagram at the",
             "client's socket (SO_TIMESTAMPNS) minus the frame's timestamp (the server's receipt of the sensor",
             "data); *read* latency is when this single-threaded harness got round to reading it, which adds its own",
             "queueing across 1000 sockets. Loss: frames missing by sequence number. Measured after",
             f"{WARMUP:g} s of warm-up (the backlog queued while {max(args.clients)} clients connect is drained first).", "",
             "| clients | frames delivered | frames/s per client | loss | latency p50 | latency p99 | read p50 / p99 | server CPU (one core) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['clients']} | {r['frames']:,} | {r['rate']:.1f} | {100 * r['loss']:.2f}% | {r['p50']:.2f} ms "
                     f"| {r['p99']:.2f} ms | {r['read_p50']:.2f} / {r['read_p99']:.2f} ms | {r['cpu']:.1f}% |")
    lines += ["", "Targets: 20 clients under 10% of one core; 1000 clients at 100 Hz with under 1% loss and p99",
              "latency under 10 ms on loopback."]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_fanout", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
