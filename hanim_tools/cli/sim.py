"""hanim-sim: simulate the 15 MARG sensors from a known body motion and send them like the real ones."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys


from hanim_tools import files
from hanim_tools.cli.common import (
    EXIT_OK,
    Progress,
    add_body,
    add_common,
    body_of,
    count,
    nonnegative,
    positive,
    rate_hz,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.errors import HanimError
from hanim_tools.marg import sim
from hanim_tools.marg.calibration import Calibration, dumps
from hanim_tools.marg.sender import UdpSender, run_simulation
from hanim_tools.recording.load import load_motion
from hanim_tools.skeleton import ANDY15_NAMES

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def _sensor_list(text: str) -> list[int]:
    """Sensor numbers (``0-14``, ``9,10,11``), joint names (``l_hip,l_knee``) or a tracker set's name
    (``lower6``: motion.body.TRACKER_SETS)."""
    from hanim_tools.motion.body import TRACKER_SETS

    if text in TRACKER_SETS:
        return sorted(ANDY15_NAMES.index(n) for n in TRACKER_SETS[text])
    out: set[int] = set()
    try:
        for part in text.split(","):
            if part in ANDY15_NAMES:
                out.add(ANDY15_NAMES.index(part))
            elif "-" in part:
                a, b = part.split("-")
                out.update(range(int(a), int(b) + 1))
            elif part:
                out.add(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sensor numbers like 0-14 or 9,10,11, joint names or a set "
                                         f"({', '.join(TRACKER_SETS)}); got {text!r}") from None
    if not out or min(out) < 0 or max(out) > 14:
        raise argparse.ArgumentTypeError(f"sensor numbers must be within 0-14; got {text!r}")
    return sorted(out)


def _disturbance(text: str) -> tuple[float, float, tuple[float, float, float]]:
    try:
        a, b, x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START,END,X,Y,Z (s, s, uT); got {text!r}") from None
    return a, b, (x, y, z)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-sim",
        description="Simulate the 15 MARG sensors of the skeleton from a known body motion: write the "
        "ground truth and send the raw sensor stream over UDP in real time.",
        epilog="Example: hanim-sim --motion arm-raise --out truth.npz",
    )
    p.add_argument("--motion", default="arm-raise",
                   help=f"a built-in motion ({', '.join(sim.MOTIONS)}), captured motion (.bvh: retargeted onto the "
                   "simulated performer, each foot's contact found from its height and speed), or a .npz/.json file "
                   "of per-joint rotations over time (default arm-raise)")
    p.add_argument("--duration", type=positive, help="seconds to simulate (default: the motion's own length)")
    p.add_argument("--hold", type=nonnegative, default=0.0, metavar="S",
                   help="stand in the motion's first pose for S seconds before it starts (time for a reset "
                   "countdown: hanim-serve takes a reset 3 s after it is asked for)")
    p.add_argument("--count", type=count, help="number of samples to send (overrides --duration)")
    p.add_argument("--loop", action="store_true", help="keep going, continuing the motion, until Ctrl-C")
    p.add_argument("--rate", type=rate_hz, default=100.0, help="samples per second (default 100)")
    p.add_argument("--speed", type=nonnegative, default=1.0, help="1 = real time, 2 = twice as fast, 0 = as fast as possible")
    p.add_argument("--out", metavar="FILE.npz", help="write the ground truth (orientations per sensor and joint)")
    p.add_argument("--calibration-out", metavar="FILE.json",
                   help="write the simulated sensors' true calibration file")
    p.add_argument("--raw", metavar="FILE", help="also write the raw byte stream to a file")
    p.add_argument("--host", default="127.0.0.1", help="where to send (default 127.0.0.1)")
    p.add_argument("--sensor-port", "--port", dest="port", type=int, default=8000,
                   help="the first sensor port of the hanim-serve it sends to: with --layout sensor, sensor N goes "
                   "to port+N (default 8000; --port is the older name, the client port in hanim-serve)")
    p.add_argument("--layout", choices=("sensor", "frame", "compact"), default="sensor",
                   help="sensor: one stream and port per sensor (the 3-channel unit); "
                   "frame: one stream of 15-channel frames; compact: a stream per sensor of 16-byte samples")
    p.add_argument("--packet-size", type=int,
                   help="adapter datagram size in bytes, cutting samples anywhere (default 42 for "
                   "sensor, 200 for frame; 0 = one datagram per sample or frame)")
    p.add_argument("--sensors", type=_sensor_list, default=list(range(15)),
                   help="which sensors to send: numbers (9-11), joint names (l_hip,l_knee) or a tracker set "
                   "(full, body11, legs8, lower6, lower5; docs/body.md); default all 15")
    p.add_argument("--no-send", action="store_true", help="write the files only, send nothing")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor errors and noise")
    p.add_argument("--mount", choices=("random", "none"), default="random",
                   help="sensor mounting rotations on their segments (default random, up to 20 degrees)")
    p.add_argument("--disturbance", type=_disturbance, metavar="START,END,X,Y,Z",
                   help="add a magnetic disturbance (uT, ENU) between two times")
    add_body(p, "the simulated performer's")
    add_common(p)
    return p


def _write_truth(args: argparse.Namespace, motion, model, duration: float) -> None:
    """The ground truth file, a minute of motion at a time (bounded memory), with a progress line on a
    terminal."""
    from hanim_tools.marg.truth_file import write_truth

    with Progress(["simulate", "write"], enabled=not args.quiet) as bar:
        def progress(stage: str, done: float, total: float) -> None:
            if bar.stage != stage:
                bar.step(stage)
            bar.update(done, total)

        files.write_streamed(args.out, lambda fh, scratch: write_truth(
            fh, motion, rate_hz=args.rate, duration=duration, model=model, disturbance=args.disturbance,
            progress=progress, scratch=scratch))


def simulate_and_send(args: argparse.Namespace) -> int:
    motion = load_motion(args.motion, body_of(args))
    if args.hold > 0:
        motion = sim.held(motion, args.hold)
    if args.rate <= 0 or args.speed < 0:
        raise HanimError("--rate must be positive and --speed not negative")
    model = sim.SensorModel(seed=args.seed, mount=args.mount)
    duration = args.duration if args.duration is not None else motion.duration
    if args.count is not None:
        duration = args.count / args.rate
    chunk = 1.0  # short, so making the next second of data never stalls the real-time stream
    first = sim.simulate(motion, rate_hz=args.rate, duration=min(duration, chunk), model=model,
                         disturbance=args.disturbance)
    if args.out:
        log.info("simulating %g s of %s for %s", duration, motion.name, args.out)
        _write_truth(args, motion, model, duration)
    if args.calibration_out:
        cal = Calibration(first.calibration.sensors, created="", source=first.calibration.source)
        files.write_bytes(args.calibration_out, dumps(cal).encode())
    if args.no_send and not args.raw:
        return EXIT_OK
    sender = None if args.no_send else UdpSender(args.host, args.port)
    packet = args.packet_size if args.packet_size is not None else {"sensor": 42, "compact": 32, "frame": 200}[args.layout]
    total = None if args.loop else int(round(duration * args.rate))
    if sender is not None and not args.quiet:
        # said at the default verbosity: a sender that runs for seconds in silence told the user nothing
        n = len(args.sensors)
        where = (f"{args.host}:{args.port}-{args.port + 14}" if args.layout in ("sensor", "compact")
                 else f"{args.host}:{args.port}")
        print(f"hanim-sim: sending {motion.name} ({n} sensors, {args.layout} layout) to {where}, "
              f"{'until Ctrl-C' if total is None else f'{total / args.rate:g} s'}", file=sys.stderr, flush=True)
    log.info("sending %s to %s:%d (%s layout, %d-byte packets, %s samples)", motion.name, args.host, args.port,
             args.layout, packet, "endless" if total is None else total)
    try:
        with contextlib.ExitStack() as stack:
            raw = stack.enter_context(files.atomic_writer(args.raw)) if args.raw else None
            run_simulation(motion, model, rate_hz=args.rate, speed=args.speed, samples=total, layout=args.layout,
                           packet_size=packet, sensors=args.sensors, sender=sender, raw=raw,
                           disturbance=args.disturbance, first=first, chunk=chunk)
    finally:
        if sender is not None:
            if sender.errors:
                log.warning("%d of %d datagrams could not be sent", sender.errors, sender.errors + sender.sent)
            sender.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-sim [--motion M] [--out truth.npz] [--host H --port P --layout L]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args))
    return run_command("hanim-sim", lambda: simulate_and_send(args), OSError, interrupted=130 if args.out else None)
