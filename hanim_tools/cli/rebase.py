"""hanim-rebase: rebuild an H-Anim humanoid into a nested X3D HAnim humanoid or a UsdSkel character."""

from __future__ import annotations

import argparse
import os
import sys

# The conversion does no heavy linear algebra: OpenBLAS's thread pool, made when numpy is imported,
# would only cost start-up (a third of the CPU of a small conversion). Set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from hanim_tools import __version__, files  # noqa: E402
from hanim_tools.cli.common import (  # noqa: E402
    EXIT_OK,
    Progress,
    add_common,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.exchange.numfmt import format_floats  # noqa: E402
from hanim_tools.humanoid.rebase import RebaseOptions, load_rig, note_conversion, parse_ratio, rebase  # noqa: E402

__all__ = ["parser", "main", "convert"]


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


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-rebase",
        description="Rebuild an H-Anim humanoid (VRML97 H-Anim 1.1/2.0, or X3D) into a nested X3D "
        "HAnim humanoid whose segments rotate about their own joints, or a UsdSkel character.",
        epilog="Example: hanim-rebase models/AndyLow.wrl -o Andy.x3d --report",
    )
    p.add_argument("input", help="input humanoid: VRML97 (.wrl, .wrl.gz, .wrz) or X3D (.x3d, .x3dv, .x3dj), "
                   "by content")
    p.add_argument("-o", "--output", required=True,
                   help="output file: .x3d, .x3dv, .x3dj, .usda, .usd or .usdc; - for X3D on stdout")
    p.add_argument("--layout", choices=("local", "centers"), default="local",
                   help="local: vertices relative to their joint, nested translations (the thesis's "
                   "Andy, default); centers: vertices in the humanoid frame, joint centers set")
    p.add_argument("--pivot", choices=("auto", "ratio", "center"), default="auto",
                   help="where a joint is: auto (default: the source's joint centers where it sets them, so "
                   "its animations play as they did, the thesis's ratio rule where it does not), ratio (the "
                   "thesis's rule for every joint) or center (the same as auto)")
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
                   help="a pose, JSON {joint: [x, y, z, angle]}: USD output poses its SkelAnimation, X3D output its "
                   "joints' rotations (default: the rest pose)")
    p.add_argument("--max-decompressed", type=int, metavar="BYTES",
                   help="largest size a .wrl.gz may decompress to (default 512 MiB, or $HANIM_MAX_DECOMPRESSED)")
    p.add_argument("--inline", choices=("keep", "embed", "embed-anywhere"), default="keep",
                   help="keep Inline nodes as they are (default), or embed the content of local Inline files "
                   "(.wrl, .wrl.gz, .x3d, .x3dv, .x3dj; nested, cycle-safe) so it is rebased with its segment: "
                   "embed takes only files inside the model's folder (a warning for each url reaching outside), "
                   "embed-anywhere any local file")
    p.add_argument("--report", action="store_true",
                   help="print one line per joint: number, name, parent, world position, translation, vertices")
    add_common(p)
    return p


def _report(h, stream) -> None:
    mats = h.world_matrices()
    stream.write(f"{'#':>3} {'joint':<16} {'parent':<16} {'world position':<30} {'translation':<30} vertices\n")
    for i, j in enumerate(h.joints()):
        world = (mats[j.name] @ [*j.center, 1.0])[:3]  # the joint's center in the humanoid frame
        parent = j.parent.name if j.parent is not None else "-"
        verts = j.segment.vertex_count if j.segment is not None else 0
        stream.write(f"{i:>3} {j.name:<16} {parent:<16} {format_floats(world.round(6)):<30} "
                     f"{format_floats(j.translation.round(6)):<30} {verts}\n")


def convert(args: argparse.Namespace) -> int:
    files.output_format(args.output)
    size = 0 if args.input == "-" else os.path.getsize(args.input) if os.path.exists(args.input) else 0
    progress = Progress(["read", "rebase", "write"], enabled=size > 4_000_000 and not args.quiet)
    try:
        progress.step("read")
        source = files.read_humanoid(args.input, max_decompressed=args.max_decompressed, inline=args.inline)
        ratios = load_rig(files.read_text(args.rig, "rig file"), args.rig) if args.rig else {}
        for name, value in args.ratio:
            ratios[name] = parse_ratio(name, value, "--ratio")
        options = RebaseOptions(ratios=ratios, pivot=args.pivot, layout=args.layout, joints=args.joints,
                                names=args.names)
        progress.step("rebase")
        result = rebase(source, options)

        note_conversion(result, source, options, __version__)
        progress.step("write")
        files.write_humanoid(result, args.output, x3d_version=args.x3d_version, script=not args.no_script,
                             pose=files.read_pose(args.pose) if args.pose else None)
    finally:
        progress.close()  # on an error too: the error's line is not drawn over
    if args.output != "-" and not args.quiet and not args.report and sys.stderr.isatty():
        # on a terminal, one line of what was written (piped or scripted it says nothing, as before)
        joints = list(result.root.walk())
        vertices = sum(j.segment.vertex_count for j in joints if j.segment is not None)
        print(f"hanim-rebase: wrote {args.output}: {len(joints)} joints, {vertices} vertices", file=sys.stderr)
    if args.report:
        stream = sys.stderr if args.output == "-" else sys.stdout
        _report(result, stream)
        if files.output_format(args.output) == "usd":
            from hanim_tools.exchange.usd_writer import scene_losses

            for what, lines in sorted(scene_losses(result).items()):
                stream.write(f"not in the USD: {len(lines)} {what} (lines {', '.join(map(str, lines[:5]))})\n")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-rebase INPUT -o OUTPUT [options]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args))
    return run_command("hanim-rebase", lambda: convert(args))
