"""Send a simulated raw MARG stream over UDP, paced like the real sensors (the I/O half of hanim-sim)."""

from __future__ import annotations

import logging
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Iterable

from hanim_tools.marg import sim

__all__ = ["UdpSender", "pace", "run_simulation"]

log = logging.getLogger(__name__)


class UdpSender:
    """Send datagrams to ``host:base_port + offset`` from one socket.

    Send errors (a port with no listener answers with ICMP, which Linux
    reports on a later send) are counted, not raised: the sensors keep going.
    """

    def __init__(self, host: str, base_port: int) -> None:
        infos = socket.getaddrinfo(host, base_port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        self.host = addr[0]
        self.base_port = base_port
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send(self, datagrams: Iterable[tuple[int, bytes]]) -> None:
        for offset, data in datagrams:
            try:
                self.sock.sendto(data, (self.host, self.base_port + offset))
                self.sent += 1
            except OSError as exc:
                self.errors += 1
                if self.errors == 1:
                    log.warning("sending to %s:%d failed (%s); counting further failures",
                                self.host, self.base_port + offset, exc.strerror)

    def close(self) -> None:
        self.sock.close()


def pace(start: float, index: int, period: float) -> None:
    """Sleep until ``start + index * period`` (perf_counter seconds); no sleep when period is 0."""
    if period <= 0:
        return
    delay = start + index * period - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def run_simulation(motion, model, *, rate_hz: float, speed: float, samples: int | None, layout: str,
                   packet_size: int, sensors: list[int], sender: UdpSender | None, raw=None,
                   disturbance=None, first=None, chunk: float = 1.0) -> int:
    """Simulate ``motion`` and send it as the sensors would, in real time; the samples sent.

    ``samples`` None runs until interrupted, continuing the motion. The next
    ``chunk`` seconds of data are simulated on a worker thread while this one
    sends, so the stream never pauses for them (numpy lets the two
    interleave). ``raw``, a binary file, also gets every datagram. Pacing
    matters only to a listener: with no ``sender`` (or ``speed`` 0) it runs as
    fast as it can. ``first``, the first chunk if the caller simulated it already.
    """

    adapters = sim.Adapters(layout, packet_size, sensors)
    period = 0.0 if speed == 0 or sender is None else 1.0 / (rate_hz * speed)

    def make(at: int):
        return sim.simulate(motion, rate_hz=rate_hz, duration=chunk, start=at / rate_hz, model=model,
                            disturbance=disturbance)

    pool = ThreadPoolExecutor(max_workers=1)
    start = time.perf_counter()
    index = 0
    try:
        rec = first if first is not None else make(0)
        offset = 0
        upcoming = pool.submit(make, len(rec.t))
        while samples is None or index < samples:
            if index - offset >= len(rec.t):
                offset = index
                rec = upcoming.result()
                upcoming = pool.submit(make, offset + len(rec.t))
            k = index - offset
            grams = adapters.step(index & 0xFFFF, rec.counts[k], rec.saturated[k])
            pace(start, index, period)
            if sender is not None:
                sender.send(grams)
            if raw is not None:
                for _, d in grams:
                    raw.write(d)
            index += 1
    except KeyboardInterrupt:
        log.info("stopped after %d samples", index)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    return index
