"""hanim-demo: the whole live system on this machine (sim -> serve -> the browser viewer)."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hanim_tools.cli.common import (
    add_common,
    run_command,
    setup_logging,
    verbosity,
)
from hanim_tools.cli.stream import main as stream_main
from hanim_tools.errors import HanimError
from hanim_tools.processes import stop_processes

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-demo",
        description="The whole live system on this machine: hanim-sim (15 simulated sensors) -> hanim-serve -> "
        "hanim-stream --view. Prints the URL of the page where Andy moves.",
        epilog="Examples: hanim-demo; hanim-demo --motion walk --port 7100 --sensor-port 8100 --http-port 8180 "
        "(make live PORT=7100 SENSOR_PORT=8100 HTTP_PORT=8180)",
    )
    p.add_argument("--motion", default="arm-raise", help="the simulated motion: a built-in one (default arm-raise; "
                   "also walk, walk-turns, crouch, jump, fast, still) or a captured clip (.bvh)")
    p.add_argument("--port", type=int, default=7000, help="hanim-serve's client port (default 7000)")
    p.add_argument("--sensor-port", type=int, default=8000, help="first sensor port (default 8000)")
    p.add_argument("--http-port", type=int, default=8080, help="port of the page (default 8080)")
    p.add_argument("--x3d", metavar="FILE", help="the humanoid to show (default the bundled Andy)")
    add_common(p)
    return p


def _free(args) -> None:
    """The demo's ports are free, or one line says which is not: with another hanim-serve on its port, the
    demo streamed from that stranger's server and reset it."""
    wanted = [(args.port, socket.SOCK_STREAM, "hanim-serve's client port (--port)"),
              (args.port, socket.SOCK_DGRAM, "hanim-serve's data port (--port)"),
              (args.http_port, socket.SOCK_STREAM, "the page's port (--http-port)")]
    wanted += [(args.sensor_port + k, socket.SOCK_DGRAM, "a sensor port (--sensor-port)") for k in range(15)]
    for port, kind, what in wanted:
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError as exc:
                raise HanimError(f"port {port}, {what}, is in use ({exc.strerror or exc}): another hanim-serve or "
                                 "demo runs; stop it, or give other ports") from None


def _wait_for_port(port: int, serve: subprocess.Popen, timeout: float = 15.0) -> bool:
    """Until hanim-serve takes connections on ``port`` (False: it ended, or not within ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and serve.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _demo(args) -> int:
    bin_dir = Path(sys.executable).parent
    _free(args)
    with tempfile.TemporaryDirectory() as tmp:
        cal = Path(tmp) / "calibration.json"
        # The simulated sensors' own calibration, as hanim-calibrate would fit it.
        # The children run in process groups of their own: Ctrl-C on the terminal reaches hanim-demo
        # alone, which stops them (stop_processes), whatever stage of their start-up they are in.
        if subprocess.run([str(bin_dir / "hanim-sim"), "--no-send", "--calibration-out", str(cal), "-q"],
                          process_group=0).returncode:
            raise HanimError("hanim-sim failed")
        serve = subprocess.Popen([str(bin_dir / "hanim-serve"), "--port", str(args.port), "--sensor-port",
                                  str(args.sensor_port), "--calibration", str(cal), "-q"], process_group=0)
        sim = None
        try:
            if not _wait_for_port(args.port, serve) or serve.poll() is not None:
                raise HanimError(f"hanim-serve did not start (is port {args.port} in use?)")
            # The simulated wearer stands in the H-Anim default pose for the reset's 3 s countdown.
            sim = subprocess.Popen([str(bin_dir / "hanim-sim"), "--motion", args.motion, "--loop", "--hold", "5",
                                    "--port", str(args.sensor_port), "-q"], process_group=0)
            stream_args = ["--server", "127.0.0.1", "--port", str(args.port), "--view", "--reset",
                           "--http-port", str(args.http_port)]
            if args.x3d:
                stream_args += ["--x3d", args.x3d]
            if args.quiet:
                stream_args.append("-q")
            print("hanim-demo: open the viewer URL below; Ctrl-C stops everything", flush=True)
            return stream_main(stream_args)
        finally:
            stop_processes([sim, serve])


def main(argv: list[str] | None = None) -> int:
    """hanim-demo: run sim, server and viewer together until Ctrl-C (at any moment, start-up included)."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    return run_command("hanim-demo", lambda: _demo(args))
