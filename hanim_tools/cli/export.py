"""hanim-export: a recording (or hanim-sim ground truth) as motion on a humanoid: BVH, X3D, USD, glTF."""

from __future__ import annotations

import argparse
import logging
import time

from hanim_tools import files
from hanim_tools.cli.common import (
    seconds,
    EXIT_OK,
    Progress,
    add_body,
    add_common,
    body_of,
    nonnegative,
    rate_hz,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.errors import HanimError
from hanim_tools.export import ExportOptions, export_to
from hanim_tools.export.skeleton import BONE_NAMES, REST_POSES
from hanim_tools.motion.bvh_reader import UNITS
from hanim_tools.recording.imu import AXES, ImuOptions
from hanim_tools.recording.load import MOTION, BvhOptions, RawOptions, load_clip, motion_humanoid, read_mapping
from hanim_tools.recording.raw import RAW_ESTIMATORS

__all__ = ["parser", "main"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-export",
        description="Turn a recording (hanim-record's .mcap), captured motion (.bvh, retargeted) or hanim-sim "
        "ground truth (.npz) into motion on a humanoid, in the format the output's extension names: .bvh, .x3d, "
        ".usda/.usdc/.usd, .glb/.gltf.",
        epilog="Examples: hanim-export session.mcap -o session.bvh --unit cm; "
        "hanim-export walk.bvh --humanoid nancy.wrl -o walk.x3d --report",
    )
    p.add_argument("input", help="a frame recording (.mcap), a raw sensor recording (hanim-record --sensor-port's "
                   ".mcap, hanim-sim --raw's stream), captured motion (.bvh) or hanim-sim --out ground truth (.npz)")
    p.add_argument("-o", "--output", required=True, help="the motion file: .bvh, .x3d, .usda, .usdc, .usd, .glb, .gltf")
    p.add_argument("--performer", metavar="NAME", help="a recording of several performers: whose motion (default "
                   "the first)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="keep the frames recorded before the first full reset (the uncalibrated pose; left out "
                   "by default)")
    p.add_argument("--humanoid", metavar="FILE", help="the humanoid to move (any file hanim-rebase reads; "
                   "default the bundled AndyLow, rebased: Andy)")
    p.add_argument("--map", action="append", default=[], metavar="JOINT=CLIP_JOINT|FILE",
                   help="drive a humanoid joint by a joint of the recording of another name (repeatable), or a JSON "
                   "file of them ({\"l_hip\": \"LThigh\", ...}); joints are matched by name otherwise (for BVH "
                   "through the tables of the usual conventions: H-Anim, Unity, Mixamo, CMU, Blender)")
    bvh = p.add_argument_group("captured motion (BVH)")
    bvh.add_argument("--bvh-unit", choices=sorted(UNITS), help="the unit of the file's lengths (default: by the "
                     "rule in docs/body.md, from the skeleton's limbs)")
    bvh.add_argument("--bvh-rest", default="auto", metavar="auto|rest|FRAME",
                     help="the source pose aligned with the humanoid's default pose: its rest pose, a frame number, "
                     "or auto (default: the rest pose when it is a person's, else the frame nearest the humanoid's)")
    bvh.add_argument("--report", action="store_true", help="print which joints were matched, dropped and inferred "
                     "(BVH), or how each device's fused orientation compares with its own (IMU logs)")
    p.add_argument("--rate", type=rate_hz, help="resample to this rate in Hz (default: the recording's)")
    p.add_argument("--start", type=float, help="from this many seconds into the recording")
    p.add_argument("--end", type=float, help="up to this many seconds into the recording")
    p.add_argument("--tolerance", type=nonnegative, default=0.0, metavar="DEG",
                   help="keyframe reduction: keep only the samples needed to stay within DEG degrees of every "
                   "sample (X3D 3.3, USD, glTF; BVH and HAnimMotion keep every frame); default 0, every sample")
    p.add_argument("--unit", choices=("m", "cm"), default="m", help="BVH: offsets and positions in m or cm")
    p.add_argument("--x3d-version", choices=("4.0", "3.3"), default="4.0",
                   help="X3D: 4.0 writes an HAnimMotion, 3.3 a TimeSensor and OrientationInterpolators")
    p.add_argument("--rest", choices=REST_POSES, default="model",
                   help="BVH, glTF: the rest pose written: the humanoid's default pose (model) or the T-pose that "
                   "Blender's, Mixamo's and Unity's retargeting expect (tpose)")
    p.add_argument("--names", choices=BONE_NAMES, default="hanim",
                   help="BVH, glTF: name the joints as H-Anim does (hanim) or as Unity's HumanBodyBones (unity)")
    raw = p.add_argument_group("raw sensor recordings")
    raw.add_argument("--estimator", choices=RAW_ESTIMATORS, default="vqf-offline",
                     help="how the sensors are fused: vqf-offline (default: VQF looking ahead, as only a recording "
                     "allows), vqf (the live server's) or quest (the thesis's)")
    raw.add_argument("--calibration", metavar="FILE.json", help="the sensors' calibration (default nominal)")
    raw.add_argument("--reset-at", type=seconds, metavar="S",
                     help="when the performer stood in the default pose (the full reset), seconds into the "
                     "recording (default: the end of the first second in which every sensor keeps still)")
    add_body(raw, "the performer's")
    imu = p.add_argument_group("IMU logs (an x-io log folder, or the generic IMU CSV of docs/recording.md)")
    imu.add_argument("--sensor-map", action="append", default=[], metavar="DEVICE=JOINT|FILE",
                     help="put a device (by its name or serial) on a joint (repeatable), or a JSON file of them; "
                     "by default a device's name says its joint (\"Left Upper Leg\" -> l_hip)")
    imu.add_argument("--forward", choices=sorted(AXES), default="-z",
                     help="the pelvis sensor's axis that points forward (default -z, as x-io's examples wear it)")
    add_common(p)
    return p


def _export(args) -> int:
    MOTION.writer(args.output)  # an unknown format is said before the input is read
    mapping = read_mapping(args.map)
    t0 = time.perf_counter()
    raw = RawOptions(files.read_calibration(args.calibration), args.estimator, args.reset_at, body_of(args))
    bvh = BvhOptions(unit=args.bvh_unit, mapping=mapping, reference=_reference(args.bvh_rest))
    imu = ImuOptions(mapping=read_mapping(args.sensor_map), reset_at=args.reset_at, forward=args.forward,
                     estimator=args.estimator if args.estimator != "quest" else "vqf-offline", body=body_of(args))
    # On a terminal, a line says which stage a long export is in and for how long (none with -q or piped).
    with Progress(["humanoid", "read", "write"], enabled=not args.quiet) as bar:
        bar.step("humanoid")
        h = motion_humanoid(args.humanoid)
        bar.step("read")
        clip = load_clip(args.input, args.performer, uncalibrated=args.uncalibrated, raw=raw, onto=h, bvh=bvh,
                         imu=imu)
        if bvh.report is not None:
            mapping = {}  # the retargeting has put the clip on the humanoid's joints
        for report in (bvh.report, imu.report):
            if report is not None and args.report:
                print("\n".join(report.lines()), flush=True)
        options = ExportOptions(rate=args.rate, start=args.start, end=args.end, tolerance_deg=args.tolerance,
                                unit=args.unit, x3d_version=args.x3d_version, mapping=mapping, rest=args.rest,
                                names=args.names)
        bar.step("write")
        files.write_streamed(args.output, lambda out, _: export_to(clip, h, args.output, out, options))
    log.info("%s: %d frames (%.1f s at %g Hz) in %.2f s", args.output, clip.frames, clip.duration, clip.rate,
             time.perf_counter() - t0)
    return EXIT_OK


def _reference(text: str):
    if text in ("auto", "rest"):
        return text
    try:
        return int(text)
    except ValueError:
        raise HanimError(f"--bvh-rest expects auto, rest or a frame number, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    """hanim-export FILE -o OUT [--humanoid H] [--rate HZ] [--start S] [--end S] [--tolerance DEG]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args))
    return run_command("hanim-export", lambda: _export(args))
