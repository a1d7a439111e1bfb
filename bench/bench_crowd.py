#!/usr/bin/env python3
"""Joining in crowds: 1,000 clients that connect within one second, and again after a server restart.

One hanim-serve, and ``--workers`` processes holding the clients: the real ``MutupClient`` (its
handshake, its answer to a busy server, its jittered backoff), each starting at a random moment
within the first second. A client is *in* when its handshake is done and it streams (the server has
no sensors here: a thousand Python receivers of 100 frames a second would take the two cores
themselves, and the figure would be theirs). Measured: how long until every client is in, the share in within 5 s, and how
many were told to wait (busy) on the way. Then the server is killed and started again on the same
ports, and the same clients, reconnecting on their own, are timed until all stream again.

All the clients come from one address (loopback), so the server runs with its per-address limits
raised to the crowd's size (one machine's clients would otherwise be held to 16 logged in, and 4
logging in); the pre-login pool has its default size for the client limit (a quarter of it, 252 for
1,000 clients: ``ServerConfig.pending_pool``), as a crowd from many addresses would meet it. ``--load N``
runs N busy loops beside it.

Run ``python bench/bench_crowd.py``; it rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools.adapters.serving import raise_file_limit  # noqa: E402
from hanim_tools.mutup.config import ServerConfig  # noqa: E402
from hanim_tools.processes import stop_processes  # noqa: E402

BIN = Path(sys.executable).parent


def worker(port: int, count: int, stamp: str) -> int:
    """``count`` clients, each starting within the first second; prints one JSON line per phase: when
    each got its first frame (seconds from the phase's start), then waits for 'restart' on stdin."""
    from hanim_tools.mutup.client import MutupClient

    async def main() -> None:
        loop = asyncio.get_running_loop()
        clients = [MutupClient("127.0.0.1", port, name=f"crowd{k}", max_backoff=1.0) for k in range(count)]
        phase = {"start": float(stamp), "got": {}}

        async def run(k: int, c: MutupClient) -> None:
            await asyncio.sleep(random.random())
            async for _ in c.frames():
                pass

        tasks = [asyncio.ensure_future(run(k, c)) for k, c in enumerate(clients)]
        for _ in range(2):
            while len(phase["got"]) < count and time.time() - phase["start"] < 30:
                await asyncio.sleep(0.01)
                for k, c in enumerate(clients):
                    if c.connected.is_set() and k not in phase["got"]:
                        phase["got"][k] = time.time() - phase["start"]
            busy = sum(c.stats.busy for c in clients)
            print(json.dumps({"in": sorted(phase["got"].values()), "busy": busy}), flush=True)
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line.strip():
                break
            phase = {"start": float(line), "got": {}}  # the restart's moment: time again until all stream
            for c in clients:
                c.stats.busy = 0
        for t in tasks:
            t.cancel()
        await asyncio.gather(*(c.close() for c in clients), return_exceptions=True)

    asyncio.run(main())
    return 0


def _serve(args) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(args.port), "--sensor-port", str(args.port + 100),
                             "--layout", "frame",
                             "--max-clients", str(args.clients + 10), "--per-address", str(args.clients + 10),
                             "--pending-per-address", str(_pool(args)), "--status-interval", "3600", "-q"])


def _pool(args) -> int:
    """The pre-login pool of a server for this crowd (its default for the client limit)."""
    return ServerConfig(max_clients=args.clients + 10).pending_pool()


def _phase(workers: list, n: int) -> dict:
    got, busy = [], 0
    for w in workers:
        line = json.loads(w.stdout.readline())
        got += line["in"]
        busy += line["busy"]
    got.sort()
    return {"in": len(got), "all_in": got[-1] if len(got) == n else float("nan"),
            "within_5": sum(t <= 5.0 for t in got) / n, "busy": busy}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--worker":
        return worker(int(argv[1]), int(argv[2]), argv[3])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--port", type=int, default=26000)
    ap.add_argument("--load", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    raise_file_limit(65536)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    serve = _serve(args)
    workers = []
    try:
        time.sleep(2.0)
        start = time.time()
        per = args.clients // args.workers
        workers = [subprocess.Popen([sys.executable, __file__, "--worker", str(args.port), str(per), str(start)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                   for _ in range(args.workers)]
        n = per * args.workers
        first = _phase(workers, n)
        stop_processes([serve])
        time.sleep(0.5)
        serve = _serve(args)
        again = time.time()
        for w in workers:
            w.stdin.write(f"{again}\n")
            w.stdin.flush()
        second = _phase(workers, n)
    finally:
        for w in workers:
            try:
                w.stdin.close()
            except OSError:
                pass
        stop_processes([*workers, serve, *busy])
    rows = [("1,000 at once" if n == 1000 else f"{n} at once", first), ("after a restart", second)]
    for name, r in rows:
        print(f"{name}: {r['in']}/{n} in, all in at {r['all_in']:.2f} s, {100 * r['within_5']:.1f}% within 5 s, "
              f"{r['busy']} told to wait", flush=True)
    if not args.no_write:
        load = f", with {args.load} busy loop(s) beside it" if args.load else ""
        table = "\n".join(f"| {name} | {r['in']:,} / {n:,} | {r['all_in']:.2f} s | {100 * r['within_5']:.1f}% | "
                          f"{r['busy']:,} |" for name, r in rows)
        met = all(r["within_5"] == 1.0 for _, r in rows)
        write_section("bench_crowd" + (f"_load{args.load}" if args.load else ""),
                      f"## Joining in crowds{load}\n\n"
                      f"Command: `python bench/bench_crowd.py{' --load %d' % args.load if args.load else ''}` on "
                      f"{machine()}; {args.workers} client processes of the real MutupClient, each client starting "
                      "within the first second; *in*: streaming (a server without sensors). All from one address, so the "
                      f"per-address limits are raised to the crowd; the pre-login pool has its default, {_pool(args)} "
                      "places (a quarter of the client limit).\n\n"
                      "| crowd | in | all in after | within 5 s | told to wait (busy) |\n"
                      "| --- | ---: | ---: | ---: | ---: |\n" + table + "\n\n"
                      f"Target, every client in within 5 s (the ones that wait told so and retried with backoff and "
                      f"jitter): {'met' if met else '**not met**'}.\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
