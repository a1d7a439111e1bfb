#!/usr/bin/env python3
"""The body on real people's movement: captured clips as the simulator's truth, and a real IMU log.

    python bench/bench_real.py [--seeds 3]

1. Each clip of ../shared/data/motion/bandai (optical motion capture) becomes the simulator's motion
   (hanim-sim --motion CLIP.bvh: retargeted onto Andy, each foot's contact from its height and speed, the
   standing feet locked), then goes through the live pipeline exactly as bench_body's built-in motions do
   (the server's decoders, VQF, hub and body on the simulated datagrams: noise, bias, quantisation,
   mounting; a full reset in the default pose the clip starts from) and is measured against that truth:
   each joint's RMS rotation error once the clip plays, the root's end error as a share of the distance,
   the standing foot's speed and height.
2. The x-io seven-IMU log of ../shared/data/imu (a real person's pelvis, thighs, shanks and feet) goes
   through hanim-export's path (VQF offline, a full reset in the standing start, the body) and is measured
   against what the log holds: each device's turn since the reset against its own onboard orientation's,
   the knees' flexion range, the feet's height while they stand.

Medians over ``--seeds`` sensor-error draws (part 1). It rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools.marg import sim  # noqa: E402
from hanim_tools.motion.evaluate import joint_errors, root_report  # noqa: E402
from hanim_tools.mutup.config import ServerConfig  # noqa: E402
from hanim_tools.mutup.offline import pose_arrays, simulated_frames  # noqa: E402
from hanim_tools.recording.imu import ImuOptions, imu_clip  # noqa: E402
from hanim_tools.recording.load import BLEND, STAND, captured_motion  # noqa: E402
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS, sole_points  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BANDAI = ROOT.parent / "shared" / "data" / "motion" / "bandai"
XIO = ROOT.parent / "shared" / "data" / "imu" / "xio_lower_body"
HOLD = 3.0
J = {n: k for k, n in enumerate(ANDY15_NAMES)}
ANKLES = (J["l_ankle"], J["r_ankle"])
GROUPS = {"root": ["HumanoidRoot"], "hips": ["l_hip", "r_hip"], "knees": ["l_knee", "r_knee"],
          "ankles": ["l_ankle", "r_ankle"], "spine, head": ["vl5", "skullbase"],
          "shoulders": ["l_shoulder", "r_shoulder"], "elbows": ["l_elbow", "r_elbow"], "wrists": ["l_wrist", "r_wrist"]}


def captured(path: Path, seed: int):
    motion = captured_motion(path)
    truth = sim.simulate(sim.held(motion, HOLD), model=sim.SensorModel(seed=seed))
    cfg = ServerConfig(calibration=truth.calibration, status_interval=1e9)
    frames = simulated_frames(truth, cfg, reset_at=HOLD - 0.2)
    p = pose_arrays(frames)
    root = root_report(p["index"], p["local"], p["root"], truth, parents=ANDY15_PARENTS, ankles=ANKLES,
                       soles=sole_points(truth.offsets), rate=truth.rate_hz)
    playing = p["index"] >= int((HOLD + STAND + BLEND) * truth.rate_hz)  # the clip itself, not the lead-in
    joints = joint_errors(p["index"][playing], p["local"][playing], truth.q_local, range(len(ANDY15_NAMES)))
    return root, joints


def clip_rows(seeds: int) -> tuple[list[str], list[str]]:
    root_rows, joint_rows = [], []
    for path in sorted(BANDAI.glob("*.bvh")):
        reps = [captured(path, s) for s in range(seeds)]
        m = {k: statistics.median(r[k] for r, _ in reps) for k in reps[0][0]}
        je = {k: statistics.median(j[k] for _, j in reps) for k in reps[0][1]}
        name = path.stem.replace("dataset-", "")
        share = f" ({100 * m['end_error'] / m['distance']:.1f}%)" if m["distance"] > 1 else ""
        root_rows.append(f"| {name} | {m['distance']:.2f} | {100 * m['end_error']:.1f}{share} | {100 * m['root_rmse']:.1f} "
                         f"| {100 * m['stance_speed_median']:.2f} / {100 * m['stance_speed_p95']:.1f} "
                         f"| {100 * m['stance_height_median']:.2f} / {100 * m['stance_height_p95']:.2f} |")
        groups = [statistics.fmean(je[J[n]] for n in names) for names in GROUPS.values()]
        worst = max(je, key=je.get)
        joint_rows.append(f"| {name} | " + " | ".join(f"{g:.1f}" for g in groups)
                          + f" | {ANDY15_NAMES[worst]} {je[worst]:.1f} |")
    return root_rows, joint_rows


def xio_rows() -> list[str]:
    o = ImuOptions()
    imu_clip(XIO, o)
    r = o.report
    rows = [f"| {name} | {joint} | {r.own_rms[name]:.1f} / {r.own_p95[name]:.1f} | {r.heading_apart[name]:.1f} | "
            f"{r.inclination_apart[name]:.1f} |" for name, joint in r.joints.items()]
    tail = [f"Knee flexion (the shank's turn from the thigh about the side axis, bending back positive): left "
            f"{r.knee_flexion['l'][0]:.0f}° to {r.knee_flexion['l'][1]:.0f}°, right {r.knee_flexion['r'][0]:.0f}° to "
            f"{r.knee_flexion['r'][1]:.0f}°. The feet in stance: {100 * r.stance_height[0]:.2f} cm above the floor in "
            f"the median, {100 * r.stance_height[1]:.2f} cm at the 95th percentile. Reset at {r.reset_at:.2f} s "
            f"(the first still second), {r.rate:g} Hz on the devices' shared clock."]
    return rows, tail


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="sensor-error draws per clip (medians)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if not BANDAI.exists() or not XIO.exists():
        print("needs ../shared/data (motion/bandai and imu/xio_lower_body) beside the checkout", file=sys.stderr)
        return 2
    roots, joints = clip_rows(args.seeds)
    xio, tail = xio_rows()
    lines = ["## The body on real movement", "",
             f"Command: `python bench/bench_real.py --seeds {args.seeds}` on {machine()}.", "",
             "### Captured clips as the simulator's truth", "",
             "Four clips of optical motion capture (Bandai Namco Research Motion Dataset, CC BY-NC 4.0) retargeted",
             "onto Andy, simulated (sensor noise, bias, quantisation, mounting) and solved by the live pipeline with",
             "a full reset in the default pose the motion starts from (1 s standing, 1 s into the clip's first",
             "pose), as bench_body does for the built-in motions; medians over the seeds. Targets: the root's end",
             "within 3% of the distance walked, the stance foot under 2 cm/s, joint angles within 5° RMS.", "",
             "| clip | distance (m) | end error, cm | root RMS error, cm | stance foot speed, cm/s (median / p95) "
             "| stance foot height, cm (median / p95) |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"] + roots + [
             "", "Each joint's RMS rotation error against the truth while the clip plays, degrees (the mean of a pair):",
             "", "| clip | " + " | ".join(GROUPS) + " | worst joint |",
             "| --- | " + " | ".join("---:" for _ in GROUPS) + " | --- |"] + joints + [
             "", "### The x-io seven-IMU log (a real person's lower body, 18.6 s)", "",
             "`hanim-export` of `../shared/data/imu/xio_lower_body` (VQF offline, the full reset in the standing start,",
             "the body). Each device's turn since the reset against the turn of its own onboard orientation",
             "(`Quaternion.csv`), RMS / p95; the two estimates' heading apart at the reset, and their inclination",
             "apart (median), in degrees.", "",
             "| device | joint | turn since the reset vs its own, ° (RMS / p95) | heading apart at the reset, ° "
             "| inclination apart, ° |", "| --- | --- | ---: | ---: | ---: |"] + xio + [""] + tail
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section("bench_real", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
