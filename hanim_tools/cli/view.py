"""hanim-view: a humanoid in the browser viewer, with a control per joint."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from hanim_tools import files
from hanim_tools.cli.common import (
    EXIT_OK,
    seconds,
    add_common,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.network import add_http, nats_password, until_signalled
from hanim_tools.errors import HanimError
from hanim_tools.mutup import events as E
from hanim_tools.recording.load import RawOptions, is_motion, load_clip, motion_humanoid
from hanim_tools.viewer.playback import Playback
from hanim_tools.viewer.server import ViewerServer, load_model

__all__ = ["parser", "main", "start_viewer"]


async def start_viewer(model_path: str | None, mode: str, args, on_message=None, frame_joints=None,
                       title: str | None = None):
    """Load the humanoid, serve the viewer on ``args.http_host``/``http_port`` and print its URL."""
    m = load_model(model_path)
    viewer = ViewerServer(m.data, m.joints, m.script, mode=mode, host=args.http_host, port=args.http_port,
                          bounds=m.bounds, placement=m.placement, on_message=on_message,
                          title=title or (Path(model_path).stem if model_path else "Andy"),
                          frame_joints=frame_joints, allow_origins=args.allow_origin)
    try:
        await viewer.start()
    except OSError as exc:
        raise HanimError(f"cannot serve the viewer on {args.http_host}:{args.http_port}: "
                         f"{exc.strerror or exc}") from exc
    print(f"viewer: {viewer.url}", flush=True)
    return viewer


def _onto(humanoid: str | None, path: str):
    """The humanoid a BVH file is retargeted onto (the one the page shows); None for the others."""
    if Path(path).suffix.lower() != ".bvh":
        return None
    return motion_humanoid(humanoid)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-view",
        description="Open a humanoid in the browser viewer (X_ITE), with a control per joint to turn it: "
        "for checking a converted humanoid by eye.",
        epilog="Example: hanim-view Andy.x3d   (then open the printed URL)",
    )
    p.add_argument("file", nargs="?", help="the humanoid: .x3d, or .wrl converted on the fly (default the bundled "
                   "Andy); or a recording (.mcap), captured motion (.bvh, retargeted), an IMU log (an x-io folder, the "
                   "generic .csv) or hanim-sim ground truth (.npz) to play on a timeline")
    p.add_argument("--humanoid", metavar="FILE", help="with a recording or a BVH file: the humanoid to play it on "
                   "(default Andy)")
    raw = p.add_argument_group("raw sensor recordings and IMU logs")
    raw.add_argument("--calibration", metavar="FILE.json", help="the sensors' calibration (default nominal)")
    raw.add_argument("--reset-at", type=seconds, metavar="S",
                     help="when the performer stood in the default pose, seconds in (default: the first second in "
                     "which every sensor keeps still)")
    nats = p.add_argument_group("a live performer straight from NATS (docs/scaling.md)")
    nats.add_argument("--nats", metavar="WS_URL",
                      help="show a performer that an origin hanim-serve --publish puts on NATS, read by the page itself "
                      "from NATS's WebSocket listener (ws://HOST:PORT or wss://): no process per page")
    nats.add_argument("--performer", default=E.DEFAULT_PERFORMER, help="with --nats: whose frames (default 'default')")
    nats.add_argument("--nats-prefix", default="hanim", help="with --nats: the subject prefix (default hanim)")
    nats.add_argument("--nats-user", help="with --nats: a viewer's user (give it read-only permissions: it reaches "
                      "every page)")
    nats.add_argument("--nats-password", help="with --nats: its password (or $HANIM_NATS_PASSWORD)")
    add_http(p)
    add_common(p)
    return p


async def _view(args) -> int:
    if args.file and is_motion(args.file):
        # A recording: the page shows the humanoid at once; the server reads the motion meanwhile and plays it
        # to the page, which drives the timeline.
        path = args.file
        viewer = await start_viewer(args.humanoid, "playback", args, title=Path(path).stem)
        playback = Playback(viewer)
        raw = RawOptions(files.read_calibration(args.calibration), reset_at=args.reset_at)
        loading = asyncio.ensure_future(playback.load(lambda: load_clip(path, onto=_onto(args.humanoid, path),
                                                                        raw=raw)))
        stop = asyncio.ensure_future(until_signalled())
        try:
            await asyncio.wait({loading, stop}, return_when=asyncio.FIRST_COMPLETED)
            if loading.done() and playback.error is not None:  # the page said so too; the command ends here
                raise HanimError(playback.error)
            await stop
        finally:
            stop.cancel()
            loading.cancel()
            await playback.close()
            await viewer.close()
        return EXIT_OK
    if args.humanoid:
        raise HanimError("--humanoid goes with a recording (.mcap, .bvh or .npz)")
    if args.file and Path(args.file).suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
        raise HanimError(f"{args.file}: USD is not something the viewer shows (it is an X3D browser): give the "
                         ".x3d or .wrl the USD was made from, or a recording (.mcap)")
    if args.nats:
        if not args.nats.startswith(("ws://", "wss://")) or not E.PERFORMER_NAME.match(args.performer):
            raise HanimError("--nats takes NATS's WebSocket URL (ws://HOST:PORT or wss://HOST:PORT) and --performer "
                             "a performer's name")
        viewer = await start_viewer(args.file, "stream", args, title=f"{args.performer} (NATS)")
        viewer.config["nats"] = {"url": args.nats, "performer": args.performer, "prefix": args.nats_prefix,
                                 "user": args.nats_user or "",
                                 "password": nats_password(args) or ""}
        await until_signalled()
        await viewer.close()
        return EXIT_OK
    viewer = await start_viewer(args.file, "view", args)
    await until_signalled()
    await viewer.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-view [FILE.x3d|FILE.wrl|REC.mcap|TRUTH.npz] [--humanoid H] [--http-port P]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args))
    return run_command("hanim-view", lambda: asyncio.run(_view(args)))
