"""Console scripts of the live half: hanim-serve and hanim-stream."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .cli import EXIT_OK, EXIT_USAGE, _setup_logging, run_command
from .errors import HanimError

__all__ = ["serve_main", "stream_main", "view_main", "demo_main"]

log = logging.getLogger("hanim_tools")


def _on_signals(callback) -> None:
    """Call ``callback`` on SIGINT and SIGTERM (where the loop supports signal handlers)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, callback)
        except (NotImplementedError, RuntimeError):
            pass


async def _until_signalled() -> None:
    stop = asyncio.Event()
    _on_signals(stop.set)
    await stop.wait()


def _secret(args) -> bytes | None:
    if getattr(args, "secret_file", None):
        try:
            return Path(args.secret_file).read_bytes().strip()
        except OSError as exc:
            raise HanimError(f"{args.secret_file}: cannot read the secret: {exc.strerror}") from exc
    return args.secret.encode() if getattr(args, "secret", None) else None


def _raise_file_limit(want: int) -> None:
    """Each client holds a TCP socket; raise the soft descriptor limit toward what --max-clients needs."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        target = want if hard == resource.RLIM_INFINITY else min(want, hard)
        if soft != resource.RLIM_INFINITY and soft < target:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ImportError, ValueError, OSError) as exc:
        log.warning("cannot raise the open-file limit: %s", exc)


def serve_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-serve",
        description="The MUTUP server: read MARG sensors over UDP, calibrate, estimate each sensor's "
        "orientation, and stream the latest frame of all sensors to many clients (a TCP control "
        "link and a UDP data link each).",
        epilog="Example: hanim-serve --calibration calibration.json (with hanim-sim in another terminal)",
    )
    p.add_argument("--bind", default="127.0.0.1", help="address for the client port (default 127.0.0.1; "
                   "0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=7000, help="client port, TCP control and UDP data (default 7000)")
    p.add_argument("--sensor-port", type=int, default=8000, help="first sensor UDP port (default 8000)")
    p.add_argument("--layout", choices=("sensor", "frame"), default="sensor",
                   help="sensor: one port per sensor (8000+N); frame: one 15-channel stream")
    p.add_argument("--sensor-source", action="append", default=[], metavar="ADDR",
                   help="accept sensor data only from this address (repeatable; default 127.0.0.1 and ::1)")
    p.add_argument("--calibration", metavar="FILE.json", help="the sensors' calibration file (default nominal)")
    p.add_argument("--estimator", choices=("vqf", "quest"), default="vqf", help="orientation estimator (default vqf)")
    p.add_argument("--rate", type=float, default=100.0, help="sensor sample rate in Hz (default 100)")
    p.add_argument("--max-clients", type=int, default=64, help="client limit; more get a 'busy' answer")
    p.add_argument("--per-address", type=int, default=16, help="connection limit per client address")
    p.add_argument("--handshake-timeout", type=float, default=5.0, help="seconds to finish the handshake")
    p.add_argument("--secret", help="shared secret: clients must prove it (HMAC challenge-response)")
    p.add_argument("--secret-file", help="read the shared secret from a file")
    p.add_argument("--multicast", metavar="GROUP",
                   help="also send every frame to this multicast group, on the client port + 1 (LANs)")
    p.add_argument("--status-interval", type=float, default=5.0, help="seconds between status lines")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


async def _serve(args) -> int:
    from .marg.calibration import loads
    from .mutup.server import MutupServer, ServerConfig

    cal = None
    if args.calibration:
        try:
            cal = loads(Path(args.calibration).read_text(encoding="utf-8"), args.calibration)
        except OSError as exc:
            raise HanimError(f"{args.calibration}: cannot read: {exc.strerror}") from exc
    cfg = ServerConfig(
        bind=args.bind, port=args.port, sensor_port=args.sensor_port, layout=args.layout,
        sensor_sources=tuple(args.sensor_source) or ("127.0.0.1", "::1"), calibration=cal,
        estimator=args.estimator, rate_hz=args.rate, max_clients=args.max_clients, per_address=args.per_address,
        handshake_timeout=args.handshake_timeout, secret=_secret(args), status_interval=args.status_interval,
        multicast=args.multicast,
    )
    _raise_file_limit(2 * cfg.max_clients + 64)
    server = MutupServer(cfg)
    try:
        await server.start()
    except OSError as exc:
        raise HanimError(f"cannot listen: {exc.strerror or exc}") from exc
    await _until_signalled()
    log.info("shutting down")
    await server.close()
    return EXIT_OK


def serve_main(argv: list[str] | None = None) -> int:
    """hanim-serve [--port 7000] [--sensor-port 8000] [--calibration FILE] ..."""
    args = serve_parser().parse_args(argv)
    _setup_logging(-1 if args.quiet else max(args.verbose, 0) + 1)
    return run_command("hanim-serve", lambda: asyncio.run(_serve(args)))


def stream_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-stream",
        description="Receive the sensors' orientations from a hanim-serve and turn them into joint "
        "rotations for the nested 15-joint skeleton (c = inverse(parent) x own), as ROUTE updates.",
        epilog="Example: hanim-stream --server 127.0.0.1 --events",
    )
    p.add_argument("--server", required=True, help="host of the hanim-serve")
    p.add_argument("--port", type=int, default=7000, help="its port (default 7000)")
    p.add_argument("--name", default="hanim-stream", help="client name shown by the server")
    p.add_argument("--secret", help="shared secret, if the server asks for one")
    p.add_argument("--secret-file", help="read the shared secret from a file")
    p.add_argument("--events", action="store_true", help="write the joint updates (ROUTE events) to stdout")
    p.add_argument("--format", choices=("text", "jsonl"), default="text",
                   help="text: 'hanim_l_elbow set_rotation x y z angle' per changed joint; jsonl: one object per frame")
    p.add_argument("-o", "--output", help="write the events to a file instead of stdout")
    p.add_argument("--reset", action="store_true",
                   help="pose calibration: once frames flow, take the current pose as the default pose "
                   "(for every client of the server)")
    p.add_argument("--count", type=int, help="stop after this many frames")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--no-reconnect", action="store_true", help="exit when the server goes away")
    p.add_argument("--multicast", action="store_true",
                   help="also receive the frames the server multicasts (if it offers a group)")
    p.add_argument("--view", action="store_true",
                   help="show the avatar in a web page: start a local HTTP and WebSocket server and print its URL")
    p.add_argument("--x3d", metavar="FILE", help="with --view: the humanoid to show (.x3d, or .wrl converted on "
                   "the fly; default the bundled Andy)")
    p.add_argument("--http-host", default="127.0.0.1", help="with --view: address of the page (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, default=8080, help="with --view: port of the page (default 8080)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


async def _stream(args) -> int:
    from .mutup.client import MutupClient
    from .stream import EventWriter, stream

    out = sys.stdout
    if args.output:
        try:
            out = open(args.output, "w", encoding="utf-8")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise HanimError(f"{args.output}: cannot write: {exc.strerror}") from exc
    writer = EventWriter(out, args.format) if args.events else None
    client = MutupClient(args.server, args.port, name=args.name, secret=_secret(args),
                         reconnect=not args.no_reconnect, multicast=args.multicast)
    viewer = None
    if args.view:
        viewer = await _start_viewer(args.x3d, "stream", args.http_host, args.http_port,
                                     on_message=lambda msg: _viewer_request(client, msg))
    start = time.monotonic()
    count = 0
    last_report = start
    _on_signals(asyncio.current_task().cancel)
    try:
        async for f in stream(args.server, args.port, reset=args.reset, client=client):
            count += 1
            if writer is not None:
                writer.write(f)
            if viewer is not None:
                viewer.broadcast({"type": "frame", "seq": f.seq, "counter": f.counter, "t_us": f.timestamp_us,
                                  "rot": np.round(f.rotations, 6).tolist(), "stale": f.stale,
                                  "calibrated": f.calibrated})
            now = time.monotonic()
            if writer is None and now - last_report >= 5.0:
                r = client.receiver
                log.info("frames %d | gaps %d | old %d | bad %d | stale %s | %s", r.received, r.gaps, r.old, r.bad,
                         ",".join(map(str, f.stale)) or "none", "calibrated" if f.calibrated else "uncalibrated")
                last_report = now
            if (args.count and count >= args.count) or (args.duration and now - start >= args.duration):
                break
    except asyncio.CancelledError:
        pass
    finally:
        if out is not sys.stdout:
            out.close()
        if viewer is not None:
            await viewer.close()
    return EXIT_OK


async def _viewer_request(client, msg: dict) -> None:
    if msg.get("type") == "reset":
        await client.request_reset()


async def _start_viewer(model_path: str | None, mode: str, host: str, port: int, on_message=None):
    from .skeleton import ANDY15
    from .viewer.server import ViewerServer, load_model

    data, joints, has_script = load_model(model_path)
    viewer = ViewerServer(data, joints, has_script, mode=mode, host=host, port=port, on_message=on_message,
                          title=Path(model_path).stem if model_path else "Andy")
    viewer.config["frame_joints"] = [s.joint for s in ANDY15]
    try:
        await viewer.start()
    except OSError as exc:
        raise HanimError(f"cannot serve the viewer on {host}:{port}: {exc.strerror or exc}") from exc
    print(f"viewer: {viewer.url}", flush=True)
    return viewer


def view_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-view",
        description="Open a humanoid in the browser viewer (X_ITE), with a control per joint to turn it: "
        "for checking a converted humanoid by eye.",
        epilog="Example: hanim-view Andy.x3d   (then open the printed URL)",
    )
    p.add_argument("file", nargs="?", help="the humanoid: .x3d, or .wrl converted on the fly (default the bundled Andy)")
    p.add_argument("--http-host", default="127.0.0.1", help="address of the page (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, default=8080, help="port of the page (default 8080)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


async def _view(args) -> int:
    viewer = await _start_viewer(args.file, "view", args.http_host, args.http_port)
    await _until_signalled()
    await viewer.close()
    return EXIT_OK


def view_main(argv: list[str] | None = None) -> int:
    """hanim-view [FILE.x3d|FILE.wrl] [--http-port P]."""
    args = view_parser().parse_args(argv)
    _setup_logging(args.verbose)
    return run_command("hanim-view", lambda: asyncio.run(_view(args)))


def stream_main(argv: list[str] | None = None) -> int:
    """hanim-stream --server HOST [--port P] [--events] [--format text|jsonl] [--reset]."""
    args = stream_parser().parse_args(argv)
    _setup_logging(-1 if args.quiet else args.verbose + (0 if args.events else 1))
    return run_command("hanim-stream", lambda: asyncio.run(_stream(args)))


def demo_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-demo",
        description="The whole live system on this machine: hanim-sim (15 simulated sensors) -> hanim-serve -> "
        "hanim-stream --view. Prints the URL of the page where Andy moves.",
    )
    p.add_argument("--motion", default="arm-raise", help="the simulated motion (default arm-raise; also walk, fast)")
    p.add_argument("--port", type=int, default=7000, help="hanim-serve's client port (default 7000)")
    p.add_argument("--sensor-port", type=int, default=8000, help="first sensor port (default 8000)")
    p.add_argument("--http-port", type=int, default=8080, help="port of the page (default 8080)")
    p.add_argument("--x3d", metavar="FILE", help="the humanoid to show (default the bundled Andy)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def demo_main(argv: list[str] | None = None) -> int:
    """hanim-demo: run sim, server and viewer together until Ctrl-C."""
    import subprocess
    import tempfile

    args = demo_parser().parse_args(argv)
    _setup_logging(args.verbose + 1)
    bin_dir = Path(sys.executable).parent
    with tempfile.TemporaryDirectory() as tmp:
        cal = Path(tmp) / "calibration.json"
        # The simulated sensors' own calibration, as hanim-calibrate would fit it.
        if subprocess.run([str(bin_dir / "hanim-sim"), "--no-send", "--calibration-out", str(cal), "-q"]).returncode:
            print("hanim-demo: error: hanim-sim failed", file=sys.stderr)
            return EXIT_USAGE
        serve = subprocess.Popen([str(bin_dir / "hanim-serve"), "--port", str(args.port), "--sensor-port",
                                  str(args.sensor_port), "--calibration", str(cal), "-q"])
        sim = None
        try:
            time.sleep(1.0)
            if serve.poll() is not None:
                print("hanim-demo: error: hanim-serve did not start (is the port in use?)", file=sys.stderr)
                return EXIT_USAGE
            sim = subprocess.Popen([str(bin_dir / "hanim-sim"), "--motion", args.motion, "--loop", "--port",
                                    str(args.sensor_port), "-q"])
            # The motion starts in the H-Anim default pose: the reset calibrates on it.
            stream_args = ["--server", "127.0.0.1", "--port", str(args.port), "--view", "--reset",
                           "--http-port", str(args.http_port)]
            if args.x3d:
                stream_args += ["--x3d", args.x3d]
            print("hanim-demo: open the viewer URL below; Ctrl-C stops everything", flush=True)
            return stream_main(stream_args)
        finally:
            for p in (sim, serve):
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in (sim, serve):
                if p is not None:
                    try:
                        p.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        p.kill()
