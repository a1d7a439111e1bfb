"""MUTUP's control-link events and the layout a welcome carries (spec: docs/protocol.md).

Typed, frozen values: the state machines of :mod:`.protocol` return them, the
asyncio layers act on them. ``Layout.from_json`` validates what a (possibly
hostile) server sends.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

from hanim_tools.errors import RemoteProtocolError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.framing import printable

__all__ = [
    "is_port", "PERFORMER_NAME", "MAX_PERFORMERS", "DEFAULT_PERFORMER", "Hello", "Proved", "StatusRequest",
    "ResetRequest", "Bye", "Pong", "Roster", "BodyShape", "Layout", "Welcome", "Ready", "Refused", "ServerBye", "ServerStatus",
    "StatusReport", "Upstream", "ResetNotice", "ResetPending", "AssignRequest", "SensorPanel", "PANEL_STATES",
    "MAX_PANEL", "RESET_KINDS", "PENDING_STATES", "MAX_NAME",
]

MAX_NAME = 64
MAX_PERFORMERS = 32  # on one server (a welcome of 32 performers' bodies is 14 KB)
DEFAULT_PERFORMER = "default"  # the name of a server's performer when it has one
PERFORMER_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # also a NATS subject token
RESET_KINDS = ("full", "yaw", "mounting")
PENDING_STATES = ("counting", "waiting", "cancelled")
PANEL_STATES = ("live", "stale", "not seen", "waiting", "lost", "error")
MAX_PANEL = MAX_PERFORMERS * 15  # rows: every sensor of every performer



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
class Roster:
    """The performers a server streams: (id, name) pairs, the id being a frame's byte 5. The one place
    that maps performer ids and names."""

    members: tuple[tuple[int, str], ...] = ((0, DEFAULT_PERFORMER),)

    @property
    def single(self) -> bool:
        return len(self.members) == 1

    @property
    def names(self) -> list[str]:
        return [name for _, name in self.members]

    @property
    def ids(self) -> list[int]:
        return [pid for pid, _ in self.members]

    def id_of(self, name: str) -> int | None:
        """The id of a performer by name (None: not one of them)."""
        return next((pid for pid, n in self.members if n == name), None)

    def name_of(self, pid: int) -> str | None:
        return next((n for p, n in self.members if p == pid), None)

    def to_json(self) -> list[dict]:
        return [{"id": pid, "name": name} for pid, name in self.members]

    @classmethod
    def from_json(cls, perf) -> Roster:
        if not isinstance(perf, list) or not 1 <= len(perf) <= MAX_PERFORMERS or not all(
                isinstance(p, dict) and type(p.get("id")) is int and 0 <= p["id"] < 256
                and isinstance(p.get("name"), str) and PERFORMER_NAME.match(p["name"]) for p in perf) \
                or len({p["id"] for p in perf}) != len(perf) or len({p["name"] for p in perf}) != len(perf):
            raise RemoteProtocolError("welcome's performers must be distinct ids (0..255) and names")
        return cls(tuple((p["id"], p["name"]) for p in perf))


@dataclass(frozen=True)
class BodyShape:
    """One performer's body as the welcome states it: ``height`` (metres), the segments' ``lengths``
    (``(name, metres)`` pairs) and each joint's default-pose offset from its parent (``offsets``, (J, 3)
    metres; None when the root does not move), so a client knows where the root rests."""

    height: float
    lengths: tuple = ()
    offsets: tuple | None = None

    @property
    def rest_root(self) -> tuple:
        return tuple(self.offsets[0]) if self.offsets else (0.0, 0.0, 0.0)

    def to_json(self) -> dict:
        out: dict = {"height": self.height, "lengths": dict(self.lengths)}
        if self.offsets is not None:
            out["offsets"] = [list(o) for o in self.offsets]
        return out

    @classmethod
    def from_json(cls, data, joints: int) -> BodyShape:
        def metres(v, top):
            return type(v) in (int, float) and math.isfinite(v) and abs(v) <= top

        if not isinstance(data, dict) or not metres(data.get("height"), 10) or data["height"] <= 0:
            raise RemoteProtocolError("welcome's body must give a height in metres")
        lengths = data.get("lengths", {})
        if not isinstance(lengths, dict) or len(lengths) > 16 or not all(
                isinstance(k, str) and len(k) <= MAX_NAME and metres(v, 10) for k, v in lengths.items()):
            raise RemoteProtocolError("welcome's body lengths must map up to 16 segment names to metres")
        off = data.get("offsets")
        if off is not None and not (isinstance(off, list) and len(off) == joints and all(
                isinstance(o, list) and len(o) == 3 and all(metres(v, 100) for v in o) for o in off)):
            raise RemoteProtocolError("welcome's body offsets must give three numbers (metres) per joint")
        return cls(float(data["height"]), tuple((k, float(v)) for k, v in lengths.items()),
                   None if off is None else tuple(tuple(float(v) for v in o) for o in off))


@dataclass(frozen=True)
class Layout:
    """What the server streams: the skeleton (joint names, parent numbers), the sensors and the performers.

    Sensor k drives joint k; ``parents[k]`` is -1 for the root and smaller
    than ``k`` otherwise (parents first). ``calibrated``: whether the sensors run on a calibration
    (None: the server does not say). ``bodies``: ``(performer name, BodyShape)`` pairs, each performer's
    proportions (none from an older server, whose root stays at the origin). ``replay``: the file
    name of the recording the server replays ("" for a live server).
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    rate: float = 100.0
    estimator: str = ""
    multicast: dict | None = None
    calibrated: bool | None = None
    roster: Roster = field(default_factory=Roster)
    bodies: tuple = ()
    replay: str = ""

    def body_of(self, performer: int | str = 0) -> BodyShape | None:
        """A performer's body (by roster id or name), None when the layout gives none."""
        name = self.roster.name_of(performer) if isinstance(performer, int) else performer
        return next((b for n, b in self.bodies if n == name), None)

    def rest_root(self, performer: int | str = 0) -> tuple:
        """The root joint's place in the default pose (the frames' root is where it is now)."""
        body = self.body_of(performer)
        return body.rest_root if body is not None else (0.0, 0.0, 0.0)

    @property
    def sensors(self) -> int:
        return len(self.names)

    def to_json(self) -> dict:
        out = {"sensors": self.sensors, "names": list(self.names), "parents": list(self.parents),
               "rate": self.rate, "estimator": self.estimator, "performers": self.roster.to_json()}
        if self.calibrated is not None:
            out["calibrated"] = self.calibrated
        if self.bodies:
            out["bodies"] = {name: b.to_json() for name, b in self.bodies}
        if self.multicast:
            out["multicast"] = self.multicast
        if self.replay:
            out["replay"] = self.replay
        return out

    @classmethod
    def from_json(cls, msg: dict) -> Layout:
        """Validate a welcome's layout; a hostile or broken server gets a RemoteProtocolError. A layout
        without performers (a recording of an older server) has one, named ``default``."""
        if not isinstance(msg, dict):
            raise RemoteProtocolError("a layout must be a JSON object")
        names, parents, rate = msg.get("names"), msg.get("parents"), msg.get("rate", 100.0)
        if not isinstance(names, list) or not 1 <= len(names) <= D.MAX_SENSORS \
                or not all(isinstance(n, str) and 0 < len(n) <= MAX_NAME for n in names):
            raise RemoteProtocolError(f"welcome names no usable joints (1 to {D.MAX_SENSORS} names)")
        if not isinstance(parents, list) or len(parents) != len(names) or not all(
                type(p) is int and (p == -1 if k == 0 else -1 <= p < k) for k, p in enumerate(parents)):
            raise RemoteProtocolError("welcome's parents must list one parent per joint, parents first")
        if type(rate) not in (int, float) or not 1e-3 <= rate <= 10000:
            raise RemoteProtocolError(f"welcome's rate {ascii(rate)[:32]} is not a rate in Hz (0.001 to 10000)")
        mc = msg.get("multicast")
        if mc is not None and not (isinstance(mc, dict) and isinstance(mc.get("group"), str)
                                   and len(mc["group"]) <= 64 and is_port(mc.get("port"))):
            raise RemoteProtocolError("welcome's multicast offer is malformed")
        calibrated = msg["calibrated"] if isinstance(msg.get("calibrated"), bool) else None
        perf = msg.get("performers")
        roster = Roster.from_json(perf) if perf is not None else Roster()
        estimator = msg.get("estimator", "")
        bodies = msg.get("bodies", {})
        if not isinstance(bodies, dict) or not set(bodies) <= set(roster.names):
            raise RemoteProtocolError("welcome's bodies must be of the performers it names")
        replay = msg.get("replay", "")
        if not isinstance(replay, str) or len(replay) > MAX_NAME or not replay.isprintable():
            raise RemoteProtocolError(f"welcome's replay must be a file name of at most {MAX_NAME} characters")
        return cls(tuple(names), tuple(parents), float(rate), estimator[:32] if isinstance(estimator, str) else "",
                   mc, calibrated, roster,
                   tuple((n, BodyShape.from_json(b, len(names))) for n, b in bodies.items()), replay)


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
class ServerStatus:
    """What the server says of itself when asked (a ``status`` reply): clients, rates, the sensors'
    losses and which sensors of each performer are stale."""

    clients: int = 0
    connections: int = 0
    samples_per_s: float = 0.0
    frames_per_s: float = 0.0
    samples: int = 0
    frames: int = 0
    lost_samples: int = 0
    crc_errors: int = 0
    duplicate_samples: int = 0
    late_samples: int = 0
    bytes_skipped: int = 0
    rejected_samples: int = 0
    estimator_resets: int = 0
    rejected_sensor_datagrams: int = 0
    flooded_sensor_datagrams: int = 0
    shed_sensor_datagrams: int = 0
    bad_data_datagrams: int = 0
    protocol_errors: int = 0
    send_drops: int = 0
    busy: int = 0
    slow_dropped: int = 0
    stale: dict = field(default_factory=dict)  # performer name -> stale sensor numbers
    calibrated: bool = True
    behind_ms: float = 0.0  # how late the server's timers came at most in the last status interval

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, msg: dict) -> ServerStatus:
        """A (possibly hostile) server's status: numbers where numbers belong, the rest left out."""
        kw: dict = {}
        for f in dataclasses.fields(cls):
            v = msg.get(f.name)
            if f.name == "stale":
                if isinstance(v, dict) and len(v) <= MAX_PERFORMERS:
                    kw["stale"] = {str(k)[:32]: [s for s in x if type(s) is int][:D.MAX_SENSORS]
                                   for k, x in v.items() if isinstance(x, list)}
            elif f.name == "calibrated":
                if isinstance(v, bool):
                    kw["calibrated"] = v
            elif type(v) in (int, float) and v == v and abs(v) < 1e18:
                kw[f.name] = type(f.default)(v) if isinstance(f.default, int) and type(v) is int else v
        return cls(**kw)


