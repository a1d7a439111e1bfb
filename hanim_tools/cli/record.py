"""hanim-record: record a live session from a hanim-serve into an MCAP file (docs/recording.md)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    positive,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.network import add_secret, on_signals, secret_of
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.config import ServerConfig
from hanim_tools.recording.recorder import PartedOutput, record_frames, record_sensors
from hanim_tools.stream import server_address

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
    src.add_argument("--server", metavar="HOST[:PORT]", help="record the frames of this hanim-serve: HOST, HOST:PORT or "
                     "[IPv6]:PORT")
    src.add_argument("--sensor-port", type=int, metavar="PORT",
                     help="record the raw sensor datagrams instead, listening on the sensor ports from PORT "
                     "(as hanim-serve would; replay them into one with hanim-replay --sensor-port)")
    src.add_argument("--repair", metavar="DAMAGED.mcap",
                     help="rewrite a recording that ends early (a killed recorder, a full disk) as a complete file "
                     "(-o), every message up to where it stops being readable, for readers such as the mcap "
                     "package's that refuse a file without its end")
    p.add_argument("--layout", choices=("sensor", "frame", "compact"), default="sensor",
                   help="with --sensor-port: one port per sensor (sensor, compact) or one port for all (frame)")
    p.add_argument("--sensors", type=int, default=15, help="with --sensor-port: how many sensors (default 15)")
    p.add_argument("--sensor-bind", default="0.0.0.0", help="with --sensor-port: address to listen on")
    p.add_argument("--sensor-source", action="append", default=[], metavar="ADDR",
                   help="with --sensor-port: accept sensor datagrams from this address or network, e.g. "
                   "192.168.1.0/24 (repeatable; default loopback only)")
    p.add_argument("--port", type=int, default=7000, help="the hanim-serve's port (default 7000)")
    p.add_argument("--name", default="hanim-record", help="client name shown by the server")
    add_secret(p, "if the server asks for one")
    p.add_argument("-o", "--output", required=True, help="the recording (.mcap)")
    p.add_argument("--duration", type=positive, help="stop after this many seconds of recording; with --server counted from the first "
                   "frame (with no frame: after this long, or 10 s if that is longer)")
    p.add_argument("--split-size", type=float, metavar="MB", help="start a new file after this many MB")
    p.add_argument("--split-time", type=float, metavar="S", help="start a new file after this many seconds")
    p.add_argument("--no-reconnect", action="store_true", help="stop when the server goes away")
    p.add_argument("--status", choices=("auto", "on", "off"), default="auto",
                   help="a status line on stderr every second (auto: when stderr is a terminal)")
    add_common(p)
    return p


async def _record(args) -> int:
    host, port = server_address(args.server, args.port)
    client = MutupClient(host, port, name=args.name, secret=secret_of(args), reconnect=not args.no_reconnect)
    out = PartedOutput(args.output, max_bytes=int(args.split_size * 1e6) if args.split_size else None,
                       max_seconds=args.split_time)
    show = args.status == "on" or (args.status == "auto" and sys.stderr.isatty())

    def progress(seconds: float, frames: int, size: int, loss: float) -> None:
        sys.stderr.write(f"\rrecording {seconds:7.1f} s | {frames} frames | {size / 1e6:7.2f} MB | "
                         f"loss {loss:.2f}%   ")

    on_signals(asyncio.current_task().cancel)
    try:
        await record_frames(client, out, duration=args.duration, progress=progress if show else None)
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
    stop = asyncio.Event()
    on_signals(stop.set)
    capture = await record_sensors(args.output, stop, layout=args.layout, base_port=args.sensor_port,
                                   sensors=args.sensors, bind=args.sensor_bind, duration=args.duration,
                                   sources=tuple(args.sensor_source) or ServerConfig.sensor_sources)
    log.info("wrote %s: %d sensor datagrams%s", args.output, capture.datagrams,
             f" ({capture.rejected} from other addresses refused)" if capture.rejected else "")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-record --server HOST[:PORT] | --sensor-port PORT -o FILE.mcap [--duration S] [--split-...]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    if args.repair:
        return run_command("hanim-record", lambda: _repair(args))
    body = _record_sensors if args.sensor_port is not None else _record
    return run_command("hanim-record", lambda: asyncio.run(body(args)))


def _repair(args) -> int:
    from hanim_tools.recording.repair import repair

    n, damage = repair(args.repair, args.output)
    log.info("wrote %s: %d messages%s", args.output, n, f"; the source stops there: {damage}" if damage else
             "; the source was complete")
    return EXIT_OK
