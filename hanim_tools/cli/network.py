"""Options and signals of the commands that connect: secrets, NATS, the page's HTTP address, SIGINT/SIGTERM.

Apart from :mod:`.common` so that the conversion commands import no asyncio or network library.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal

from hanim_tools.adapters.natsbus import NatsOptions
from hanim_tools.errors import HanimError
from hanim_tools.files import read_bytes

__all__ = ["add_secret", "secret_of", "add_nats", "nats_options", "nats_password", "add_http", "host_port", "on_signals",
           "signalled", "until_signalled"]


def add_secret(p: argparse.ArgumentParser, who: str) -> None:
    p.add_argument("--secret", help=f"shared secret: {who} (HMAC challenge-response; never sent)")
    p.add_argument("--secret-file", help="read the shared secret from a file")


def secret_of(args) -> bytes | None:
    if getattr(args, "secret_file", None):
        return read_bytes(args.secret_file, "secret").strip()
    return args.secret.encode() if getattr(args, "secret", None) else None


def add_nats(p: argparse.ArgumentParser) -> None:
    """NATS logins and TLS, for every command that connects to NATS."""
    g = p.add_argument_group("NATS", "credentials and TLS of the NATS connection (docs/scaling.md)")
    g.add_argument("--nats-user", help="NATS user name")
    g.add_argument("--nats-password", help="NATS password (or $HANIM_NATS_PASSWORD)")
    g.add_argument("--nats-token", help="NATS token (or $HANIM_NATS_TOKEN)")
    g.add_argument("--nats-nkey", metavar="SEED_FILE", help="NKey seed file")
    g.add_argument("--nats-creds", metavar="CREDS_FILE", help="credentials file (user JWT and NKey seed)")
    g.add_argument("--nats-tls-ca", metavar="FILE", help="CA certificates that sign the NATS servers' certificates")
    g.add_argument("--nats-tls-cert", metavar="FILE", help="client certificate, for servers that verify clients")
    g.add_argument("--nats-tls-key", metavar="FILE", help="the client certificate's key")
    g.add_argument("--nats-prefix", default="hanim", help="subject prefix (default hanim: hanim.<performer>.frames)")
    g.add_argument("--nats-key", metavar="FILE",
                   help="a key shared by an origin and its edges (16 bytes or more; or $HANIM_NATS_KEY): the origin "
                   "signs what it publishes, edges and --nats subscribers take only what it signed, and the origin "
                   "takes only signed reset requests (docs/scaling.md)")


def nats_options(args, url: str, name: str):
    """NatsOptions from the command line: ``url`` may list several servers, comma-separated."""
    servers = [u.strip() for u in url.split(",") if u.strip()]
    for u in servers:
        if not u.startswith(("nats://", "tls://", "ws://", "wss://")):
            raise HanimError(f"{u!r} is not a NATS URL (nats://HOST:PORT, tls://HOST:PORT)")
    for f in (args.nats_nkey, args.nats_creds, args.nats_tls_ca, args.nats_tls_cert, args.nats_tls_key):
        if f and not os.path.exists(f):
            raise HanimError(f"{f}: no such file")
    key = read_bytes(args.nats_key, "NATS key").strip() if args.nats_key else (
        os.environ.get("HANIM_NATS_KEY", "").encode() or None)
    if key is not None and len(key) < 16:
        raise HanimError("the NATS key needs 16 bytes or more")
    return NatsOptions(servers, key=key, user=args.nats_user,
                       password=nats_password(args),
                       token=args.nats_token or os.environ.get("HANIM_NATS_TOKEN"), nkey_seed=args.nats_nkey,
                       creds=args.nats_creds, tls_ca=args.nats_tls_ca, tls_cert=args.nats_tls_cert,
                       tls_key=args.nats_tls_key, prefix=args.nats_prefix, name=name)


def nats_password(args) -> str | None:
    """--nats-password, else $HANIM_NATS_PASSWORD (None: neither)."""
    return args.nats_password or os.environ.get("HANIM_NATS_PASSWORD")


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


def on_signals(callback) -> None:
    """Call ``callback`` on SIGINT and SIGTERM (where the loop supports signal handlers)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, callback)
        except (NotImplementedError, RuntimeError):
            pass


def signalled() -> asyncio.Event:
    """An event set on SIGINT or SIGTERM, from now on: a service takes it before it starts listening, so
    a signal that comes while it starts (once it has said it listens, say) still stops it cleanly."""
    stop = asyncio.Event()
    on_signals(stop.set)
    return stop


async def until_signalled() -> None:
    await signalled().wait()
