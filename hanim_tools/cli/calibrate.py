"""hanim-calibrate: fit every MARG sensor of a raw recording into one calibration file."""

from __future__ import annotations

import argparse
from pathlib import Path

from hanim_tools import files
from hanim_tools.cli.common import EXIT_OK, add_common, run_command, setup_logging, verbosity
from hanim_tools.marg.calibration import dumps, fit_recording

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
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
    add_common(p)
    return p


def calibrate(args: argparse.Namespace) -> int:
    cal, fits = fit_recording(files.read_bytes(args.recording, "recording"), args.rate, field_ut=args.field_ut,
                              gravity=args.gravity, still_seconds=args.still_seconds, where=args.recording)
    if not args.quiet:
        for f in fits:
            print(f"sensor {f.sensor:2d}: {f.samples} samples ({f.still} still), |acc| spread "
                  f"{100 * f.acc_spread:.2f}%, |mag| spread {100 * f.mag_spread:.2f}%")
    cal.source = Path(args.recording).name
    files.write_bytes(args.output, dumps(cal).encode())
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-calibrate RECORDING -o calibration.json."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args))
    return run_command("hanim-calibrate", lambda: calibrate(args))
