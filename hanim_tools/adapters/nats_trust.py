"""What NATS readers need when the NATS server grants anyone everything: signatures, rates, one-line logs.

NATS without permissions lets any connection publish on any subject, so an edge or a direct
subscriber takes nothing on trust (docs/scaling.md, docs/security.md):

* :class:`Signer`: with a key shared by an origin and its edges (``--nats-key FILE``), the origin
  puts an HMAC-SHA256 of the subject and the payload in a ``Hanim-Sig`` header of everything it
  publishes (frames, events, layout replies), and edges and direct subscribers refuse what does not
  carry a good one; edges sign their reset requests, and a keyed origin refuses unsigned ones.
  Anyone who holds the key can sign, so it belongs to the origin and its edges only;
* :class:`Complaints`: one log line per kind of bad message per 10 s, with the count since the
  last, so a flood of garbage is survived without a flood of lines.
"""

from __future__ import annotations

import hashlib
import hmac
import logging

__all__ = ["Signer", "Complaints", "HEADER"]

HEADER = "Hanim-Sig"


class Signer:
    def __init__(self, key: bytes) -> None:
        if len(key) < 16:
            raise ValueError("a NATS signing key needs 16 bytes or more")
        self._key = key

    def tag(self, subject: str, data: bytes) -> str:
        return hmac.new(self._key, subject.encode() + b"\n" + data, hashlib.sha256).hexdigest()[:32]

    def headers(self, subject: str, data: bytes) -> dict[str, str]:
        return {HEADER: self.tag(subject, data)}

    def verify(self, subject: str, data: bytes, headers: dict | None) -> bool:
        got = (headers or {}).get(HEADER)
        return isinstance(got, str) and hmac.compare_digest(got, self.tag(subject, data))


class Complaints:
    def __init__(self, log: logging.Logger, who: str, every: float = 10.0) -> None:
        self.log, self.who, self.every = log, who, every
        self.counts: dict[str, int] = {}
        self._said: dict[str, tuple[float, int]] = {}

    def __call__(self, kind: str, now: float, detail: str = "") -> None:
        n = self.counts[kind] = self.counts.get(kind, 0) + 1
        when, said = self._said.get(kind, (-float("inf"), 0))
        if now - when >= self.every:
            self._said[kind] = (now, n)
            more = f" ({n - said - 1} more since the last line)" if n - said > 1 else ""
            self.log.warning("%s: %s%s%s", self.who, kind, f": {detail}" if detail else "", more)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
