"""Console scripts. Each is ``main(argv) -> int``; user errors exit 2 with one line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from . import __version__
from .errors import HanimError

__all__ = ["rebase_main", "sim_main", "calibrate_main", "Progress", "run_command"]

log = logging.getLogger("hanim_tools")

EXIT_OK, EXIT_USAGE = 0, 2


class Progress:
    """A one-line stage progress bar on stderr, shown only when stderr is a terminal."""

    def __init__(self, stages: list[str], enabled: bool) -> None:
        self.stages = stages
        self.enabled = enabled and sys.stderr.isatty()
        self.done = 0
        self.start = time.perf_counter()

    def step(self, stage: str) -> None:
        if not self.enabled:
            return
        width = 24
        filled = width * self.done // len(self.stages)
        bar = "#" * filled + "-" * (width - filled)
        elapsed = time.perf_counter() - self.start
        sys.stderr.write(f"\r[{bar}] {self.done}/{len(self.stages)} {stage:<12} {elapsed:5.1f}s")
        sys.stderr.flush()
        self.done += 1

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\r" + " " * 60 + "\r")
            sys.stderr.flush()


def run_command(prog: str, body, *extra_errors: type[BaseException]) -> int:
    """Run a console script's body: a user error is one line on stderr and exit status 2."""
    try:
        return body()
    except (HanimError, *extra_errors) as exc:
        text = getattr(exc, "strerror", None) if isinstance(exc, OSError) else None
        print(f"{prog}: error: {text or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK if prog != "hanim-rebase" else 130


def _setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity
    logging.basicConfig(level=max(level, logging.DEBUG), format="%(prog)s: %(levelname)s: %(message)s"
                        .replace("%(prog)s", Path(sys.argv[0]).name or "hanim"), stream=sys.stderr)


def _ratio_arg(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected SEGMENT=Y or SEGMENT=X,Y,Z, got {text!r}")
    parts = value.split(",")
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"ratio of {name} must be numbers, got {value!r}") from None
    if len(nums) == 1:
        return name, nums[0]
    if len(nums) == 3:
        return name, nums
    raise argparse.ArgumentTypeError(f"ratio of {name} needs one or three numbers, got {len(nums)}")


def rebase_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-rebase",
        description="Rebuild an H-Anim humanoid (VRML97 H-Anim 1.1/2.0, or X3D) into a nested X3D "
        "HAnim humanoid whose segments rotate about their own joints, or a UsdSkel character.",
        epilog="Example: hanim-rebase models/AndyLow.wrl -o Andy.x3d --report",
    )
    p.add_argument("input", help="input humanoid: VRML97 (.wrl, .wrl.gz, .wrz) or X3D XML (.x3d), by content")
    p.add_argument("-o", "--output", required=True,
                   help="output file: .x3d, .usda, .usd or .usdc; - for X3D on stdout")
    p.add_argument("--layout", choices=("local", "centers"), default="local",
                   help="local: vertices relative to their joint, nested translations (the thesis's "
                   "Andy, default); centers: vertices in the humanoid frame, joint centers set")
    p.add_argument("--pivot", choices=("ratio", "center"), default="ratio",
                   help="where a joint is: ratio (the thesis's rule, default) or center (the "
                   "source's joint centers, where it sets them)")
    p.add_argument("--joints", choices=("all", "andy15"), default="all",
                   help="keep the source's skeleton (default) or reduce it to the thesis's 15 joints")
    p.add_argument("--names", choices=("1.1", "2.0"), default=None,
                   help="joint names: H-Anim 1.1 (HumanoidRoot, l_ankle) or 2.0 (humanoid_root, "
                   "l_talocrural); default keeps the source's")
    p.add_argument("--ratio", action="append", type=_ratio_arg, default=[], metavar="SEG=Y|SEG=X,Y,Z",
                   help="ratio of one segment (repeatable); one number sets y only")
    p.add_argument("--rig", metavar="FILE", help="rig file (TOML or JSON) with a [ratios] table")
    p.add_argument("--x3d-version", choices=("4.0", "3.3"), default="4.0", help="X3D version (default 4.0)")
    p.add_argument("--no-script", action="store_true", help="leave out the MotionUpdater Script and ROUTEs")
    p.add_argument("--pose", metavar="FILE.json",
                   help="USD output: pose the SkelAnimation, JSON {joint: [x, y, z, angle]} (default: rest pose)")
    p.add_argument("--report", action="store_true",
                   help="print one line per joint: number, name, parent, world position, translation, vertices")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def _report(h, stream) -> None:
    from .numfmt import format_floats

    mats = h.world_matrices()
    stream.write(f"{'#':>3} {'joint':<16} {'parent':<16} {'world position':<30} {'translation':<30} vertices\n")
    for i, j in enumerate(h.joints()):
        world = (mats[j.name] @ [*j.center, 1.0])[:3]  # the joint's center in the humanoid frame
        parent = j.parent.name if j.parent is not None else "-"
        verts = j.segment.vertex_count if j.segment is not None else 0
        stream.write(f"{i:>3} {j.name:<16} {parent:<16} {format_floats(world.round(6)):<30} "
                     f"{format_floats(j.translation.round(6)):<30} {verts}\n")


