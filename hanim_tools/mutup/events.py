"""MUTUP's control-link events and the layout a welcome carries (spec: docs/protocol.md).

Typed, frozen values: the state machines of :mod:`.protocol` return them, the
asyncio layers act on them. ``Layout.from_json`` validates what a (possibly
hostile) server sends.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from hanim_tools.errors import RemoteProtocolError
from hanim_tools.mutup import datagrams as D

__all__ = ["is_port", "PERFORMER_NAME", "MAX_PERFORMERS", "Hello", "Proved", "StatusRequest", "ResetRequest", "Bye", "Pong", "Layout", "Welcome", "Ready", "Refused", "ServerBye", "StatusReport", "ResetNotice", "ResetPending", "AssignRequest", "SensorPanel", "PANEL_STATES", "MAX_PANEL", "RESET_KINDS", "PENDING_STATES", "MAX_NAME"]

MAX_NAME = 64
MAX_PERFORMERS = 16
PERFORMER_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # also a NATS subject token
RESET_KINDS = ("full", "yaw", "mounting")
PENDING_STATES = ("counting", "waiting", "cancelled")
PANEL_STATES = ("live", "stale", "not seen", "waiting", "lost", "error")
MAX_PANEL = 64



@dataclass(frozen=True)
class Hello:
    name: str
    performers: tuple[str, ...] | None = None  # the performers the client follows (None: all)


@dataclass(frozen=True)
class Proved:
    """The client returned its token: frames go to ``addr`` from now on (``first``: streaming starts)."""

    addr: tuple
    first: bool


@dataclass(frozen=True)
class StatusRequest:
    pass


@dataclass(frozen=True)
class ResetRequest:
    kind: str = "full"
    performer: str = ""  # "" : every performer the client follows


@dataclass(frozen=True)
class Bye:
    reason: str = ""


@dataclass(frozen=True)
class Pong:
    pass


@dataclass(frozen=True)
class Layout:
    """What the server streams: the skeleton (joint names, parent numbers) and the sensors.

    Sensor k drives joint k; ``parents[k]`` is -1 for the root and smaller
    than ``k`` otherwise (parents first).
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    rate: float = 100.0
    estimator: str = ""
    multicast: dict | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def sensors(self) -> int:
        return len(self.names)

    @property
    def performers(self) -> list[dict]:
        """[{"id": 0, "name": ...}, ...]: one performer unless the server says more."""
        return self.extra.get("performers") or [{"id": 0, "name": ""}]

    def performer_id(self, name: str) -> int | None:
        return next((p["id"] for p in self.performers if p["name"] == name), None)

    def performer_name(self, pid: int) -> str:
        return next((p["name"] for p in self.performers if p["id"] == pid), "")

    def to_json(self) -> dict:
        out = {"sensors": self.sensors, "names": list(self.names), "parents": list(self.parents),
               "rate": self.rate, "estimator": self.estimator, **self.extra}
        if self.multicast:
            out["multicast"] = self.multicast
        return out

    @classmethod
    def from_json(cls, msg: dict) -> Layout:
        """Validate a welcome's layout; a hostile or broken server gets a RemoteProtocolError."""
        names, parents, rate = msg.get("names"), msg.get("parents"), msg.get("rate", 100.0)
        if not isinstance(names, list) or not 1 <= len(names) <= D.MAX_SENSORS \
                or not all(isinstance(n, str) and 0 < len(n) <= MAX_NAME for n in names):
            raise RemoteProtocolError(f"welcome names no usable joints (1 to {D.MAX_SENSORS} names)")
        if not isinstance(parents, list) or len(parents) != len(names) or not all(
                type(p) is int and (p == -1 if k == 0 else -1 <= p < k) for k, p in enumerate(parents)):
            raise RemoteProtocolError("welcome's parents must list one parent per joint, parents first")
        if type(rate) not in (int, float) or not 0 < rate <= 10000:
            raise RemoteProtocolError(f"welcome's rate {rate!r} is not a rate in Hz")
        mc = msg.get("multicast")
        if mc is not None and not (isinstance(mc, dict) and isinstance(mc.get("group"), str)
                                   and is_port(mc.get("port"))):
            raise RemoteProtocolError("welcome's multicast offer is malformed")
        extra = {"calibrated": msg["calibrated"]} if isinstance(msg.get("calibrated"), bool) else {}
        perf = msg.get("performers")
        if perf is not None:
            if not isinstance(perf, list) or not 1 <= len(perf) <= MAX_PERFORMERS or not all(
                    isinstance(p, dict) and type(p.get("id")) is int and 0 <= p["id"] < 256
                    and isinstance(p.get("name"), str) and PERFORMER_NAME.match(p["name"]) for p in perf) \
                    or len({p["id"] for p in perf}) != len(perf) or len({p["name"] for p in perf}) != len(perf):
                raise RemoteProtocolError("welcome's performers must be distinct ids (0..255) and names")
            extra["performers"] = [{"id": p["id"], "name": p["name"]} for p in perf]
        return cls(tuple(names), tuple(parents), float(rate), str(msg.get("estimator", ""))[:32], mc, extra)


