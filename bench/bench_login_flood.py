#!/usr/bin/env python3
"""An honest client's login beside N connections that say hello and hang up, over and over.

One hanim-serve (no sensors); a second process holds N reconnectors (connect, read the challenge,
send hello, read the welcome, close, again); this one times five logins of the real MutupClient
(connect to streaming), one after the other. Run ``python bench/bench_login_flood.py 80``; it prints
the five times (docs/security.md quotes them).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hanim_tools.mutup import events as E  # noqa: E402
from hanim_tools.mutup import protocol as P  # noqa: E402
from hanim_tools.mutup.client import MutupClient  # noqa: E402
from hanim_tools.processes import stop_processes  # noqa: E402

BIN = Path(sys.executable).parent
PORT = 27000


async def _reconnector(k: int) -> None:
    while True:
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", PORT)
            conn = P.ClientConnection(name=f"flood{k}")
            welcomed = False
            while not welcomed:
                data = await asyncio.wait_for(reader.read(65536), 3)
                if not data:
                    break
                welcomed = any(isinstance(ev, E.Welcome) for ev in conn.receive(data))
                writer.write(conn.data_to_send())
            writer.close()
        except (OSError, asyncio.TimeoutError, ValueError):
            await asyncio.sleep(0.01)


async def _flood(n: int) -> None:
    await asyncio.gather(*(_reconnector(k) for k in range(n)))


async def _logins(n: int) -> list[float]:
    times = []
    for _ in range(5):
        client = MutupClient("127.0.0.1", PORT, name="honest")
        t0 = time.monotonic()

        async def drive(c: MutupClient = client) -> None:
            async for _ in c.frames():
                pass

        task = asyncio.ensure_future(drive())
        while not client.connected.is_set() and time.monotonic() - t0 < 20:
            await asyncio.sleep(0.005)
        times.append(round(time.monotonic() - t0, 3))
        await client.close()
        task.cancel()
    return times


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--flood":
        asyncio.run(_flood(int(argv[1])))
        return 0
    n = int(argv[0]) if argv else 80
    serve = subprocess.Popen([str(BIN / "hanim-serve"), "--port", str(PORT), "--sensor-port", str(PORT + 100),
                              "--layout", "frame", "-q"])
    flood = None
    try:
        time.sleep(1.5)
        flood = subprocess.Popen([sys.executable, __file__, "--flood", str(n)], stderr=subprocess.DEVNULL)
        time.sleep(2.0)
        times = asyncio.run(_logins(n))
    finally:
        stop_processes([p for p in (flood, serve) if p is not None])
    print(f"{n} reconnectors: honest login times {times} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
