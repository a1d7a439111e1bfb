"""hanim-serve: the MUTUP server (sensors in, frames out to many clients)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import resource
from pathlib import Path

import numpy as np

from hanim_tools import files
from hanim_tools.adapters.nats_edge import Edge
from hanim_tools.adapters.natsbus import Publisher, connect, fetch_layout
from hanim_tools.adapters.slimevr import load_assignments
from hanim_tools.adapters.slimevr_input import SlimeVRInput
from hanim_tools.cli.common import (
    EXIT_OK,
    add_common,
    calibration_of,
    nonnegative,
    rate_hz,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.network import (
    add_nats,
    add_secret,
    listen_error,
    nats_options,
    secret_of,
    signalled,
)
from hanim_tools.errors import HanimError
from hanim_tools.mutup import events as E
from hanim_tools.mutup.server import MutupServer, PerformerSpec, ServerConfig

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def _raise_file_limit(want: int) -> None:
    """Each client holds a TCP socket; raise the soft descriptor limit toward what --max-clients needs."""
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        target = want if hard == resource.RLIM_INFINITY else min(want, hard)
        if soft != resource.RLIM_INFINITY and soft < target:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ImportError, ValueError, OSError) as exc:
        log.warning("cannot raise the open-file limit: %s", exc)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-serve",
        description="The MUTUP server: read MARG sensors over UDP, calibrate, estimate each sensor's "
        "orientation, and stream the latest frame of all sensors to many clients (a TCP control "
        "link and a UDP data link each).",
        epilog="Example: hanim-serve --calibration calibration.json (with hanim-sim in another terminal)",
    )
    p.add_argument("--bind", default="127.0.0.1", help="address for the client port (default 127.0.0.1; "
                   "0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=7000, help="client port, TCP control and UDP data (default 7000)")
    p.add_argument("--sensor-port", type=int, default=8000, help="first sensor UDP port (default 8000)")
    p.add_argument("--layout", choices=("sensor", "frame", "compact"), default="sensor",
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
    p.add_argument("--vmc-port", type=int, default=39539, help="with --input vmc: the UDP port VMC arrives on "
                   "(default 39539, where VMC receivers listen)")
    p.add_argument("--tracker-port", type=int, default=6969, help="with --input slimevr: the trackers' UDP port "
                   "(default 6969, where SlimeVR trackers look)")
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
    p.add_argument("--estimator", choices=("vqf", "quest"), default="vqf", help="orientation estimator (default vqf)")
    p.add_argument("--rate", type=rate_hz, default=100.0, help="sensor sample rate in Hz (default 100)")
    p.add_argument("--max-clients", type=int, default=64, help="client limit; more get a 'busy' answer (default 64)")
    p.add_argument("--per-address", type=int, default=16, help="client limit per client address (default 16)")
    p.add_argument("--max-pending", type=int, default=64,
                   help="connections still logging in (their own pool, the oldest dropped when full; default 64)")
    p.add_argument("--pending-per-address", type=int, default=4, help="connections logging in per address (default 4)")
    p.add_argument("--handshake-timeout", type=float, default=5.0, help="seconds to finish the handshake (default 5)")
    add_secret(p, "clients must prove it")
    p.add_argument("--multicast", metavar="GROUP",
                   help="also send every frame to this multicast group, on the client port + 1 (LANs)")
    p.add_argument("--status-interval", type=float, default=5.0, help="seconds between status lines (default 5)")
    p.add_argument("--reset-delay", type=nonnegative, default=3.0, metavar="S",
                   help="take a requested reset (full, yaw, mounting) this many seconds after it is asked for, "
                   "with a countdown on every page, so the wearer can get into the pose (default 3; 0: at once)")
    p.add_argument("--reset-when-still", action="store_true",
                   help="after the delay, take the reset only once every live sensor keeps still (turns less "
                   "than 3 degrees in 0.5 s)")
    p.add_argument("--reset-still-timeout", type=float, default=10.0, metavar="S",
                   help="with --reset-when-still: give the reset up after this many seconds (default 10)")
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
    from hanim_tools.motion.proportions import BodyDescription

    common = BodyDescription(args.height) if args.height is not None else None
    own: dict = {}
    for item in args.body:
        name, sep, path = item.rpartition("=")
        desc = BodyDescription.loads(files.read_config(path, "body description"), path)
        if args.height is not None and not sep:
            desc = BodyDescription(args.height, desc.lengths)
        if sep:
            own[name] = desc
        else:
            common = desc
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


async def _serve(args) -> int:
    if args.source:
        return await _edge(args)
    if args.input == "vmc":
        return await _vmc(args)
    trackers = args.input == "slimevr"
    if not trackers and args.trackers:
        raise HanimError("--trackers goes with --input slimevr")
    common, bodies = _bodies(args)
    smooth, smooth_of = _per_performer(args.smoothing, "--smoothing", 0.0, 0.95)
    ahead, ahead_of = _per_performer(args.prediction, "--prediction", 0.0, 0.1)
    performers = []
    for k, spec in enumerate(args.performer):
        name, port, cal_file = PerformerSpec.parse(spec, k, args.sensor_port)
        own = {"body": bodies.pop(name, None), "smoothing": smooth_of.pop(name, None),
               "prediction": ahead_of.pop(name, None)}
        # tracker sets: a name each (no sensor ports); trackers go on "performer/joint"
        performers.append(PerformerSpec(name, **own) if trackers else
                          PerformerSpec(name, port, calibration_of(cal_file), **own))
    if not args.performer:  # one performer: NAME= may name it by its name, "default"
        common = bodies.pop(E.DEFAULT_PERFORMER, common)
        smooth = smooth_of.pop(E.DEFAULT_PERFORMER, smooth)
        ahead = ahead_of.pop(E.DEFAULT_PERFORMER, ahead)
    for option, left in (("--body", bodies), ("--smoothing", smooth_of), ("--prediction", ahead_of)):
        if left:
            raise HanimError(f"{option} names a performer that is not one: {', '.join(sorted(left))}")

    cfg = ServerConfig(
        bind=args.bind, port=args.port, sensor_port=args.sensor_port, layout="none" if trackers else args.layout,
        calibrated=True if trackers else None,
        sensor_sources=tuple(args.sensor_source) or ("127.0.0.1", "::1"), calibration=calibration_of(args.calibration),
        estimator="slimevr" if trackers else args.estimator, rate_hz=args.rate, max_clients=args.max_clients,
        per_address=args.per_address, max_pending=args.max_pending, pending_per_address=args.pending_per_address,
        handshake_timeout=args.handshake_timeout, secret=secret_of(args), status_interval=args.status_interval,
        multicast=args.multicast, reset_delay=args.reset_delay, reset_when_still=args.reset_when_still,
        reset_still_timeout=args.reset_still_timeout, reset_operators=tuple(args.reset_operator),
        performers=tuple(performers), body=common,
        smoothing=smooth, prediction=ahead, root_motion=not args.no_root_motion,
    )
    _raise_file_limit(2 * (cfg.max_clients + cfg.max_pending) + 64)
    sources = []
    if trackers:
        assignments = None
        if args.trackers and Path(args.trackers).exists():
            assignments = load_assignments(files.read_config(args.trackers, "trackers file"), args.trackers)
        sources.append(SlimeVRInput(bind=cfg.sensor_bind, port=args.tracker_port, assignments=assignments,
                                    save_path=args.trackers, pin=args.pin_trackers))
    server = MutupServer(cfg, sources)
    stop = signalled()
    try:
        await server.start()
    except OSError as exc:
        raise HanimError(f"cannot listen: {listen_error(exc, args.bind, args.port)}") from exc
    publisher = None
    try:
        if args.publish:
            opts = nats_options(args, args.publish, "hanim-serve")
            nc = await connect(opts)
            publisher = Publisher(server, nc, args.nats_prefix, signer=opts.signer())
            await publisher.start()
        await stop.wait()
        log.info("shutting down")
    finally:
        if publisher is not None:
            await publisher.close()
        await server.close()
    return EXIT_OK


async def _vmc(args) -> int:
    """hanim-serve --input vmc: one performer whose pose another app solves and sends as VMC."""
    from hanim_tools.adapters.vmc_input import VmcInput
    from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS

    if args.calibration or args.performer or args.body or args.height is not None:
        raise HanimError("--input vmc takes a pose solved by its sender: no --calibration, --performer, --body or "
                         "--height")
    offsets = np.array(ANDY15_OFFSETS)
    places = np.zeros_like(offsets)
    for k, p in enumerate(ANDY15_PARENTS):
        places[k] = offsets[k] + (places[p] if p >= 0 else 0.0)
    shape = E.BodyShape(1.75, (), tuple(map(tuple, offsets)))
    cfg = ServerConfig(bind=args.bind, port=args.port, layout="none", names=ANDY15_NAMES, parents=ANDY15_PARENTS,
                       rate_hz=args.rate, estimator="vmc", calibrated=True, max_clients=args.max_clients,
                       per_address=args.per_address, max_pending=args.max_pending,
                       pending_per_address=args.pending_per_address, handshake_timeout=args.handshake_timeout,
                       secret=secret_of(args), status_interval=args.status_interval, multicast=args.multicast,
                       sensor_sources=tuple(args.sensor_source) or ("127.0.0.1", "::1"),
                       performers=(PerformerSpec(E.DEFAULT_PERFORMER, shape=shape),))
    source = VmcInput(bind=cfg.sensor_bind, port=args.vmc_port, places=dict(zip(ANDY15_NAMES, places)))
    return await _serve_until_stopped(cfg, [source], args)


async def _edge(args) -> int:
    """hanim-serve --source NATS: a MUTUP server fed from NATS."""
    if args.publish or args.input != "marg" or args.calibration:
        raise HanimError("--source (an edge) takes no sensors: no --publish, --input or --calibration")
    if args.body or args.height is not None or args.smoothing or args.prediction or args.no_root_motion:
        raise HanimError("--source (an edge) serves the bodies its origin solves: no --body, --height, --smoothing, "
                         "--prediction or --no-root-motion")
    names = [PerformerSpec.parse(spec, k, 0)[0] for k, spec in enumerate(args.performer)] or ["default"]
    watchers: list = []
    opts = nats_options(args, args.source, "hanim-serve edge")
    nc = await connect(opts, watchers=watchers)
    try:
        layouts = [await fetch_layout(nc, args.nats_prefix, n, signer=opts.signer()) for n in names]
        lay = layouts[0]
        if any(la.names != lay.names or la.parents != lay.parents for la in layouts):
            raise HanimError("an edge serves performers of one skeleton; these differ: " + ", ".join(names))
    except HanimError:
        await nc.close()
        raise
    cfg = ServerConfig(bind=args.bind, port=args.port, layout="none", names=lay.names, parents=lay.parents,
                       rate_hz=lay.rate, estimator=lay.estimator, calibrated=lay.calibrated,
                       performers=tuple(PerformerSpec(n, shape=la.body_of(n)) for n, la in zip(names, layouts)),
                       max_clients=args.max_clients, per_address=args.per_address, max_pending=args.max_pending,
                       pending_per_address=args.pending_per_address, handshake_timeout=args.handshake_timeout,
                       secret=secret_of(args), status_interval=args.status_interval, multicast=args.multicast)
    origin_ids = {n: la.roster.id_of(n) for n, la in zip(names, layouts)}
    return await _serve_until_stopped(cfg, [Edge(nc, names, args.nats_prefix, watchers, origin_ids=origin_ids,
                                                 signer=opts.signer())], args)


async def _serve_until_stopped(cfg, sources: list, args) -> int:
    """A server of ``cfg`` with ``sources``, listening until SIGINT or SIGTERM."""
    _raise_file_limit(2 * (cfg.max_clients + cfg.max_pending) + 64)
    server = MutupServer(cfg, sources)
    stop = signalled()
    try:
        await server.start()
    except OSError as exc:
        raise HanimError(f"cannot listen: {listen_error(exc, args.bind, args.port)}") from exc
    try:
        await stop.wait()
        log.info("shutting down")
    finally:
        await server.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-serve [--port 7000] [--sensor-port 8000] [--calibration FILE] ..."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    return run_command("hanim-serve", lambda: asyncio.run(_serve(args)))