@dataclass(frozen=True)
class StatusReport:
    """The server's reply to a status request."""

    status: ServerStatus


@dataclass(frozen=True)
class Upstream:
    """Pushed by the server when where its frames come from goes or comes back (an edge's NATS):
    ``state`` 'connected' or 'down', and why."""

    state: str
    reason: str = ""


@dataclass(frozen=True)
class ResetNotice:
    """A reset taken at frame ``seq`` of ``performer``'s frames."""

    seq: int
    by: str
    kind: str = "full"
    performer: str = DEFAULT_PERFORMER

    def to_json(self) -> dict:
        return {"type": "reset", "seq": self.seq, "by": self.by, "kind": self.kind, "performer": self.performer}

    @classmethod
    def from_json(cls, msg: dict) -> ResetNotice | None:
        """A (possibly hostile) reset message, or None when it is malformed."""
        seq, kind, who = msg.get("seq"), msg.get("kind", "full"), msg.get("performer", DEFAULT_PERFORMER)
        if type(seq) is not int or not 0 <= seq < 2 ** 32 or kind not in RESET_KINDS:
            return None
        return cls(seq, printable(str(msg.get("by", "")))[:MAX_NAME], kind,
                   who if isinstance(who, str) and PERFORMER_NAME.match(who) else DEFAULT_PERFORMER)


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
    performer: str = DEFAULT_PERFORMER

    def to_json(self) -> dict:
        return {"type": "reset_pending", "kind": self.kind, "by": self.by, "delay": round(self.delay, 3),
                "state": self.state, "reason": self.reason, "performer": self.performer}

    @classmethod
    def from_json(cls, msg: dict) -> ResetPending | None:
        """A (possibly hostile) ``reset_pending`` message, or None when it is malformed."""
        what, state, delay = msg.get("kind"), msg.get("state"), msg.get("delay", 0)
        who = msg.get("performer", DEFAULT_PERFORMER)
        if what not in RESET_KINDS or state not in PENDING_STATES or type(delay) not in (int, float) \
                or not 0 <= delay <= 3600:
            return None
        return cls(what, printable(str(msg.get("by", "")))[:MAX_NAME], float(delay), state,
                   printable(str(msg.get("reason", "")))[:200],
                   who if isinstance(who, str) and PERFORMER_NAME.match(who) else DEFAULT_PERFORMER)


@dataclass(frozen=True)
class AssignRequest:
    """Put tracker ``tracker`` ("MAC/sensor") on joint ``joint`` ("" takes it off)."""

    tracker: str
    joint: str


@dataclass(frozen=True)
class SensorPanel:
    """The server's sensors or trackers, for a page's panel: dicts with ``id``, ``joint`` (or None),
    ``state`` (one of PANEL_STATES), ``assigned``, ``battery`` (0..1 or None) and optionally a
    ``warning`` (a tracker's MAC seen moving to another address while live)."""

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
            row = {"id": r["id"], "joint": joint, "state": r["state"], "assigned": bool(r.get("assigned")),
                   "battery": battery}
            warning = r.get("warning")
            if warning is not None:
                if not isinstance(warning, str) or len(warning) > 4 * MAX_NAME:
                    raise RemoteProtocolError("malformed sensor panel row")
                row["warning"] = warning
            out.append(row)
        return cls(tuple(out))
