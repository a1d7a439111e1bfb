#!/usr/bin/env python3
"""The body against the simulator's ground truth: the root through the room, the feet, a jump, fitted
legs, sparse trackers, smoothing and prediction.

    python bench/bench_body.py [--seeds 3]

Every figure goes through the live pipeline (mutup.offline.run_core: the server's decoders, VQF,
hub and body, fed hanim-sim's datagrams with its sensor noise, bias, quantisation and mounting; a
full reset in the default pose after a 3 s hold) or, for the fitted legs, through the raw-recording
pipeline (hanim-calibrate --body-out: VQF's offline estimator, the body, the fit), and is compared
with the simulator's truth (motion.evaluate), never with the code's own output. Medians over
``--seeds`` sensor-error draws. It rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools import quat  # noqa: E402
from hanim_tools.marg import sim  # noqa: E402
from hanim_tools.motion.body import TRACKER_SETS  # noqa: E402
from hanim_tools.motion.evaluate import joint_errors, root_report  # noqa: E402
from hanim_tools.motion.fit import fit_legs  # noqa: E402
from hanim_tools.motion.proportions import BodyDescription  # noqa: E402
from hanim_tools.mutup.config import ServerConfig  # noqa: E402
from hanim_tools.mutup.offline import pose_arrays, simulated_frames  # noqa: E402
from hanim_tools.recording.raw import RawSamples, fuse  # noqa: E402
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS, sole_points  # noqa: E402

HOLD = 3.0
J = {n: k for k, n in enumerate(ANDY15_NAMES)}
ANKLES = (J["l_ankle"], J["r_ankle"])


def session(motion: str, seed: int, *, offsets=None, sensors=None, smoothing=0.0, prediction=0.0):
    """(truth, pose arrays) of a simulated performer through the live server."""
    truth = sim.simulate(sim.held(sim.builtin_motion(motion, offsets), HOLD), model=sim.SensorModel(seed=seed))
    cfg = ServerConfig(calibration=truth.calibration, status_interval=1e9, smoothing=smoothing, prediction=prediction)
    frames = simulated_frames(truth, cfg, sensors=sensors, reset_at=HOLD - 0.2)
    return truth, pose_arrays(frames)


def root_rows(seeds: int) -> list[str]:
    rows = []
    for motion in ("walk", "walk-turns", "crouch", "jump"):
        reps = []
        for seed in range(seeds):
            truth, p = session(motion, seed)
            reps.append(root_report(p["index"], p["local"], p["root"], truth, parents=ANDY15_PARENTS, ankles=ANKLES,
                                    soles=sole_points(truth.offsets), rate=truth.rate_hz))
        m = {k: statistics.median(r[k] for r in reps) for k in reps[0]}
        jump = (f"{100 * m['jump_height']:.1f} / {100 * m['truth_jump_height']:.1f}" if motion == "jump" else "-")
        share = f" ({100 * m['end_error'] / m['distance']:.2f}%)" if m["distance"] > 1 else ""
        rows.append(f"| {motion} | {m['distance']:.2f} | {100 * m['end_error']:.1f}{share}"
                    f" | {100 * m['root_rmse']:.1f} | {100 * m['stance_speed_median']:.2f} / {100 * m['stance_speed_p95']:.2f}"
                    f" | {100 * m['stance_height_median']:.2f} / {100 * m['stance_height_p95']:.2f} | {jump} |")
        print(rows[-1], flush=True)
    return rows


def fit_rows(seeds: int) -> list[str]:
    off = np.array(ANDY15_OFFSETS)
    thigh0, shank0 = np.linalg.norm(off[J["l_knee"]]), np.linalg.norm(off[J["l_ankle"]])
    rows = []
    for scale in (0.9, 1.0, 1.1, 1.2):
        truth_body = BodyDescription(None, {"thigh": thigh0 * scale, "shank": shank0 * scale})
        errs = []
        for seed in range(seeds):
            rec = sim.simulate(sim.held(sim.builtin_motion("walk", truth_body.offsets()), HOLD),
                               model=sim.SensorModel(seed=seed))
            samples = RawSamples(rec.counts.astype(float), np.ones(rec.counts.shape[:2], dtype=bool), rec.rate_hz)
            errs.append(_fit(samples, rec, HOLD - 0.2))
        t = np.median([e[0] for e in errs]) - thigh0 * scale
        s = np.median([e[1] for e in errs]) - shank0 * scale
        rows.append(f"| {scale:.1f} | {100 * thigh0 * scale:.1f} / {100 * shank0 * scale:.1f} | "
                    f"{100 * (t + thigh0 * scale):.1f} / {100 * (s + shank0 * scale):.1f} | {100 * t:+.1f} / {100 * s:+.1f} |")
        print(rows[-1], flush=True)
    return rows


def _fit(samples: RawSamples, rec, reset_at: float) -> tuple[float, float]:
    """hanim-calibrate --body-out's pipeline on in-memory samples: VQF offline, Andy's body, the fit."""
    from hanim_tools.motion.body import Body
    from hanim_tools.motion.root import RootOptions

    q, speed, force = fuse(samples, rec.calibration, "vqf-offline")
    default = BodyDescription().offsets()
    body = Body(ANDY15_NAMES, ANDY15_PARENTS, default, rate=rec.rate_hz, root_options=RootOptions(rolling=False))
    r = int(reset_at * rec.rate_hz)
    body.reset(q[r])
    world, contact = [], []
    for i in range(r, len(q)):
        pose = body.solve(q[i], None, 1.0 / rec.rate_hz, speed[i], force[i])
        world.append(pose.world)
        contact.append(pose.contact)
    legs = [(J[f"{s}_hip"], J[f"{s}_knee"], J[f"{s}_ankle"]) for s in ("l", "r")]
    fit = fit_legs(np.array(world), body.earth_to_world(force[r:, 0]), np.array(contact), parents=ANDY15_PARENTS,
                   offsets=default, legs=legs, soles=sole_points(default), rate=rec.rate_hz)
    return fit.thigh, fit.shank


def sparse_rows(seeds: int) -> list[str]:
    rows = []
    for name, joints in TRACKER_SETS.items():
        sensors = sorted(J[n] for n in joints)
        inferred = [k for k in range(15) if k not in sensors]
        errs, reps = [], []
        for seed in range(seeds):
            truth, p = session("walk", seed, sensors=sensors)
            errs.append(joint_errors(p["index"], p["local"], truth.q_local, range(15)))
            reps.append(root_report(p["index"], p["local"], p["root"], truth, parents=ANDY15_PARENTS, ankles=ANKLES,
                                    soles=sole_points(truth.offsets), rate=truth.rate_hz))
        per = {k: statistics.median(e[k] for e in errs) for k in range(15)}
        worn = statistics.median(per[k] for k in sensors)
        text = ", ".join(f"{ANDY15_NAMES[k]} {per[k]:.1f}" for k in inferred) or "-"
        end = statistics.median(r["end_error"] for r in reps)
        rows.append(f"| {name} ({len(sensors)}) | {worn:.2f} | {text} | {100 * end:.1f} |")
        print(rows[-1], flush=True)
    return rows


def _delay(a: np.ndarray, b: np.ndarray, most: int = 40) -> int:
    """The shift (samples) by which ``b`` lags ``a`` best: the smallest RMS angle between them."""
    errs = [np.sqrt(np.mean(quat.angle_between(a[: len(a) - d], b[d:]) ** 2)) for d in range(most)]
    return int(np.argmin(errs))


def filter_rows(seeds: int) -> list[str]:
    rows = []
    joints = [J[n] for n in ("l_hip", "l_knee", "r_hip", "r_knee", "l_shoulder", "l_elbow")]
    base = {}
    for seed in range(seeds):
        base[seed] = session("walk", seed)
    for smoothing, prediction in ((0.0, 0.0), (0.5, 0.0), (0.8, 0.0), (0.9, 0.0), (0.0, 0.03), (0.0, 0.05),
                                  (0.8, 0.05)):
        delays, jitter, now_err, ahead_err, ahead_raw = [], [], [], [], []
        for seed in range(seeds):
            truth, p0 = base[seed]
            _, p = (truth, p0) if smoothing == prediction == 0 else session("walk", seed, smoothing=smoothing,
                                                                            prediction=prediction)
            n = min(len(p["index"]), len(p0["index"]))
            raw, out = p0["local"][:n, joints], p["local"][:n, joints]
            delays.append(np.mean([_delay(raw[:, k], out[:, k]) for k in range(len(joints))]) * 10.0)  # ms at 100 Hz
            # jitter: the RMS angle of each joint's second difference (what a viewer sees as shake)
            def shake(x):
                return np.sqrt(np.mean(quat.angle_between(quat.slerp(x[:-2], x[2:], 0.5), x[1:-1]) ** 2))
            jitter.append(np.mean([shake(out[:, k]) / shake(raw[:, k]) for k in range(len(joints))]))
            idx = p["index"][:n]
            step = int(round(prediction * truth.rate_hz))
            ok = idx + step < len(truth.t)
            t_now = truth.q_local[idx[ok]][:, joints]
            t_ahead = truth.q_local[idx[ok] + step][:, joints]
            now_err.append(np.degrees(np.sqrt(np.mean(quat.angle_between(out[ok], t_now) ** 2))))
            ahead_err.append(np.degrees(np.sqrt(np.mean(quat.angle_between(out[ok], t_ahead) ** 2))))
            ahead_raw.append(np.degrees(np.sqrt(np.mean(quat.angle_between(raw[ok], t_ahead) ** 2))))
        med = statistics.median
        ahead = f"{med(ahead_err):.2f} (unpredicted {med(ahead_raw):.2f})" if prediction else "-"
        rows.append(f"| {smoothing:g} | {1000 * prediction:g} | {med(delays):.0f} | {med(jitter):.2f} | "
                    f"{med(now_err):.2f} | {ahead} |")
        print(rows[-1], flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="sensor-error draws per figure (medians)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    lines = ["## The body against ground truth", "",
             f"Command: `python bench/bench_body.py --seeds {args.seeds}` on {machine()}. The live pipeline (the",
             "server's decoders, VQF, hub and body on hanim-sim's datagrams: noise, bias, quantisation, mounting;",
             "a full reset after 3 s standing), compared with the simulator's truth; medians over the seeds.", "",
             "### The root and the feet", "",
             "Targets: after 10 m of walking the root within 2% of the distance (0.2 m); the standing foot's",
             "horizontal speed at most 1 cm/s in the median; the feet within 1 cm of the floor in stance; a jump's",
             "height within 3 cm. Speed and height are of each foot's lowest sole point on the samples the truth",
             "has it standing.", "",
             "| motion | distance (m) | end error, cm | root RMS error, cm | stance foot speed, cm/s (median / p95) "
             "| stance foot height, cm (median / p95) | jump height, cm (got / truth) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines += root_rows(args.seeds)
    lines += ["", "### Fitted legs (hanim-calibrate --body-out)", "",
              "A simulated performer whose thighs and shanks are the scale times Andy's walks 17 s; the raw samples",
              "go through VQF's offline estimator, Andy's body and the fit. Target: thigh and shank within 2 cm at",
              "scale 1.1.", "",
              "| leg scale | truth thigh / shank, cm | fitted, cm | error, cm |", "| ---: | ---: | ---: | ---: |"]
    lines += fit_rows(args.seeds)
    lines += ["", "### Fewer trackers than joints", "",
              "The walk with only a tracker set's sensors sending (docs/body.md has the sets and the rules): the",
              "RMS rotation error of the joints with a sensor (median over them) and of each inferred joint, in",
              "degrees, against the truth's joint rotations; and the walk's end error.", "",
              "| set (sensors) | joints with a sensor, ° | inferred joints, ° | end error, cm |",
              "| --- | ---: | --- | ---: |"]
    lines += sparse_rows(args.seeds)
    lines += ["", "### Smoothing and prediction", "",
              "`hanim-serve --smoothing A --prediction S` on the walk: the delay the filter adds (the shift that best",
              "lines its output up with the unfiltered pose, hips, knees, left arm), the shake left (the RMS second",
              "difference of each joint's rotation, over the unfiltered one's), the RMS error against the truth at the",
              "same instant and, with prediction, against the truth S seconds later (what a viewer S seconds behind",
              "needs), beside the unpredicted pose's error against that.", "",
              "| smoothing | prediction, ms | added delay, ms | shake left | error now, ° | error S ahead, ° |",
              "| ---: | ---: | ---: | ---: | ---: | --- |"]
    lines += filter_rows(args.seeds)
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_body", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
