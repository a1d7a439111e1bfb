"""hanim-record: record a live session from a hanim-serve into an MCAP file (docs/recording.md)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import socket
import sys
import time
from pathlib import Path

from hanim_tools.cli.common import EXIT_OK, add_common, add_secret, on_signals, run_command, secret_of, setup_logging, verbosity

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-record",
        description="Record a live session as a client of a hanim-serve: the welcome's skeleton and sensor "
        "layout, every frame (sensor orientations with their status) and every reset, into one MCAP file "
        "(readable in Foxglove and by the mcap tools; see docs/recording.md).",
        epilog="Example: hanim-record --server 127.0.0.1 -o session.mcap --duration 60",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--server", help="record the frames of this hanim-serve, HOST or HOST:PORT")
    src.add_argument("--sensor-port", type=int, metavar="PORT",
                     help="record the raw sensor datagrams instead, listening on the sensor ports from PORT "
                     "(as hanim-serve would; replay them into one with hanim-replay --sensor-port)")
    p.add_argument("--layout", choices=("sensor", "frame", "compact"), default="sensor",
                   help="with --sensor-port: one port per sensor (sensor, compact) or one port for all (frame)")
    p.add_argument("--sensors", type=int, default=15, help="with --sensor-port: how many sensors (default 15)")
    p.add_argument("--sensor-bind", default="0.0.0.0", help="with --sensor-port: address to listen on")
    p.add_argument("--sensor-source", action="append", default=[], metavar="ADDR",
                   help="with --sensor-port: accept sensor datagrams from this address (repeatable; default "
                   "loopback only)")
    p.add_argument("--port", type=int, default=7000, help="the hanim-serve's port (default 7000)")
    p.add_argument("--name", default="hanim-record", help="client name shown by the server")
    add_secret(p, "if the server asks for one")
    p.add_argument("-o", "--output", required=True, help="the recording (.mcap)")
    p.add_argument("--duration", type=float, help="stop after this many seconds of recording")
    p.add_argument("--split-size", type=float, metavar="MB", help="start a new file after this many MB")
    p.add_argument("--split-time", type=float, metavar="S", help="start a new file after this many seconds")
    p.add_argument("--no-reconnect", action="store_true", help="stop when the server goes away")
    p.add_argument("--status", choices=("auto", "on", "off"), default="auto",
                   help="a status line on stderr every second (auto: when stderr is a terminal)")
    add_common(p)
    return p


def _part(path: Path, k: int, split: bool) -> Path:
    return path if not split else path.with_name(f"{path.stem}-{k:03d}{path.suffix or '.mcap'}")


class _Output:
    """The current MCAP file, split by size or time; each part starts with the layout."""

    def __init__(self, args) -> None:
        self.path = Path(args.output)
        self.split = bool(args.split_size or args.split_time)
        self.max_bytes = int(args.split_size * 1e6) if args.split_size else None
        self.max_s = args.split_time
        self.k = 0
        self.file = None
        self.rec = None
        self.opened = 0.0
        self.parts: list[Path] = []
        self.total_bytes = 0

    def open(self, layout) -> None:
        from hanim_tools.recording.mcap_io import FrameRecorder

        self.close()
        self.k += 1
        part = _part(self.path, self.k, self.split)
        try:
            self.file = open(part, "wb")
        except OSError as exc:
            from hanim_tools.errors import HanimError

            raise HanimError(f"{part}: cannot write: {exc.strerror}") from exc
        self.rec = FrameRecorder(self.file)
        self.parts.append(part)
        self.opened = time.monotonic()
        if layout is not None:
            self.rec.write_layout(layout)

    def size(self) -> int:
        return self.file.tell() if self.file is not None else 0

    def due(self) -> bool:
        return self.split and ((self.max_bytes is not None and self.size() >= self.max_bytes)
                               or (self.max_s is not None and time.monotonic() - self.opened >= self.max_s))

    def flush(self) -> None:
        if self.file is not None:
            self.file.flush()

    def close(self) -> None:
        if self.rec is not None:
            self.rec.finish()
            self.total_bytes += self.size()
            self.file.close()
            self.rec = self.file = None


async def _record(args) -> int:
    from hanim_tools.mutup.client import MutupClient

    host, _, port = args.server.partition(":")
    client = MutupClient(host, int(port) if port else args.port, name=args.name, secret=secret_of(args),
                         reconnect=not args.no_reconnect)
    out = _Output(args)
    show = args.status == "on" or (args.status == "auto" and sys.stderr.isatty())
    start = None
    last = time.monotonic()
    layout = None
    on_signals(asyncio.current_task().cancel)
    try:
        async for f in client.frames():
            now = time.monotonic()
            if client.layout is not None and client.layout != layout:
                layout = client.layout
                if out.rec is None:
                    out.open(layout)
                else:
                    out.rec.write_layout(layout)
            if start is None:
                start = now
            for r in client.take_resets():
                out.rec.write_reset(r.seq, r.by, r.kind, performer=r.performer)
            out.rec.write_frame(f.raw, f.timestamp_us)  # the datagram as the server sent it
            if now - last >= 0.5:
                out.flush()  # what a SIGKILL may lose: the chunk being filled and half a second
                if show:
                    r = client.receiver
                    seen = r.received + r.gaps
                    loss = 100.0 * r.gaps / seen if seen else 0.0
                    sys.stderr.write(f"\rrecording {now - start:7.1f} s | {out.rec.frames} frames | "
                                     f"{(out.total_bytes + out.size()) / 1e6:7.2f} MB | loss {loss:.2f}%   ")
                last = now
            if out.due():
                out.open(layout)
            if args.duration and now - start >= args.duration:
                break
    except asyncio.CancelledError:
        pass
    finally:
        await client.close()
        out.close()
        if show:
            sys.stderr.write("\n")
    if not out.parts:
        log.warning("no frames arrived; nothing was recorded")
    for p in out.parts:
        log.info("wrote %s", p)
    return EXIT_OK


async def _record_sensors(args) -> int:
    """Every datagram that reaches the sensor ports, with its arrival time (raw recording)."""
    from hanim_tools.errors import HanimError
    from hanim_tools.mutup.server import _udp_socket
    from hanim_tools.recording.mcap_io import SensorRecorder

    ports = args.sensors if args.layout in ("sensor", "compact") else 1
    sources = set(args.sensor_source) or {"127.0.0.1", "::1"}
    try:
        f = open(args.output, "wb")
    except OSError as exc:
        raise HanimError(f"{args.output}: cannot write: {exc.strerror}") from exc
    rec = SensorRecorder(f, {"layout": args.layout, "ports": ports, "base_port": args.sensor_port,
                             "sensors": args.sensors, "rate": 100.0})
    loop = asyncio.get_running_loop()
    socks = []
    rejected = 0

    def readable(sock, k: int) -> None:
        nonlocal rejected
        for _ in range(64):
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if addr[0] not in sources:
                rejected += 1
                continue
            rec.write(k, data)

    try:
        for k in range(ports):
            sock = _udp_socket(args.sensor_bind, args.sensor_port + k, socket.SO_RCVBUF, 1 << 20)
            socks.append(sock)
            loop.add_reader(sock.fileno(), readable, sock, k)
    except OSError as exc:
        for sock in socks:
            sock.close()
        f.close()
        raise HanimError(f"cannot listen on the sensor ports: {exc.strerror or exc}") from exc
    stop = asyncio.Event()
    on_signals(stop.set)
    start = time.monotonic()
    try:
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), 0.5)
            except asyncio.TimeoutError:
                pass
            f.flush()
            if args.duration and time.monotonic() - start >= args.duration:
                break
    finally:
        for sock in socks:
            loop.remove_reader(sock.fileno())
            sock.close()
        rec.finish()
        f.close()
    log.info("wrote %s: %d sensor datagrams%s", args.output, rec.datagrams,
             f" ({rejected} from other addresses refused)" if rejected else "")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-record --server HOST[:PORT] | --sensor-port PORT -o FILE.mcap [--duration S] [--split-...]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    body = _record_sensors if args.sensor_port is not None else _record
    return run_command("hanim-record", lambda: asyncio.run(body(args)))