def _read_pose(path: str) -> dict:
    """A pose file: JSON {joint name: [x, y, z, angle]} (SFRotation, radians)."""
    import json

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise HanimError(f"{path}: cannot read the pose: {exc.strerror}") from exc
    except ValueError as exc:
        raise HanimError(f"{path}: the pose is not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise HanimError(f"{path}: a pose is an object of joint names to [x, y, z, angle]")
    pose = {}
    for name, rot in data.items():
        if not (isinstance(rot, list) and len(rot) == 4 and all(isinstance(v, (int, float)) for v in rot)):
            raise HanimError(f"{path}: the rotation of {name} must be [x, y, z, angle], got {rot!r}")
        pose[name] = tuple(float(v) for v in rot)
    return pose


def convert(args: argparse.Namespace) -> int:
    from . import files
    from .rebase import RebaseOptions, parse_ratio, read_rig_file, rebase

    fmt = files.output_format(args.output)
    size = 0 if args.input == "-" else os.path.getsize(args.input) if os.path.exists(args.input) else 0
    progress = Progress(["read", "rebase", "write"], enabled=size > 4_000_000)
    progress.step("read")
    source = files.read_humanoid(args.input)
    ratios = read_rig_file(args.rig) if args.rig else {}
    for name, value in args.ratio:
        ratios[name] = parse_ratio(name, value, "--ratio")
    options = RebaseOptions(ratios=ratios, pivot=args.pivot, layout=args.layout, joints=args.joints,
                            names=args.names)
    progress.step("rebase")
    result = rebase(source, options)
    result.info.append(
        f"conversion=hanim-rebase {__version__} from {Path(source.source).name}: layout={args.layout} "
        f"pivot={args.pivot} joints={args.joints}")
    progress.step("write")
    if fmt == "x3d":
        from .x3d import X3DOptions, to_x3d

        title = Path(args.output).name if args.output != "-" else f"{result.name}.x3d"
        data = to_x3d(result, X3DOptions(version=args.x3d_version, script=not args.no_script, title=title))
    else:
        from .usd import to_usd

        pose = _read_pose(args.pose) if args.pose else None
        data = to_usd(result, Path(args.output).suffix.lower().lstrip("."), pose=pose)
    files.write_output(args.output, data)
    progress.close()
    if args.report:
        _report(result, sys.stderr if args.output == "-" else sys.stdout)
    return EXIT_OK


def rebase_main(argv: list[str] | None = None) -> int:
    """hanim-rebase INPUT -o OUTPUT [options]."""
    parser = rebase_parser()
    args = parser.parse_args(argv)
    _setup_logging(-1 if args.quiet else args.verbose)
    return run_command("hanim-rebase", lambda: convert(args))


# --------------------------------------------------------------------------
# hanim-sim


def _sensor_list(text: str) -> list[int]:
    out: set[int] = set()
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out.update(range(int(a), int(b) + 1))
            elif part:
                out.add(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sensor numbers like 0-14 or 9,10,11; got {text!r}") from None
    if not out or min(out) < 0 or max(out) > 14:
        raise argparse.ArgumentTypeError(f"sensor numbers must be within 0-14; got {text!r}")
    return sorted(out)


def _disturbance(text: str) -> tuple[float, float, tuple[float, float, float]]:
    try:
        a, b, x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START,END,X,Y,Z (s, s, uT); got {text!r}") from None
    return a, b, (x, y, z)


def sim_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-sim",
        description="Simulate the 15 MARG sensors of the skeleton from a known body motion: write the "
        "ground truth and send the raw sensor stream over UDP in real time.",
        epilog="Example: hanim-sim --motion arm-raise --out truth.npz",
    )
    p.add_argument("--motion", default="arm-raise",
                   help="still, arm-raise, walk, fast, calibration, or a .npz/.json file of per-joint "
                   "rotations over time (default arm-raise)")
    p.add_argument("--duration", type=float, help="seconds to simulate (default: the motion's own length)")
    p.add_argument("--count", type=int, help="number of samples to send (overrides --duration)")
    p.add_argument("--loop", action="store_true", help="keep going, continuing the motion, until Ctrl-C")
    p.add_argument("--rate", type=float, default=100.0, help="samples per second (default 100)")
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 2 = twice as fast, 0 = as fast as possible")
    p.add_argument("--out", metavar="FILE.npz", help="write the ground truth (orientations per sensor and joint)")
    p.add_argument("--calibration-out", metavar="FILE.json",
                   help="write the simulated sensors' true calibration file")
    p.add_argument("--raw", metavar="FILE", help="also write the raw byte stream to a file")
    p.add_argument("--host", default="127.0.0.1", help="where to send (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000,
                   help="UDP port; with --layout sensor, sensor N goes to port+N (default 8000)")
    p.add_argument("--layout", choices=("sensor", "frame"), default="sensor",
                   help="sensor: one stream and port per sensor (the 3-channel unit); "
                   "frame: one stream of 15-channel frames")
    p.add_argument("--packet-size", type=int,
                   help="adapter datagram size in bytes, cutting samples anywhere (default 42 for "
                   "sensor, 200 for frame; 0 = one datagram per sample or frame)")
    p.add_argument("--sensors", type=_sensor_list, default=list(range(15)),
                   help="which sensors to send, e.g. 9-11 (default 0-14)")
    p.add_argument("--no-send", action="store_true", help="write the files only, send nothing")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor errors and noise")
    p.add_argument("--mount", choices=("random", "none"), default="random",
                   help="sensor mounting rotations on their segments (default random, up to 20 degrees)")
    p.add_argument("--disturbance", type=_disturbance, metavar="START,END,X,Y,Z",
                   help="add a magnetic disturbance (uT, ENU) between two times")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def _load_motion(spec: str):
    from .marg import sim

    if spec in sim.MOTIONS:
        return sim.builtin_motion(spec)
    path = Path(spec)
    if not path.exists():
        raise HanimError(f"{spec}: no such motion (built in: {', '.join(sim.MOTIONS)}) and no such file")
    try:
        if path.suffix == ".npz":
            import numpy as np

            with np.load(path) as data:
                return sim.motion_from_file({k: data[k] for k in data.files}, path.name)
        import json

        return sim.motion_from_file(json.loads(path.read_text()), path.name)
    except (OSError, ValueError) as exc:
        raise HanimError(f"{spec}: cannot read the motion: {exc}") from exc


def simulate_and_send(args: argparse.Namespace) -> int:
    import numpy as np

    from .marg import sim
    from .marg.calibration import Calibration, dumps
    from .marg.sender import UdpSender, pace

    motion = _load_motion(args.motion)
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
        rec = first if duration <= chunk else sim.simulate(motion, rate_hz=args.rate, duration=duration,
                                                           model=model, disturbance=args.disturbance)
        try:
            np.savez_compressed(args.out, **rec.save())
        except OSError as exc:
            raise HanimError(f"{args.out}: cannot write: {exc.strerror}") from exc
    if args.calibration_out:
        from . import files

        cal = Calibration(first.calibration.sensors, created="", source=first.calibration.source)
        files.write_output(args.calibration_out, dumps(cal).encode())
    raw = open(args.raw, "wb") if args.raw else None  # noqa: SIM115 - closed below
    sender = None if args.no_send else UdpSender(args.host, args.port)
    if args.no_send and not args.raw:
        return EXIT_OK
    packet = args.packet_size if args.packet_size is not None else (42 if args.layout == "sensor" else 200)
    adapters = sim.Adapters(args.layout, packet, args.sensors)
    # Pacing matters only to a listener; a file-only run goes as fast as it can.
    period = 0.0 if args.speed == 0 or sender is None else 1.0 / (args.rate * args.speed)
    total = None if args.loop else int(round(duration * args.rate))
    log.info("sending %s to %s:%d (%s layout, %d-byte packets, %s samples)", motion.name, args.host, args.port,
             args.layout, packet, "endless" if total is None else total)
    from concurrent.futures import ThreadPoolExecutor

    def make(at: int):
        return sim.simulate(motion, rate_hz=args.rate, duration=chunk, start=at / args.rate, model=model,
                            disturbance=args.disturbance)

    # The next second of data is simulated on a worker thread while this one sends, so
    # the stream never pauses for it (numpy lets the two interleave).
    pool = ThreadPoolExecutor(max_workers=1)
    start = time.perf_counter()
    index = 0
    try:
        rec = first
        offset = 0
        upcoming = pool.submit(make, len(first.t))
        while total is None or index < total:
            if index - offset >= len(rec.t):
                offset = index
                rec = upcoming.result()
                upcoming = pool.submit(make, offset + len(rec.t))
            k = index - offset
            grams = adapters.step(index & 0xFFFF, rec.counts[k], rec.saturated[k])
            pace(start, index, period)
            if sender is not None:
                sender.send(grams)
            if raw is not None:
                for _, d in grams:
                    raw.write(d)
            index += 1
    except KeyboardInterrupt:
        log.info("stopped after %d samples", index)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
        if raw is not None:
            raw.close()
        if sender is not None:
            if sender.errors:
                log.warning("%d of %d datagrams could not be sent", sender.errors, sender.errors + sender.sent)
            sender.close()
    return EXIT_OK


def sim_main(argv: list[str] | None = None) -> int:
    """hanim-sim [--motion M] [--out truth.npz] [--host H --port P --layout L]."""
    args = sim_parser().parse_args(argv)
    _setup_logging(-1 if args.quiet else args.verbose)
    return run_command("hanim-sim", lambda: simulate_and_send(args), OSError)


# --------------------------------------------------------------------------
# hanim-calibrate


def calibrate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-calibrate",
        description="Fit each MARG sensor's calibration (gyroscope bias from a still period; "
        "accelerometer and magnetometer bias, scale and misalignment by ellipsoid fits) from a raw "
        "recording in which the sensors are turned through many orientations, and write one "
        "calibration file for all sensors.",
        epilog="Example: hanim-sim --motion calibration --no-send --raw cal.raw && "
        "hanim-calibrate cal.raw -o calibration.json",
    )
    p.add_argument("recording", help="raw MARG byte stream (either layout), e.g. from hanim-sim --raw")
    p.add_argument("-o", "--output", required=True, help="calibration file to write (JSON)")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate of the recording (default 100)")
    p.add_argument("--field-ut", type=float, default=50.0, help="local magnetic field strength in uT (default 50)")
    p.add_argument("--gravity", type=float, default=9.80665, help="local gravity in m/s^2")
    p.add_argument("--still-seconds", type=float, default=1.0, help="length of the still window for the gyro bias")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-sensor summary")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from . import files
    from .errors import CalibrationError
    from .marg.calibration import STILL_RATE, Calibration, dumps, fit_sensor
    from .marg.frames import Decoder

    try:
        data = Path(args.recording).read_bytes()
    except OSError as exc:
        raise HanimError(f"{args.recording}: cannot read: {exc.strerror}") from exc
    dec = Decoder()
    by_sensor: dict[int, list] = {}
    for s in dec.feed(data):
        by_sensor.setdefault(s.sensor, []).append(s.counts)
    if not by_sensor:
        raise CalibrationError(f"{args.recording}: no MARG samples found "
                               f"({dec.stats.bytes_in} bytes, {dec.stats.crc_errors} CRC errors)")
    sensors = {}
    for sid, rows in sorted(by_sensor.items()):
        counts = np.array(rows)
        try:
            cal = fit_sensor(counts, args.rate, field_ut=args.field_ut, gravity=args.gravity,
                             still_seconds=args.still_seconds)
        except CalibrationError as exc:
            raise CalibrationError(f"{args.recording}: sensor {sid}: {exc}") from exc
        sensors[sid] = cal
        if not args.quiet:
            gyr, acc, mag = cal.apply(counts)
            still = np.linalg.norm(gyr, axis=1) < STILL_RATE
            ea = np.std(np.linalg.norm(acc[still] if still.sum() >= 50 else acc, axis=1)) / args.gravity
            em = np.std(np.linalg.norm(mag, axis=1)) / args.field_ut
            print(f"sensor {sid:2d}: {len(counts)} samples ({still.sum()} still), |acc| spread {100 * ea:.2f}%, "
                  f"|mag| spread {100 * em:.2f}%")
    text = dumps(Calibration(sensors, source=Path(args.recording).name))
    files.write_output(args.output, text.encode())
    return EXIT_OK


def calibrate_main(argv: list[str] | None = None) -> int:
    """hanim-calibrate RECORDING -o calibration.json."""
    args = calibrate_parser().parse_args(argv)
    _setup_logging(-1 if args.quiet else 0)
    return run_command("hanim-calibrate", lambda: calibrate(args))
