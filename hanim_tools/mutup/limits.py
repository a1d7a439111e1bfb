"""What the server limits by, sans-I/O: the one token bucket every rate uses, and the addresses sensor
datagrams may come from.

Every rate in the package (tokens to unproven addresses, a client's status replies, a performer's
intake, a tracker address's handshakes, resets over NATS, what an edge relays) is a
:class:`TokenBucket` given the time; :class:`SourceFilter` answers whether a host is one of the
allowed sources (addresses or networks).
"""

from __future__ import annotations

import ipaddress

from hanim_tools.errors import HanimError

__all__ = ["TokenBucket", "SourceFilter", "shed"]


class TokenBucket:
    """``rate`` tokens a second up to ``burst``, full at the start; :meth:`take` spends one if there is
    one (the time passed in, so the same bucket runs live and offline)."""

    __slots__ = ("rate", "burst", "tokens", "at")

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens = burst
        self.at: float | None = None

    def take(self, now: float) -> bool:
        if self.at is not None:
            self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class SourceFilter:
    """The addresses sensor (and tracker) datagrams may come from: addresses or networks ("10.0.0.0/24")."""

    def __init__(self, specs) -> None:
        self.specs = tuple(specs)
        try:
            self.nets = [ipaddress.ip_network(s, strict=False) for s in self.specs]
        except ValueError as exc:
            raise HanimError(f"sensor source: {exc}") from None
        self._cache: dict[str, bool] = {}

    def __contains__(self, host: str) -> bool:
        hit = self._cache.get(host)
        if hit is None:
            try:
                ip = ipaddress.ip_address(host.split("%", 1)[0])
                hit = any(ip in net for net in self.nets)
            except ValueError:
                hit = False
            if len(self._cache) > 4096:  # a spoofing flood cannot grow it
                self._cache.clear()
            self._cache[host] = hit
        return hit

    def __iter__(self):
        return iter(self.specs)


def shed(batch: list[tuple], budget: int) -> list[tuple]:
    """Of sensor datagrams read together, each (performer, port index, ...) in order: each port's newest,
    as many as the budget allows (at least one), in order; for a server too far behind to catch up, which
    drops the older ones before they are decoded. Twenty suits on a slow machine took 3 s a turn of the
    loop: no client could log in, and every frame that went out was of sensors seconds old."""
    keep = max(1, budget // len({item[:2] for item in batch}))
    seen: dict[tuple, int] = {}
    kept = []
    for item in reversed(batch):
        n = seen.get(item[:2], 0)
        if n < keep:
            seen[item[:2]] = n + 1
            kept.append(item)
    return kept[::-1]
