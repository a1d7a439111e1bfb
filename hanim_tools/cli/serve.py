"""hanim-serve: the MUTUP server (sensors in, frames out to many clients)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from hanim_tools import files
from hanim_tools.adapters import serving
from hanim_tools.adapters.slimevr import PORT as TRACKER_PORT
from hanim_tools.adapters.vmc_input import VMC_PORT
from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    nonnegative,
    rate_hz,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.network import add_nats, add_secret, nats_options, secret_of, signalled
from hanim_tools.errors import HanimError
from hanim_tools.mutup import events as E
from hanim_tools.mutup.config import PerformerSpec, ServerConfig

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    D = ServerConfig  # every default is the server's own
    p = argparse.ArgumentParser(
        prog="hanim-serve",
        description="The MUTUP server: read MARG sensors over UDP, calibrate, estimate each sensor's "
        "orientation, and stream the latest frame of all sensors to many clients (a TCP control "
        "link and a UDP data link each).",
        epilog="Example: hanim-serve --calibration calibration.json (with hanim-sim in another terminal)",
    )
    p.add_argument("--bind", default=D.bind, help=f"address for the client port (default {D.bind}; "
                   "0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=D.port, help=f"client port, TCP control and UDP data (default {D.port})")
    p.add_argument("--sensor-port", type=int, default=D.sensor_port, help=f"first sensor UDP port (default {D.sensor_port})")
    p.add_argument("--layout", choices=("sensor", "frame", "compact"), default=D.layout,
                   help="sensor: one port per sensor (8000+N), 21-byte samples; frame: one 15-channel stream; "
                   "compact: one port per sensor, 16-byte samples (fits a 19,200 baud link at 100 Hz)")
    p.add_argument("--performer", action="append", default=[], metavar="NAME[:PORT[:CALIBRATION]]",
                   help="several performers (suits) on one server: each its name, the first sensor port of its "
                   "suit (default --sensor-port + 20 x its number) and its own calibration file (default "
                   "--calibration); repeat for each. Clients follow one or all (hanim-stream --performer)")
    p.add_argument("--input", choices=("marg", "slimevr", "vmc"), default="marg",
                   help="marg: raw MARG samples on the sensor ports, estimated here (default); slimevr: SlimeVR "
                   "trackers (ESP trackers, owoTrack phones) on UDP --tracker-port, which fuse their own orientation; "
                   "vmc: a performer another app sends as VMC (VSeeFace, XR Animator, Warudo) on UDP --vmc-port")
    p.add_argument("--vmc-port", type=int, default=VMC_PORT, help="with --input vmc: the UDP port VMC arrives on "
                   f"(default {VMC_PORT}, where VMC receivers listen)")
    p.add_argument("--tracker-port", type=int, default=TRACKER_PORT, help="with --input slimevr: the trackers' UDP port "
                   f"(default {TRACKER_PORT}, where SlimeVR trackers look)")
    p.add_argument("--pin-trackers", action="store_true",
                   help="with --input slimevr: a tracker's MAC stays at its first address until that address has "
                   "been silent for 3 s (a handshake with its MAC from elsewhere is refused and logged; without "
                   "this option it is taken, logged, and shown on the page)")
    p.add_argument("--trackers", metavar="FILE.json",
                   help="with --input slimevr: which tracker drives which joint ({\"trackers\": [{\"tracker\": "
                   "\"MAC/sensor\", \"joint\": NAME}]}); assignments made on the page are saved to it")
    p.add_argument("--sensor-source", action="append", default=[], metavar="ADDR",
                   help="accept sensor (and tracker) data only from this address or network, e.g. 192.168.1.0/24 "
                   "(repeatable; default 127.0.0.1 and ::1)")
    p.add_argument("--calibration", metavar="FILE.json", help="the sensors' calibration file (default nominal)")
    p.add_argument("--estimator", choices=("vqf", "quest"), default=D.estimator,
                   help=f"orientation estimator (default {D.estimator})")
    p.add_argument("--rate", type=rate_hz, default=D.rate_hz, help=f"sensor sample rate in Hz (default {D.rate_hz:g})")
    p.add_argument("--max-clients", type=int, default=D.max_clients,
                   help=f"client limit; more get a 'busy' answer (default {D.max_clients})")
    p.add_argument("--per-address", type=int, default=D.per_address,
                   help=f"client limit per client address (default {D.per_address})")
    p.add_argument("--max-pending", type=int, default=D.max_pending, help="connections still logging in (a pool, "
                   "the oldest dropped when full; default 1/4 of --max-clients, at least 64)")
    p.add_argument("--pending-per-address", type=int, default=D.pending_per_address,
                   help=f"connections logging in per address (default {D.pending_per_address})")
    p.add_argument("--handshake-timeout", type=float, default=D.handshake_timeout,
                   help=f"seconds to finish the handshake (default {D.handshake_timeout:g})")
    add_secret(p, "clients must prove it")
    p.add_argument("--multicast", metavar="GROUP", help="also send every frame to this multicast group, on the client port + 1 (LANs)")
    p.add_argument("--data-plane", choices=("auto", "thread", "process"), default=D.data_plane, help="who sends "
                   f"the frames (default auto: a thread until a performer has {D.data_plane_process_at} clients, then a process)")
    p.add_argument("--status-interval", type=float, default=D.status_interval,
                   help=f"seconds between status lines (default {D.status_interval:g})")
    p.add_argument("--reset-delay", type=nonnegative, default=D.reset_delay, metavar="S",
                   help="take a requested reset (full, yaw, mounting) this many seconds after it is asked for, "
                   f"with a countdown on every page, so the wearer can get into the pose (default {D.reset_delay:g}; 0: at once)")
    p.add_argument("--reset-when-still", action="store_true",
                   help="after the delay, take the reset only once every live sensor keeps still (turns less "
                   "than 3 degrees in 0.5 s)")
    p.add_argument("--reset-still-timeout", type=float, default=D.reset_still_timeout, metavar="S",
                   help=f"with --reset-when-still: give the reset up after this many seconds (default {D.reset_still_timeout:g})")
    p.add_argument("--reset-operator", action="append", default=[], metavar="NAME",
                   help="a client name (hanim-stream --name) whose reset replaces any pending countdown; others "
                   "join a pending reset of their kind or a weaker one (yaw < mounting < full). Names are only "
                   "as trustworthy as the clients who know --secret")
    _add_body(p)
    p.add_argument("--publish", metavar="NATS_URL",
                   help="also publish every frame to NATS (nats://HOST:PORT, several comma-separated): "
                   "hanim.<performer>.frames, with events and the layout beside them")
    p.add_argument("--source", metavar="NATS_URL",
                   help="an edge: no sensors; serve the frames an origin publishes on NATS (its performers: "
                   "--performer NAME, default 'default')")
    add_nats(p)
    add_common(p)
    return p


def _add_body(p: argparse.ArgumentParser) -> None:
    """The options of the body: its size, smoothing, prediction and root motion."""
    body = p.add_argument_group("the body (docs/body.md)")
    body.add_argument("--height", type=float, metavar="M",
                      help="the performers' height in metres (segment lengths from it by Andy's ratios; default 1.75)")
    body.add_argument("--body", action="append", default=[], metavar="[NAME=]FILE.json",
                      help="a body description (height and segment lengths, as hanim-calibrate --body-out writes): "
                      "for every performer, or NAME's; repeatable")
    body.add_argument("--smoothing", action="append", default=[], metavar="[NAME=]A",
                      help="smooth the pose: 0 (off, default) to 0.95, the weight of the past in each frame (adds "
                      "about A/(1-A) frames of delay); for every performer, or NAME's; repeatable")
    body.add_argument("--prediction", action="append", default=[], metavar="[NAME=]S",
                      help="predict the pose this many seconds ahead (0 to 0.1) from each segment's turning; for "
                      "every performer, or NAME's; repeatable")
    body.add_argument("--no-root-motion", action="store_true",
                      help="keep the root at its rest place (no walking, crouching, jumping through the room)")


def _bodies(args):
    """(the performers' body description or None, {performer name: its own}) from --height and --body."""
    common = files.read_body(None, args.height)
    own: dict = {}
    for item in args.body:
        name, sep, path = item.rpartition("=")
        if sep:
            own[name] = files.read_body(path)
        else:
            common = files.read_body(path, args.height)
    return common, own


def _per_performer(items: list[str], option: str, low: float, high: float) -> tuple[float, dict]:
    """``A`` (every performer) and ``NAME=A`` (one) values of a repeatable option: (the common value,
    {performer: its own}), each checked to lie from ``low`` to ``high``."""
    common, own = low, {}
    for item in items:
        name, sep, text = item.rpartition("=")
        try:
            value = float(text)
        except ValueError:
            raise HanimError(f"{option} {item!r}: expected [NAME=]NUMBER") from None
        if not low <= value <= high:
            raise HanimError(f"{option} must be from {low:g} to {high:g}, got {value:g}")
        if sep:
            own[name] = value
        else:
            common = value
    return common, own


def _base(args) -> ServerConfig:
    """What every kind of server takes from the options: addresses, limits, the secret, the status."""
    return ServerConfig(
        bind=args.bind, port=args.port, rate_hz=args.rate, max_clients=args.max_clients,
        per_address=args.per_address, max_pending=args.max_pending, pending_per_address=args.pending_per_address,
        handshake_timeout=args.handshake_timeout, secret=secret_of(args), status_interval=args.status_interval,
        multicast=args.multicast, data_plane=args.data_plane, sensor_sources=tuple(args.sensor_source) or ServerConfig.sensor_sources)


def _sensors(args) -> tuple[ServerConfig, list]:
    """MARG suits (one a performer) or SlimeVR tracker sets (--input slimevr)."""
    trackers = args.input == "slimevr"
    if not trackers and args.trackers:
        raise HanimError("--trackers goes with --input slimevr")
    common, bodies = _bodies(args)
    smooth, smooth_of = _per_performer(args.smoothing, "--smoothing", 0.0, 0.95)
    ahead, ahead_of = _per_performer(args.prediction, "--prediction", 0.0, 0.1)
    if not args.performer:  # one performer: NAME= may name it by its name, "default"
        common = bodies.pop(E.DEFAULT_PERFORMER, common)
        smooth = smooth_of.pop(E.DEFAULT_PERFORMER, smooth)
        ahead = ahead_of.pop(E.DEFAULT_PERFORMER, ahead)
    specs = serving.performers(args.performer, args.sensor_port, trackers=trackers, bodies=bodies,
                               smoothing=smooth_of, prediction=ahead_of)
    cfg = dataclasses.replace(
        _base(args), sensor_port=args.sensor_port, layout="none" if trackers else args.layout,
        calibrated=True if trackers else None, calibration=files.read_calibration(args.calibration),
        estimator="slimevr" if trackers else args.estimator, reset_delay=args.reset_delay,
        reset_when_still=args.reset_when_still, reset_still_timeout=args.reset_still_timeout,
        reset_operators=tuple(args.reset_operator), performers=tuple(specs), body=common,
        smoothing=smooth, prediction=ahead, root_motion=not args.no_root_motion)
    sources = [serving.tracker_source(cfg, args.tracker_port, args.trackers, args.pin_trackers)] if trackers else []
    return cfg, sources


def _check_edge(args) -> None:
    if args.publish or args.input != "marg" or args.calibration:
        raise HanimError("--source (an edge) takes no sensors: no --publish, --input or --calibration")
    if args.body or args.height is not None or args.smoothing or args.prediction or args.no_root_motion:
        raise HanimError("--source (an edge) serves the bodies its origin solves: no --body, --height, --smoothing, "
                         "--prediction or --no-root-motion")


async def _serve(args) -> int:
    publish = None
    if args.source:
        _check_edge(args)
        names = [PerformerSpec.parse(spec, k, 0)[0] for k, spec in enumerate(args.performer)] or [E.DEFAULT_PERFORMER]
        cfg, sources = await serving.edge_server(_base(args), nats_options(args, args.source, "hanim-serve edge"),
                                                 names, args.nats_prefix)
    elif args.input == "vmc":
        if args.calibration or args.performer or args.body or args.height is not None:
            raise HanimError("--input vmc takes a pose solved by its sender: no --calibration, --performer, --body "
                             "or --height")
        cfg, sources = serving.vmc_server(_base(args), args.vmc_port)
    else:
        cfg, sources = _sensors(args)
        if args.publish:
            publish = nats_options(args, args.publish, "hanim-serve")
    await serving.serve(cfg, sources, signalled(), publish=publish, prefix=args.nats_prefix)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-serve [--port 7000] [--sensor-port 8000] [--calibration FILE] ..."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    return run_command("hanim-serve", lambda: asyncio.run(_serve(args)))
