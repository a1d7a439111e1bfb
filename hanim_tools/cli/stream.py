"""hanim-stream: joint rotations from a hanim-serve, as ROUTE events, JSON lines or the live page."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import logging
import sys

from hanim_tools import files
from hanim_tools.adapters.nats_edge import NatsClient
from hanim_tools.adapters.vmc import VmcSink, joint_places
from hanim_tools.adapters.vrchat import DEFAULT_TRACKERS, VRCHAT_PORT, VrchatSink
from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    count,
    positive,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.network import (
    add_http,
    add_nats,
    add_secret,
    host_port,
    nats_options,
    on_signals,
    secret_of,
)
from hanim_tools.cli.view import start_viewer
from hanim_tools.errors import HanimError
from hanim_tools.mutup.client import MutupClient
from hanim_tools.stream import (
    CountdownSink,
    EventSink,
    LayoutNoticeSink,
    StatusLogSink,
    run,
    server_address,
)
from hanim_tools.viewer.sink import ViewerSink

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-stream",
        description="Receive the sensors' orientations from a hanim-serve and turn them into joint "
        "rotations for the nested skeleton the server names (c = inverse(parent) x own), as ROUTE updates.",
        epilog="Example: hanim-stream --server 127.0.0.1 --events",
    )
    p.add_argument("--server", metavar="HOST[:PORT]", help="the hanim-serve: HOST, HOST:PORT or [IPv6]:PORT")
    p.add_argument("--nats", metavar="NATS_URL", help="instead of --server: read a performer's frames straight from "
                   "NATS (nats://HOST:PORT, several comma-separated), as an origin hanim-serve --publish sends them")
    p.add_argument("--port", type=int, default=7000, help="its port when --server names none (default 7000)")
    p.add_argument("--name", default="hanim-stream", help="client name shown by the server")
    p.add_argument("--performer", default="all", metavar="NAME|all",
                   help="with a server of several performers: follow this one (repeat with commas: a,b), or all "
                   "(default); the page shows each as its own humanoid, side by side")
    add_secret(p, "if the server asks for one")
    p.add_argument("--events", action="store_true", help="write the joint updates (ROUTE events) to stdout")
    p.add_argument("--format", choices=("text", "jsonl"),
                   help="text (default): 'hanim_l_elbow set_rotation x y z angle' per changed joint; jsonl: one "
                   "object per frame (either implies --events)")
    p.add_argument("-o", "--output", help="write the events to a file instead of stdout (it appears when the "
                   "stream ends; implies --events)")
    p.add_argument("--reset", action="store_true",
                   help="pose calibration: once every sensor is live, ask for a full reset (the current pose "
                   "becomes the default pose, for every client of the server); the server takes it after its "
                   "countdown (hanim-serve --reset-delay, default 3 s)")
    p.add_argument("--count", type=count, help="stop after this many frames")
    p.add_argument("--duration", type=positive, help="stop after this many seconds")
    p.add_argument("--no-reconnect", action="store_true", help="exit when the server goes away")
    p.add_argument("--multicast", action="store_true",
                   help="also receive the frames the server multicasts (if it offers a group)")
    p.add_argument("--view", action="store_true",
                   help="show the avatar in a web page: start a local HTTP and WebSocket server and print its URL")
    p.add_argument("--vmc", metavar="HOST:PORT", type=host_port,
                   help="send the pose as VMC (OSC over UDP) to a VMC receiver: VSeeFace, Warudo, VNyan, VMC4B "
                   "(their default port is 39539)")
    p.add_argument("--vmc-rest", choices=("tpose", "model"), default="tpose",
                   help="tpose: rotations relative to a T-pose, as VRM avatars expect (default); model: relative "
                   "to the humanoid's own default pose")
    p.add_argument("--vrchat", metavar="HOST[:PORT]", type=_vrchat_address,
                   help="send the body as VRChat's OSC trackers (/tracking/trackers/1..8, and the head for "
                   "alignment) to VRChat, which listens on port 9000 (docs/interop.md)")
    p.add_argument("--vrchat-trackers", default=",".join(DEFAULT_TRACKERS), metavar="LIST",
                   help="which trackers: hip, chest, feet, knees, elbows, or left_foot, right_knee, ... "
                   f"(default {','.join(DEFAULT_TRACKERS)}; fewer often work better)")
    p.add_argument("--vrchat-height", type=positive, metavar="M",
                   help="the wearer's height in metres: the trackers' places are scaled from the body's to it")
    p.add_argument("--x3d", metavar="FILE", help="with --view: the humanoid to show; with --vmc: the humanoid whose "
                   "joint places give the bone positions (.x3d, or .wrl converted on the fly; default the bundled "
                   "Andy)")
    add_http(p, "with --view: ")
    add_nats(p)
    add_common(p)
    return p


async def _stream(args) -> int:
    performers = None if args.performer == "all" else [p for p in args.performer.split(",") if p]
    if args.nats:
        if performers is not None and len(performers) > 1:
            raise HanimError("--nats reads one performer (--performer NAME)")
        client = NatsClient(nats_options(args, args.nats, args.name), performers[0] if performers else "default")
        await client.start()
    else:
        host, port = server_address(args.server, args.port)
        client = MutupClient(host, port, name=args.name, secret=secret_of(args), reconnect=not args.no_reconnect,
                             multicast=args.multicast, performers=performers)
    sinks: list = [CountdownSink(sys.stderr), LayoutNoticeSink()]
    with contextlib.ExitStack() as stack:
        if args.events:
            out = sys.stdout
            if args.output:
                out = io.TextIOWrapper(stack.enter_context(files.atomic_writer(args.output)), encoding="utf-8")
                stack.callback(out.detach)
            sinks.append(EventSink(out, args.format or "text"))
        else:
            sinks.append(StatusLogSink(lambda: client.receiver))
        if args.vmc:
            sinks.append(VmcSink(*args.vmc, joint_places(files.shown_humanoid(args.x3d)[0]), args.vmc_rest, performers))
        if args.vrchat:
            try:
                trackers = [t.strip() for t in args.vrchat_trackers.split(",") if t.strip()]
                sinks.append(VrchatSink(*args.vrchat, trackers=trackers, height=args.vrchat_height,
                                        follows=performers))
            except ValueError as exc:
                raise HanimError(f"--vrchat-trackers: {exc}") from None
        if args.view:
            sinks.append(ViewerSink(await start_viewer(args.x3d, "stream", args), client))
        on_signals(asyncio.current_task().cancel)
        try:
            await run(client, sinks, reset=args.reset, count=args.count, duration=args.duration)
        except asyncio.CancelledError:
            pass
    return EXIT_OK


def _vrchat_address(text: str) -> tuple[str, int]:
    """HOST or HOST:PORT (VRChat's port, 9000, by default)."""
    bracketed = text.startswith("[")
    if (bracketed and "]:" in text) or (not bracketed and text.count(":") == 1):
        return host_port(text)
    return text.strip("[]"), VRCHAT_PORT


def main(argv: list[str] | None = None) -> int:
    """hanim-stream --server HOST [--port P] [--events] [--format text|jsonl] [--reset]."""
    args = parser().parse_args(argv)
    args.events = args.events or args.format is not None or args.output is not None
    setup_logging(verbosity(args, 0 if args.events else 1))
    if bool(args.server) == bool(args.nats):
        print("hanim-stream: error: give --server HOST or --nats URL (one of them)", file=sys.stderr)
        return 2
    if args.x3d and not (args.view or args.vmc):
        print("hanim-stream: error: --x3d goes with --view or --vmc", file=sys.stderr)
        return 2
    return run_command("hanim-stream", lambda: asyncio.run(_stream(args)))


