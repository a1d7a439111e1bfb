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

__all__ = ["TokenBucket", "SourceFilter"]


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
