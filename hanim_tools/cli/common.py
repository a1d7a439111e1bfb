"""What every console script shares: option groups, logging, error handling, signals, progress."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from hanim_tools import __version__
from hanim_tools.errors import HanimError

__all__ = [
    "EXIT_OK", "EXIT_USAGE", "run_command", "setup_logging", "add_common", "add_secret", "secret_of",
    "add_http", "on_signals", "until_signalled", "Progress", "stop_processes", "verbosity",
]

EXIT_OK, EXIT_USAGE = 0, 2


def add_common(p: argparse.ArgumentParser, *, quiet: bool = True) -> None:
    """-v/--verbose, -q/--quiet and --version."""
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    if quiet:
        p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def verbosity(args, base: int = 0) -> int:
    return -1 if getattr(args, "quiet", False) else args.verbose + base


def add_secret(p: argparse.ArgumentParser, who: str) -> None:
    p.add_argument("--secret", help=f"shared secret: {who} (HMAC challenge-response; never sent)")
    p.add_argument("--secret-file", help="read the shared secret from a file")


def secret_of(args) -> bytes | None:
    if getattr(args, "secret_file", None):
        from hanim_tools.files import read_bytes

        return read_bytes(args.secret_file, "secret").strip()
    return args.secret.encode() if getattr(args, "secret", None) else None


def add_nats(p: argparse.ArgumentParser) -> None:
    """NATS logins and TLS, for every command that connects to NATS."""
    g = p.add_argument_group("NATS", "credentials and TLS for --publish, --source and --nats (docs/scaling.md)")
    g.add_argument("--nats-user", help="NATS user name")
    g.add_argument("--nats-password", help="NATS password (or $HANIM_NATS_PASSWORD)")
    g.add_argument("--nats-token", help="NATS token (or $HANIM_NATS_TOKEN)")
    g.add_argument("--nats-nkey", metavar="SEED_FILE", help="NKey seed file")
    g.add_argument("--nats-creds", metavar="CREDS_FILE", help="credentials file (user JWT and NKey seed)")
    g.add_argument("--nats-tls-ca", metavar="FILE", help="CA certificates that sign the NATS servers' certificates")
    g.add_argument("--nats-tls-cert", metavar="FILE", help="client certificate, for servers that verify clients")
    g.add_argument("--nats-tls-key", metavar="FILE", help="the client certificate's key")
    g.add_argument("--nats-prefix", default="hanim", help="subject prefix (default hanim: hanim.<performer>.frames)")


def nats_options(args, url: str, name: str):
    """NatsOptions from the command line: ``url`` may list several servers, comma-separated."""
    import os

    from hanim_tools.adapters.natsbus import NatsOptions

    servers = [u.strip() for u in url.split(",") if u.strip()]
    for u in servers:
        if not u.startswith(("nats://", "tls://", "ws://", "wss://")):
            raise HanimError(f"{u!r} is not a NATS URL (nats://HOST:PORT, tls://HOST:PORT)")
    for f in (args.nats_nkey, args.nats_creds, args.nats_tls_ca, args.nats_tls_cert, args.nats_tls_key):
        if f and not os.path.exists(f):
            raise HanimError(f"{f}: no such file")
    return NatsOptions(servers, user=args.nats_user,
                       password=args.nats_password or os.environ.get("HANIM_NATS_PASSWORD"),
                       token=args.nats_token or os.environ.get("HANIM_NATS_TOKEN"), nkey_seed=args.nats_nkey,
                       creds=args.nats_creds, tls_ca=args.nats_tls_ca, tls_cert=args.nats_tls_cert,
                       tls_key=args.nats_tls_key, prefix=args.nats_prefix, name=name)


def add_http(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """--http-host and --http-port of the viewer page."""
    p.add_argument("--http-host", default="127.0.0.1", help=f"{prefix}address of the page (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, default=8080, help=f"{prefix}port of the page (default 8080)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help=f"{prefix}also accept the page's WebSocket from this origin, e.g. https://example.org "
                   "(repeatable; by default only the page's own origin)")


def host_port(text: str) -> tuple[str, int]:
    """argparse type for HOST:PORT (IPv6 as [addr]:port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536 or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def run_command(prog: str, body: Callable[[], int], *extra_errors: type[BaseException]) -> int:
    """Run a console script's body: a user error is one line on stderr and exit status 2."""
    try:
        return body()
    except (HanimError, *extra_errors) as exc:
        text = getattr(exc, "strerror", None) if isinstance(exc, OSError) else None
        print(f"{prog}: error: {text or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK if prog != "hanim-rebase" else 130


def setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity
    name = Path(sys.argv[0]).name or "hanim"
    logging.basicConfig(level=max(level, logging.DEBUG), format=f"{name}: %(levelname)s: %(message)s",
                        stream=sys.stderr)


def on_signals(callback) -> None:
    """Call ``callback`` on SIGINT and SIGTERM (where the loop supports signal handlers)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, callback)
        except (NotImplementedError, RuntimeError):
            pass


async def until_signalled() -> None:
    stop = asyncio.Event()
    on_signals(stop.set)
    await stop.wait()


def stop_processes(procs, timeout: float = 10.0) -> list[int | None]:
    """SIGINT each running process, wait for all, SIGKILL what does not end; their exit codes."""
    procs = [p for p in procs if p is not None]
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes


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
