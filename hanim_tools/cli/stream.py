"""hanim-stream: joint rotations from a hanim-serve, as ROUTE events, JSON lines or the live page."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import logging
import sys
import time

from hanim_tools.errors import HanimError
from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    add_http,
    add_nats,
    add_secret,
    host_port,
    nats_options,
    on_signals,
    run_command,
    secret_of,
    setup_logging,
    verbosity,
)

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-stream",
        description="Receive the sensors' orientations from a hanim-serve and turn them into joint "
        "rotations for the nested skeleton the server names (c = inverse(parent) x own), as ROUTE updates.",
        epilog="Example: hanim-stream --server 127.0.0.1 --events",
    )
    p.add_argument("--server", help="host of the hanim-serve")
    p.add_argument("--nats", metavar="NATS_URL", help="instead of --server: read a performer's frames straight from "
                   "NATS (nats://HOST:PORT, several comma-separated), as an origin hanim-serve --publish sends them")
    p.add_argument("--port", type=int, default=7000, help="its port (default 7000)")
    p.add_argument("--name", default="hanim-stream", help="client name shown by the server")
    p.add_argument("--performer", default="all", metavar="NAME|all",
                   help="with a server of several performers: follow this one (repeat with commas: a,b), or all "
                   "(default); the page shows each as its own humanoid, side by side")
    add_secret(p, "if the server asks for one")
    p.add_argument("--events", action="store_true", help="write the joint updates (ROUTE events) to stdout")
    p.add_argument("--format", choices=("text", "jsonl"), default="text",
                   help="text: 'hanim_l_elbow set_rotation x y z angle' per changed joint; jsonl: one object per frame")
    p.add_argument("-o", "--output", help="write the events to a file instead of stdout (it appears when the "
                   "stream ends)")
    p.add_argument("--reset", action="store_true",
                   help="pose calibration: once every sensor is live, ask for a full reset (the current pose "
                   "becomes the default pose, for every client of the server); the server takes it after its "
                   "countdown (hanim-serve --reset-delay, default 3 s)")
    p.add_argument("--count", type=int, help="stop after this many frames")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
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
    p.add_argument("--x3d", metavar="FILE", help="with --view: the humanoid to show; with --vmc: the humanoid whose "
                   "joint places give the bone positions (.x3d, or .wrl converted on the fly; default the bundled "
                   "Andy)")
    add_http(p, "with --view: ")
    add_nats(p)
    add_common(p)
    return p


async def _watch_upstream(client, viewer, where: str) -> None:
    """Say (log, and the page) whether the hanim-serve is there and whether its own source is (an edge's
    NATS), as it changes."""
    state = None
    while True:
        up = getattr(client, "upstream", None) or {"upstream": "connected", "reason": ""}
        if not client.connected.is_set():
            now, reason = "down", f"no connection to the hanim-serve at {where}"
        elif up["upstream"] != "connected":
            now, reason = "down", f"the hanim-serve at {where} has lost its source: {up['reason']}"
        else:
            now, reason = "connected", ""
        if (now, reason) != state:
            if state is not None and (up["upstream"] != "connected" or state[1].startswith("the hanim-serve")):
                # the server's own source gone, or back (the client itself logs its own connection)
                (log.warning if now != "connected" else log.info)("%s", reason or f"streaming from {where} again")
            state = (now, reason)
            if viewer is not None:
                viewer.set_upstream(now, reason)
        await asyncio.sleep(0.2)


async def _stream(args) -> int:
    from hanim_tools import files
    from hanim_tools.mutup.client import MutupClient

    performers = None if args.performer == "all" else [p for p in args.performer.split(",") if p]
    if args.nats:
        from hanim_tools.adapters.natsbus import NatsClient

        if performers is not None and len(performers) > 1:
            raise HanimError("--nats reads one performer (--performer NAME)")
        client = NatsClient(nats_options(args, args.nats, args.name), performers[0] if performers else "default")
        await client.start()
        where = args.nats
    else:
        client = None
        where = f"{args.server}:{args.port}"
    client = client or MutupClient(args.server, args.port, name=args.name, secret=secret_of(args),
                         reconnect=not args.no_reconnect, multicast=args.multicast, performers=performers)
    with contextlib.ExitStack() as stack:
        writer = None
        if args.events:
            out = sys.stdout
            if args.output:
                out = io.TextIOWrapper(stack.enter_context(files.atomic_writer(args.output)), encoding="utf-8")
                stack.callback(out.detach)
            writer = out
        return await _run(args, client, writer, where)


async def _run(args, client, out, where: str) -> int:
    from hanim_tools.mutup.events import PERFORMER_NAME
    from hanim_tools.stream import EventWriter, stream
    from hanim_tools.viewer.server import frame_message
    from hanim_tools.cli.view import start_viewer

    viewer = None
    if args.view:
        async def on_page(msg: dict) -> None:
            if msg.get("type") == "reset":
                who = msg.get("performer", "")
                await client.request_reset(msg.get("kind", "full") if msg.get("kind") in ("full", "yaw",
                                                                                          "mounting") else "full",
                                           who if isinstance(who, str) and PERFORMER_NAME.match(who) else "")
            elif msg.get("type") == "assign" and isinstance(msg.get("tracker"), str) \
                    and isinstance(msg.get("joint"), str) and len(msg["tracker"]) <= 64 and len(msg["joint"]) <= 64:
                await client.request_assign(msg["tracker"], msg["joint"])

        viewer = await start_viewer(args.x3d, "stream", args, on_message=on_page)

    watcher = asyncio.ensure_future(_watch_upstream(client, viewer, where))
    vmc = None
    panel = None
    writers: dict = {}
    performers_seen = None
    vmc_performer = 0  # VMC carries one avatar: the first performer followed
    start = time.monotonic()
    count = 0
    last_report = start
    names = None
    on_signals(asyncio.current_task().cancel)
    try:
        async for f in stream(client, reset=args.reset):
            count += 1
            layout = client.layout
            if layout is not None and (layout.names, layout.performers) != (names, performers_seen):
                names, performers_seen = layout.names, layout.performers
                multi = len(layout.performers) > 1
                writers = {} if out is None else {
                    p["id"]: EventWriter(out, args.format, list(names), p["name"] if multi else "")
                    for p in layout.performers}
                if layout.extra.get("calibrated") is False:
                    log.warning("the hanim-serve runs on nominal sensor calibration: orientations may drift "
                                "or be off (start it with --calibration FILE)")
                if args.vmc:
                    if vmc is not None:
                        vmc.close()
                    vmc = _vmc_sender(args, names, layout.parents)
                    vmc_performer = layout.performers[0]["id"] if client.performers is None else (
                        layout.performer_id(client.performers[0]) or 0)
                if viewer is not None:
                    viewer.config["frame_joints"] = list(names)
                    viewer.config["performers"] = layout.performers
                    viewer.config["sensor_calibration"] = ("nominal" if layout.extra.get("calibrated") is False
                                                           else "file")
                    viewer.broadcast({"type": "hello", **viewer.config})
            writer = writers.get(f.performer)
            if writer is not None:
                writer.write(f)
            for p in client.take_pending():
                _say_pending(p, viewer)
            if viewer is not None and client.panel is not panel:
                panel = client.panel
                viewer.config["sensors"] = list(panel.rows) if panel is not None else []
                viewer.broadcast({"type": "sensors", "rows": viewer.config["sensors"]})
            for r in f.resets:
                log.info("%s reset by %s taken at frame %d", r.kind, r.by or "?", f.seq)
                if viewer is not None:
                    viewer.broadcast({"type": "reset_done", "kind": r.kind, "by": r.by, "seq": f.seq,
                                      "time": time.strftime("%H:%M:%S")})
            if vmc is not None and f.performer == vmc_performer:
                vmc.send(f.world, f.timestamp_us, f.calibrated)
            if viewer is not None:
                viewer.broadcast(frame_message(f))
            now = time.monotonic()
            if out is None and now - last_report >= 5.0:
                r = client.receiver
                log.info("frames %d | gaps %d | old %d | bad %d | stale %s | %s", r.received, r.gaps, r.old, r.bad,
                         ",".join(names[k] for k in f.stale) or "none",
                         "calibrated" if f.calibrated else "uncalibrated")
                last_report = now
            if (args.count and count >= args.count) or (args.duration and now - start >= args.duration):
                break
    except asyncio.CancelledError:
        pass
    finally:
        if vmc is not None:
            log.info("VMC: %d bundles sent to %s:%d, %d send errors", vmc.sent, *args.vmc, vmc.errors)
            vmc.close()
        if watcher is not None:
            watcher.cancel()
        if viewer is not None:
            await viewer.close()
    if out is not None:
        out.flush()
    return EXIT_OK


_POSES = {"full": "stand in the default pose (arms at the sides, facing forward)",
          "yaw": "face forward", "mounting": "bend forward at hips and knees, arms hanging (the skiing pose)"}


def _say_pending(p, viewer) -> None:
    if p.state == "counting":
        log.info("%s reset by %s in %g s: %s", p.kind, p.by or "?", p.delay, _POSES[p.kind])
    elif p.state == "waiting":
        log.info("%s reset by %s: waiting for the body to keep still", p.kind, p.by or "?")
    else:
        log.info("%s reset by %s cancelled: %s", p.kind, p.by or "?", p.reason)
    if viewer is not None:
        viewer.broadcast({"type": "reset_pending", "kind": p.kind, "by": p.by, "delay": p.delay, "state": p.state,
                          "reason": p.reason, "pose": _POSES[p.kind]})


def _vmc_sender(args, names, parents):
    from hanim_tools import files
    from hanim_tools.adapters.vmc import VmcEncoder, VmcSender, joint_places
    from hanim_tools.humanoid.rebase import rebase

    h = files.read_humanoid(args.x3d or files.bundled_model())
    if h.source_format != "x3d":
        h = rebase(h)
    return VmcSender(*args.vmc, VmcEncoder(names, parents, joint_places(h), args.vmc_rest))


def main(argv: list[str] | None = None) -> int:
    """hanim-stream --server HOST [--port P] [--events] [--format text|jsonl] [--reset]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 0 if args.events else 1))
    if bool(args.server) == bool(args.nats):
        print("hanim-stream: error: give --server HOST or --nats URL (one of them)", file=sys.stderr)
        return 2
    if args.x3d and not (args.view or args.vmc):
        print("hanim-stream: error: --x3d goes with --view or --vmc", file=sys.stderr)
        return 2
    return run_command("hanim-stream", lambda: asyncio.run(_stream(args)))


