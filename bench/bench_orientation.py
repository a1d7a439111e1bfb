#!/usr/bin/env python3
"""Orientation accuracy of each estimator, on simulated motions and on real BROAD recordings.

Error measures (as BROAD defines them): with the earth-frame error
quaternion e = q_est ⊗ conj(q_true), total = 2 acos|e_w|, heading =
2 atan(|e_z / e_w|), inclination = 2 acos(sqrt(e_w² + e_z²)), each an RMSE in
degrees — over the samples where BROAD's ``movement`` is true, and for the
simulation over all samples after the first 3 s (filter start-up), averaged
over the 15 sensors. Also draws the error over time of each estimator on
one BROAD trial (docs/orientation_error.png).

Run ``python bench/bench_orientation.py``; it rewrites its section of
docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import ROOT, machine, write_section  # noqa: E402
from hanim_tools import quat  # noqa: E402
from hanim_tools.marg import estimate_orientation, sim  # noqa: E402

BROAD = ROOT.parent / "shared" / "data" / "broad"
ESTIMATORS = ("quest", "vqf", "vqf-offline")
PLOT = ROOT / "docs" / "orientation_error.png"


def errors(q_est: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total, heading and inclination error (radians) per sample."""
    e = quat.multiply(q_est, quat.conjugate(q_true))
    w, z = e[..., 0], e[..., 3]
    total = 2 * np.arccos(np.clip(np.abs(w), 0, 1))
    heading = 2 * np.arctan(np.abs(z / np.where(w == 0, 1e-300, w)))
    incl = 2 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0, 1))
    return total, heading, incl


def rmse_deg(x: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(x * x))))


def simulated(motion: str, duration: float) -> dict[str, tuple[float, float, float]]:
    rec = sim.simulate(sim.builtin_motion(motion), duration=duration)
    skip = int(3 * rec.rate_hz)
    out = {}
    for est in ESTIMATORS:
        per = []
        for j in range(15):
            g, a, m = rec.calibration[j].apply(rec.counts[:, j])
            q = estimate_orientation(g, a, m, rate_hz=rec.rate_hz, estimator=est)
            per.append([rmse_deg(e[skip:]) for e in errors(q, rec.q_sensor[:, j])])
        out[est] = tuple(np.mean(per, axis=0))
    return out


def broad(path: Path):
    import h5py

    with h5py.File(path) as f:
        acc, gyr, mag = f["imu_acc"][:], f["imu_gyr"][:], f["imu_mag"][:]
        opt, move, rate = f["opt_quat"][:], f["movement"][:].astype(bool), float(f.attrs["sampling_rate"])
    ok = move & ~np.isnan(opt).any(axis=1)
    res, series = {}, {}
    for est in ESTIMATORS:
        q = estimate_orientation(gyr, acc, mag, rate_hz=rate, estimator=est)
        tot, hd, inc = errors(q[ok], opt[ok])
        res[est] = (rmse_deg(tot), rmse_deg(hd), rmse_deg(inc))
        full = np.full(len(q), np.nan)
        full[ok] = np.degrees(tot)
        series[est] = full
    return res, series, np.arange(len(acc)) / rate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of each simulated motion")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    lines = ["## Orientation accuracy", "",
             f"Command: `python bench/bench_orientation.py --duration {args.duration:g}` on {machine()}.",
             "RMSE in degrees (total / heading / inclination). Simulated: hanim-sim's sensor model (noise,",
             "bias, scale and misalignment errors, 12-bit quantisation, mounting rotations), decoded with the",
             "true calibration, the first 3 s left out, mean over the 15 sensors.", "",
             "| data | " + " | ".join(ESTIMATORS) + " |", "| --- |" + " ---: |" * len(ESTIMATORS)]
    for motion in ("still", "arm-raise", "walk", "fast"):
        res = simulated(motion, args.duration)
        lines.append(f"| simulated {motion} | " + " | ".join("{:.2f} / {:.2f} / {:.2f}".format(*res[e]) for e in ESTIMATORS) + " |")
        print(lines[-1], flush=True)
    trials = sorted(BROAD.glob("*.hdf5"))
    totals = {e: [] for e in ESTIMATORS}
    plot_data = None
    for path in trials:
        res, series, t = broad(path)
        for e in ESTIMATORS:
            totals[e].append(res[e][0])
        lines.append(f"| BROAD {path.stem} | " + " | ".join("{:.2f} / {:.2f} / {:.2f}".format(*res[e]) for e in ESTIMATORS) + " |")
        print(lines[-1], flush=True)
        if "16_" in path.name or plot_data is None:
            plot_data = (path.stem, t, series)
    if trials:
        lines.append("| **BROAD mean total** | " + " | ".join(f"**{np.mean(totals[e]):.2f}**" for e in ESTIMATORS) + " |")
        lines += ["", "Targets: QUEST at most 1° on simulated still data; the default estimator (vqf) at most 2.5°",
                  f"mean total RMSE on the BROAD trials (got {np.mean(totals['vqf']):.2f}°). vqf-offline is VQF's",
                  "offline estimator (it looks ahead), which hanim-export uses for raw recordings: over these",
                  f"{len(trials)} BROAD trials it reaches {np.mean(totals['vqf-offline']):.2f}° mean total RMSE where the live vqf "
                  f"reaches {np.mean(totals['vqf']):.2f}°",
                  "(the issue quotes 1.90° against 2.28° over all 22 BROAD trials; ../shared holds these three).", "",
                  f"![error over time]({PLOT.name})"]
    if plot_data is not None and not args.no_write:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        name, t, series = plot_data
        fig, ax = plt.subplots(figsize=(9, 3.6), dpi=100)
        for est, color in zip(ESTIMATORS, ("tab:red", "tab:blue", "tab:green")):
            ax.plot(t, series[est], lw=0.8, color=color, label=f"{est} (RMSE {rmse_deg(np.radians(series[est][~np.isnan(series[est])])):.1f}°)")
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("total error (°)")
        ax.set_title(f"BROAD {name}: orientation error of each estimator")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right")
        fig.tight_layout()
        fig.savefig(PLOT)
        print(f"wrote {PLOT}")
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_orientation", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
