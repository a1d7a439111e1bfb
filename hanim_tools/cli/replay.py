"""hanim-replay: play a frame recording back as a hanim-serve, so clients and the viewer work on it."""

from __future__ import annotations

import argparse
import asyncio
import logging

from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    positive,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.adapters import serving
from hanim_tools.cli.network import add_secret, on_signals, secret_of, signalled
from hanim_tools.mutup.config import ServerConfig
from hanim_tools.recording.load import served_recording
from hanim_tools.recording.mcap_io import read_sensors
from hanim_tools.recording.replay import replay_server, send_sensor_datagrams, shown_name

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-replay",
        description="Play a frame recording (hanim-record's .mcap) back as a server: MUTUP clients "
        "(hanim-stream, the viewer, another hanim-record) get its frames and resets at the pace they were "
        "recorded, as from a live hanim-serve, with no sensors at all. Captured motion (.bvh, retargeted onto "
        "Andy), an IMU log (an x-io folder, the generic .csv) or hanim-sim's truth (.npz) is served the same way.",
        epilog="Examples: hanim-replay session.mcap --port 7001 --loop; hanim-replay walk.bvh --port 7001",
    )
    p.add_argument("input", help="a recording (.mcap): of frames (served to clients) or of raw sensor "
                   "datagrams (sent to a hanim-serve's sensor ports: --sensor-port); or motion to serve as frames: "
                   ".bvh, an IMU log, .npz")
    p.add_argument("--host", "--to", dest="to", default="127.0.0.1",
                   help="raw recordings: the host of the hanim-serve to send to (default 127.0.0.1; --to is the "
                   "older name)")
    p.add_argument("--sensor-port", type=int, default=8000,
                   help="raw recordings: its first sensor port (default 8000)")
    p.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=7000, help="TCP control and UDP data port (default 7000)")
    p.add_argument("--speed", type=positive, default=1.0, help="playback speed (default 1: real time)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--start", type=float, help="from this many seconds into the recording")
    p.add_argument("--end", type=float, help="up to this many seconds into the recording")
    p.add_argument("--max-clients", type=int, default=64, help="most clients at once (default 64)")
    add_secret(p, "that clients must prove")
    add_common(p)
    return p


async def _replay_sensors(args) -> int:
    """Send a raw recording's datagrams to a hanim-serve's sensor ports at their recorded pace."""
    stop = asyncio.Event()
    on_signals(stop.set)
    sent, errors = await send_sensor_datagrams(read_sensors(args.input), args.to, args.sensor_port, speed=args.speed,
                                               start=args.start, end=args.end, loop=args.loop, stop=stop)
    log.info("sent %d sensor datagrams to %s:%d%s", sent, args.to, args.sensor_port,
             f" ({errors} could not be sent)" if errors else "")
    return EXIT_OK


async def _replay(args) -> int:
    rec = await asyncio.to_thread(served_recording, args.input)
    if rec is None:
        return await _replay_sensors(args)
    base = ServerConfig(bind=args.bind, port=args.port, max_clients=args.max_clients, secret=secret_of(args))
    cfg, source = replay_server(rec, base, shown_name(args.input), speed=args.speed, start=args.start, end=args.end,
                                loop=args.loop)
    log.info("replaying %s: %d frames, %.1f s%s", args.input, len(source.frames), source.duration,
             ", looping" if args.loop else "")
    await serving.serve(cfg, [source], signalled(), done=source.done)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-replay FILE.mcap [--port 7000] [--speed X] [--loop] [--start S] [--end S]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    return run_command("hanim-replay", lambda: asyncio.run(_replay(args)))
