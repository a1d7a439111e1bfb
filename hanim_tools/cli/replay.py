"""hanim-replay: play a frame recording back as a hanim-serve, so clients and the viewer work on it."""

from __future__ import annotations

import argparse
import asyncio
import logging
import time

import numpy as np

from hanim_tools.cli.common import EXIT_OK, add_common, add_secret, run_command, secret_of, setup_logging, until_signalled, verbosity

__all__ = ["parser", "main", "Replayer"]

log = logging.getLogger("hanim_tools")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hanim-replay",
        description="Play a frame recording (hanim-record's .mcap) back as a server: MUTUP clients "
        "(hanim-stream, the viewer, another hanim-record) get its frames and resets at the pace they were "
        "recorded, as from a live hanim-serve, with no sensors at all.",
        epilog="Example: hanim-replay session.mcap --port 7000 --loop",
    )
    p.add_argument("input", help="a recording (.mcap): of frames (served to clients) or of raw sensor "
                   "datagrams (sent to a hanim-serve's sensor ports: --sensor-port)")
    p.add_argument("--to", default="127.0.0.1", help="raw recordings: the host of the hanim-serve (default 127.0.0.1)")
    p.add_argument("--sensor-port", type=int, default=8000,
                   help="raw recordings: its first sensor port (default 8000)")
    p.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=7000, help="TCP control and UDP data port (default 7000)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (default 1: real time)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--start", type=float, help="from this many seconds into the recording")
    p.add_argument("--end", type=float, help="up to this many seconds into the recording")
    p.add_argument("--max-clients", type=int, default=64, help="most clients at once (default 64)")
    add_secret(p, "that clients must prove")
    add_common(p)
    return p


def _window(t: np.ndarray, start: float | None, end: float | None) -> np.ndarray:
    """Which times (s) lie from ``start`` to ``end`` (either open when None)."""
    return (t >= (start or 0.0) - 1e-9) & (t <= (np.inf if end is None else end) + 1e-9)


class Replayer:
    """The frames of a recording, re-sent with fresh sequence numbers and timestamps at their pace."""

    def __init__(self, rec, *, speed: float = 1.0, start: float | None = None, end: float | None = None) -> None:
        from hanim_tools.errors import HanimError

        if not speed > 0:
            raise HanimError(f"--speed must be positive, got {speed}")
        from hanim_tools.recording.mcap_io import sample_times

        t = sample_times(rec)  # as the exporter takes them
        keep = _window(t, start, end)
        if not keep.any():
            raise HanimError(f"no frames between {start} s and {end} s of the recording")
        self.frames = [f for f, k in zip(rec.frames, keep) if k]
        self.times = (t[keep] - t[keep][0]) / speed
        self.resets = {(rec.layout.performer_id(r["performer"]) if r.get("performer") else 0, r["seq"]): r
                       for r in rec.resets}
        self.seqs: dict[int, int] = {}  # each performer numbers its own frames
        self.plays = 0

    async def play(self, server, loop_forever: bool = False) -> None:
        from hanim_tools.mutup import datagrams as D

        while True:
            t0 = time.monotonic()
            for f, t in zip(self.frames, self.times):
                delay = t0 + t - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                pid = f.flags
                seq = self.seqs[pid] = self.seqs.get(pid, 0) + 1
                r = self.resets.get((pid, f.seq))
                if r is not None:
                    server.relay_reset(seq, r["by"] or "hanim-replay", r["kind"], pid)
                server.publish([D.restamp(f.raw, seq, time.time_ns() // 1000)])
            self.plays += 1
            if not loop_forever:
                return


async def _replay_sensors(args) -> int:
    """Send a raw recording's datagrams to a hanim-serve's sensor ports at their recorded pace."""
    import socket

    from hanim_tools.errors import HanimError
    from hanim_tools.recording.mcap_io import read_sensors

    rec = read_sensors(args.input)
    if not rec.datagrams:
        raise HanimError(f"{args.input}: the recording holds no sensor datagrams")
    if not args.speed > 0:
        raise HanimError(f"--speed must be positive, got {args.speed}")
    t = (np.array([d[1] for d in rec.datagrams], dtype=np.int64) - rec.datagrams[0][1]) * 1e-9
    keep = _window(t, args.start, args.end)
    items = [d for d, k in zip(rec.datagrams, keep) if k]
    times = (t[keep] - t[keep][0]) / args.speed if keep.any() else np.zeros(0)
    if not items:
        raise HanimError(f"no datagrams between {args.start} s and {args.end} s of the recording")
    sock = socket.socket(socket.AF_INET6 if ":" in args.to else socket.AF_INET, socket.SOCK_DGRAM)
    sent = errors = 0
    stopped = asyncio.Event()
    from hanim_tools.cli.common import on_signals

    on_signals(stopped.set)
    try:
        while not stopped.is_set():
            t0 = time.monotonic()
            for (k, _, data), when in zip(items, times):
                delay = t0 + when - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                if stopped.is_set():
                    break
                try:
                    sock.sendto(data, (args.to, args.sensor_port + k))
                    sent += 1
                except OSError:
                    errors += 1
            if not args.loop:
                break
    finally:
        sock.close()
    log.info("sent %d sensor datagrams to %s:%d%s", sent, args.to, args.sensor_port,
             f" ({errors} could not be sent)" if errors else "")
    return EXIT_OK


async def _replay(args) -> int:
    from hanim_tools.errors import HanimError
    from hanim_tools.mutup.server import MutupServer, ServerConfig
    from hanim_tools.recording.mcap_io import kind_of, read

    if kind_of(args.input) == "sensors":
        return await _replay_sensors(args)
    rec = read(args.input)
    if not rec.frames:
        raise HanimError(f"{args.input}: the recording holds no frames")
    replayer = Replayer(rec, speed=args.speed, start=args.start, end=args.end)
    cfg = ServerConfig(bind=args.bind, port=args.port, layout="none", names=rec.layout.names,
                       parents=rec.layout.parents, rate_hz=rec.layout.rate, estimator=rec.layout.estimator,
                       max_clients=args.max_clients, secret=secret_of(args),
                       performers=tuple((p["name"], 0) for p in rec.layout.performers) if len(
                           rec.layout.performers) > 1 else ())
    server = MutupServer(cfg)
    try:
        await server.start()
    except OSError as exc:
        raise HanimError(f"cannot listen: {exc.strerror or exc}") from exc
    log.info("replaying %s: %d frames, %.1f s%s", args.input, len(replayer.frames), replayer.times[-1],
             ", looping" if args.loop else "")
    player = asyncio.ensure_future(replayer.play(server, args.loop))
    stop = asyncio.ensure_future(until_signalled())
    await asyncio.wait({player, stop}, return_when=asyncio.FIRST_COMPLETED)
    for task in (player, stop):
        task.cancel()
    if player.done() and not player.cancelled() and player.exception() is None:
        await asyncio.sleep(0.2)  # the last frames leave before the clients are told goodbye
    await server.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """hanim-replay FILE.mcap [--port 7000] [--speed X] [--loop] [--start S] [--end S]."""
    args = parser().parse_args(argv)
    setup_logging(verbosity(args, 1))
    return run_command("hanim-replay", lambda: asyncio.run(_replay(args)))
