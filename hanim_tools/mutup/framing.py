"""MUTUP's control framing: each message a JSON object after its length (a big-endian u16), at most
:data:`MAX_CONTROL` bytes from a client and :data:`MAX_SERVER_CONTROL` from a server (a welcome names
every performer's body, a panel every sensor of them); the client's login digest; and how what a peer
sent is shown in a log line.
The connections of :mod:`.protocol` speak through these."""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import struct

from hanim_tools import jsonin
from hanim_tools.errors import LocalProtocolError, RemoteProtocolError

__all__ = ["MAX_CONTROL", "MAX_SERVER_CONTROL", "encode_control", "ControlDecoder", "auth_digest", "shown", "printable", "unprintable"]

MAX_CONTROL = 4096  # a client's messages (hello, requests): what a server takes from anyone
MAX_SERVER_CONTROL = 65535  # a server's (welcome, panel, status): the u16 length's most; 20 performers' welcome is 9 KB
_LEN = struct.Struct(">H")


def shown(value, limit: int = 40) -> str:
    """What a peer sent, as it may go into a log line or an error reason: its repr (control characters,
    quotes and non-ASCII escaped), cut to ``limit`` characters."""
    text = ascii(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def printable(text: str) -> str:
    """``text`` with its control characters escaped (what a peer says may be shown on a terminal)."""
    return _UNPRINTABLE.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256 else f"\\u{ord(m.group()):04x}",
                            text)


def unprintable(text: str) -> bool:
    """Whether ``text`` holds a control character (or a bidirectional override): no forged log lines."""
    return _UNPRINTABLE.search(text) is not None


def encode_control(msg: dict, limit: int = MAX_CONTROL) -> bytes:
    """One control message on the wire: u16 length, then compact JSON (at most ``limit`` bytes)."""
    body = json.dumps(msg, separators=(",", ":"), sort_keys=True).encode("utf-8")
    if len(body) > limit:
        raise LocalProtocolError(f"control message of {len(body)} bytes exceeds the {limit}-byte limit")
    return _LEN.pack(len(body)) + body


class ControlDecoder:
    """Split a TCP byte stream into control messages; raise RemoteProtocolError on any violation."""

    def __init__(self, limit: int = MAX_CONTROL) -> None:
        self._buf = bytearray()
        self.limit = limit

    def feed(self, data: bytes) -> list[dict]:
        self._buf += data
        out = []
        while len(self._buf) >= 2:
            (n,) = _LEN.unpack_from(self._buf)
            if n > self.limit:
                raise RemoteProtocolError(f"control message of {n} bytes exceeds the {self.limit}-byte limit")
            if len(self._buf) < 2 + n:
                break
            body = bytes(self._buf[2:2 + n])
            del self._buf[:2 + n]
            try:
                msg = jsonin.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as exc:
                raise RemoteProtocolError(f"control message is not JSON: {exc}") from exc
            except RecursionError:
                raise RemoteProtocolError("control message is nested too deeply") from None
            if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
                raise RemoteProtocolError("control message must be an object with a 'type'")
            out.append(msg)
        return out


def auth_digest(secret: bytes, nonce: str, name: str) -> str:
    """HMAC-SHA256 over the server's nonce and the client's name: the secret never crosses the wire."""
    return hmac.new(secret, f"{nonce}|{name}".encode(), hashlib.sha256).hexdigest()
