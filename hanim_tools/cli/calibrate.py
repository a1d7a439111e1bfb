"""hanim-calibrate: fit every MARG sensor of a raw recording into one calibration file, or the performer's
legs from a raw recording of them walking into a body description."""

from __future__ import annotations

import argparse
from pathlib import Path

from hanim_tools import files
from hanim_tools.cli.common import (
    seconds,
    EXIT_OK,
    add_body,
    add_common,
    body_of,
    rate_hz,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import dumps, fit_recording

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-calibrate",
        description="Fit each MARG sensor's calibration (gyroscope bias from a still period; "
        "accelerometer and magnetometer bias, scale and misalignment by ellipsoid fits) from a raw "
        "recording in which the sensors are turned through many orientations, and write one "
        "calibration file for all sensors.",
        epilog="Examples: hanim-sim --motion calibration --no-send --raw cal.raw && "
        "hanim-calibrate cal.raw -o calibration.json; hanim-sim --motion walk --hold 3 --no-send --raw walk.raw && "
        "hanim-calibrate walk.raw --calibration calibration.json --body-out body.json",
    )
    p.add_argument("recording", help="raw MARG byte stream (either layout), e.g. from hanim-sim --raw, or (with "
                   "--body-out) hanim-record --sensor-port's .mcap")
    p.add_argument("-o", "--output", help="calibration file to write (JSON)")
    body = p.add_argument_group("the performer's legs (docs/body.md)")
    body.add_argument("--body-out", metavar="FILE.json",
                      help="fit the thigh and shank lengths from the recording (30 s or more of walking, after a "
                      "second standing still in the default pose) and write the body description")
    body.add_argument("--calibration", metavar="FILE.json",
                      help="with --body-out: the sensors' calibration (default nominal)")
    body.add_argument("--reset-at", type=seconds, metavar="S",
                      help="with --body-out: when the performer stood in the default pose (default: the first "
                      "still second)")
    add_body(body, "with --body-out: the performer's")
    p.add_argument("--rate", type=rate_hz, default=100.0, help="sample rate of the recording (default 100)")
    p.add_argument("--field-ut", type=float, default=50.0, help="local magnetic field strength in uT (default 50)")
    p.add_argument("--gravity", type=float, default=9.80665, help="local gravity in m/s^2")
    p.add_argument("--still-seconds", type=float, default=1.0, help="length of the still window for the gyro bias")
    add_common(p)
    return p


def calibrate(args: argparse.Namespace) -> int:
    if not args.output and not args.body_out:
        raise HanimError("nothing to write: give -o (the sensors' calibration) or --body-out (the legs)")
    if args.body_out:
        from hanim_tools.recording.raw import fit_body

        desc, fit = fit_body(args.recording, files.read_calibration(args.calibration), reset_at=args.reset_at,
                             body=body_of(args), rate=args.rate)
        if not args.quiet:
            print(f"thigh {fit.thigh:.3f} m, shank {fit.shank:.3f} m from {fit.samples} standing samples "
                  f"(residual {fit.residual:.3f} m/s²)")
        files.write_bytes(args.body_out, desc.dumps().encode())
    if not args.output:
        return EXIT_OK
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