@dataclass(frozen=True)
class Welcome:
    session: int
    udp_port: int
    layout: Layout


@dataclass(frozen=True)
class Ready:
    pass


@dataclass(frozen=True)
class Refused:
    """The server refused us: ``code`` is one of errors.REFUSAL_CODES."""

    code: str
    reason: str


@dataclass(frozen=True)
class ServerBye:
    reason: str


@dataclass(frozen=True)
class StatusReport:
    data: dict


@dataclass(frozen=True)
class ResetNotice:
    seq: int
    by: str
    kind: str = "full"
    performer: str = ""  # whose frames ``seq`` counts ("" from a server of one performer)


def is_port(v) -> bool:
    return type(v) is int and 0 < v < 65536


@dataclass(frozen=True)
class ResetPending:
    """A reset asked for and not taken yet: ``counting`` down ``delay`` seconds, ``waiting`` for the
    body to keep still, or ``cancelled`` (``reason`` says why)."""

    kind: str
    by: str
    delay: float
    state: str
    reason: str = ""
    performer: str = ""

    @classmethod
    def from_json(cls, msg: dict) -> ResetPending | None:
        """A (possibly hostile) ``reset_pending`` message, or None when it is malformed."""
        what, state, delay, who = msg.get("kind"), msg.get("state"), msg.get("delay", 0), msg.get("performer", "")
        if what not in RESET_KINDS or state not in PENDING_STATES or type(delay) not in (int, float) \
                or not 0 <= delay <= 3600:
            return None
        return cls(what, str(msg.get("by", ""))[:MAX_NAME], float(delay), state, str(msg.get("reason", ""))[:200],
                   who if isinstance(who, str) and PERFORMER_NAME.match(who) else "")


@dataclass(frozen=True)
class AssignRequest:
    """Put tracker ``tracker`` ("MAC/sensor") on joint ``joint`` ("" takes it off)."""

    tracker: str
    joint: str


@dataclass(frozen=True)
class SensorPanel:
    """The server's sensors or trackers, for a page's panel: dicts with ``id``, ``joint`` (or None),
    ``state`` (one of PANEL_STATES), ``assigned`` and ``battery`` (0..1 or None)."""

    rows: tuple

    @classmethod
    def from_json(cls, rows) -> SensorPanel:
        """Validate a (possibly hostile) server's panel."""
        if not isinstance(rows, list) or len(rows) > MAX_PANEL:
            raise RemoteProtocolError(f"sensor panel must list at most {MAX_PANEL} sensors")
        out = []
        for r in rows:
            if not isinstance(r, dict) or not isinstance(r.get("id"), str) or len(r["id"]) > MAX_NAME \
                    or r.get("state") not in PANEL_STATES:
                raise RemoteProtocolError("malformed sensor panel row")
            joint = r.get("joint")
            battery = r.get("battery")
            if not (joint is None or (isinstance(joint, str) and len(joint) <= MAX_NAME)) or not (
                    battery is None or (type(battery) in (int, float) and 0 <= battery <= 1)):
                raise RemoteProtocolError("malformed sensor panel row")
            out.append({"id": r["id"], "joint": joint, "state": r["state"], "assigned": bool(r.get("assigned")),
                        "battery": battery})
        return cls(tuple(out))
