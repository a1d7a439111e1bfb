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

__all__ = ["rebase_main", "Progress"]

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
        description="Rebuild an H-Anim humanoid (VRML97 H-Anim 1.1/2.0) into a nested X3D "
        "HAnim humanoid whose segments rotate about their own joints.",
        epilog="Example: hanim-rebase models/AndyLow.wrl -o Andy.x3d --report",
    )
    p.add_argument("input", help="input humanoid: .wrl, .wrl.gz or .wrz (VRML97)")
    p.add_argument("-o", "--output", required=True, help="output file: .x3d, or - for X3D on stdout")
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
        raise HanimError(f"{args.output}: USD output is not supported by this version; write .x3d")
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
    try:
        return convert(args)
    except HanimError as exc:
        print(f"hanim-rebase: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hanim-rebase: interrupted", file=sys.stderr)
        return 130
