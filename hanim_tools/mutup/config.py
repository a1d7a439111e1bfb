"""What a MUTUP server is set up with: its configuration, its performers, and its counters.

:class:`ServerConfig` is where every default of the server is set: the protocol's timeouts, the hub's
times and hanim-serve's options take theirs from it."""

from __future__ import annotations

from dataclasses import dataclass

from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import Calibration
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.mutup import events as E
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

__all__ = ["ServerConfig", "PerformerSpec", "ServerStats"]


@dataclass(frozen=True)
class PerformerSpec:
    """One performer: its name, the first port of its suit of sensors, its own calibration (or None)."""

    name: str
    sensor_port: int = 8000  # ServerConfig's (set below it)
    calibration: Calibration | None = None
    body: BodyDescription | None = None  # the performer's proportions (None: the server's, else Andy's)
    shape: E.BodyShape | None = None  # frames made elsewhere (an edge, a replay): the body as their origin states it
    smoothing: float | None = None  # its pose filter (None: the server's)
    prediction: float | None = None

    SUIT_SPACING = 20  # the default first sensor port of performer k: the base port + 20 k

    @staticmethod
    def parse(text: str, index: int, base_port: int) -> tuple[str, int, str]:
        """``NAME[:PORT[:CALIBRATION]]`` (the ``--performer`` option) as (name, first sensor port,
        calibration file or ''); the port defaults to ``base_port + 20 × index``."""
        name, _, rest = text.partition(":")
        port_text, _, cal_file = rest.partition(":")
        if port_text and not (port_text.isdigit() and 0 < int(port_text) < 65536):
            raise HanimError(f"--performer {text!r}: expected NAME[:PORT[:CALIBRATION]]")
        if not E.PERFORMER_NAME.match(name):
            raise HanimError(f"--performer {text!r}: a name of letters, digits, '-' and '_' (at most 32)")
        return name, int(port_text) if port_text else base_port + PerformerSpec.SUIT_SPACING * index, cal_file


@dataclass
class ServerConfig:
    bind: str = "127.0.0.1"
    port: int = 7000  # TCP control and UDP data
    sensor_port: int = 8000  # first sensor port (layout 'sensor': one per sensor)
    layout: str = "sensor"  # 'sensor'/'compact' (a port per sensor), 'frame' (one port), 'none' (no sensors here)
    sensor_sources: tuple[str, ...] = ("127.0.0.1", "::1")
    sensor_bind: str = "0.0.0.0"
    calibration: Calibration | None = None
    estimator: str = "vqf"
    rate_hz: float = 100.0
    names: tuple[str, ...] = ANDY15_NAMES  # the skeleton the sensors drive: sensor k -> joint k
    parents: tuple[int, ...] = ANDY15_PARENTS
    max_clients: int = 64  # logged-in clients
    per_address: int = 16  # logged-in clients per address
    # connections before login (their own pool); 0: a quarter of max_clients, at least 64 (pending_pool()). A
    # crowd of 1,000 at a 64-place pool: each newcomer evicted one whose hello was on its way (3,212 evictions)
    max_pending: int = 0
    pending_per_address: int = 4
    login_timeout: float = 2.0  # challenge to hello
    handshake_timeout: float = 5.0  # challenge to streaming
    write_timeout: float = 2.0  # every write to a client must drain within this
    max_write_buffer: int = 256 * 1024  # bytes queued to a client that does not read
    reset_interval: float = 0.5  # at most one reset per client, per address, per performer per this interval
    reset_operators: tuple = ()  # client names whose reset replaces any pending countdown
    reset_delay: float = 3.0  # a requested reset is taken this long after (a countdown for the wearer)
    reset_when_still: bool = False  # ... and only once every live sensor keeps still
    reset_still_timeout: float = 10.0  # give the reset up when the body does not keep still this long
    calibrated: bool | None = None  # what the welcome says of the sensors' calibration (None: the banks')
    replay: str = ""  # the recording a replay's server plays (its file name), said in the welcome
    body: BodyDescription | None = None  # the performers' proportions, unless a performer has its own
    smoothing: float = 0.0  # the body's pose filter (motion.body.FilterParams)
    prediction: float = 0.0
    root_motion: bool = True  # the root moves through the room with the feet (motion.root)
    panel_interval: float = 1.0  # seconds between sensor panel messages to clients
    # Several performers (PerformerSpec or (name, port[, calibration]) each); empty: one, "default", on sensor_port.
    performers: tuple = ()
    secret: bytes | None = None
    stale_after: float = 0.2
    keepalive: float = 1.5  # a ping this often while streaming
    pong_timeout: float = 2.4  # a ping unanswered this long drops the client (it does not read)
    status_rate: float = 10.0  # status replies a second to one client at most
    client_timeout: float = 6.0
    status_interval: float = 5.0
    coalesce: float = 0.1  # longest an instant waits for a sensor heard from lately (its later samples end the wait)
    heartbeat: float = 0.1
    token_rate: float = 1000.0  # token datagrams per second, all sessions together
    assign_interval: float = 0.1  # each assignment sends every client a panel: at most 10 a second
    multicast: str | None = None
    multicast_port: int = 0  # 0: the client port + 1
    multicast_ttl: int = 1
    # Who sends the frames (mutup.dataplane): "auto", a thread until a performer has data_plane_process_at
    # clients, then a process of its own; "thread"; "process".
    data_plane: str = "auto"
    data_plane_process_at: int = 64

    def pending_pool(self) -> int:
        """The pre-login pool's places: :attr:`max_pending`, or by default a quarter of the client limit,
        at least 64 (a server for 1,000 clients lets 250 log in at once; the default 64 one, 64)."""
        return self.max_pending if self.max_pending > 0 else max(64, self.max_clients // 4)

    @property
    def n_sensors(self) -> int:
        return len(self.names)

    def performer_specs(self) -> list[PerformerSpec]:
        specs = self.performers or (PerformerSpec(E.DEFAULT_PERFORMER, self.sensor_port),)
        out = [s if isinstance(s, PerformerSpec) else PerformerSpec(*s) for s in specs]
        names = [s.name for s in out]
        if len(set(names)) != len(names) or not all(E.PERFORMER_NAME.match(n) for n in names) \
                or not 1 <= len(names) <= E.MAX_PERFORMERS:
            raise HanimError(f"performers need distinct names of letters, digits, '-' and '_' (at most "
                             f"{E.MAX_PERFORMERS}), got {names}")
        return out


@dataclass
class ServerStats:
    datagrams_out: int = 0
    send_drops: int = 0
    rejected_sensor_datagrams: int = 0
    flooded_sensor_datagrams: int = 0  # past a performer's share (Performer.intake)
    shed_sensor_datagrams: int = 0  # older ones of a port, dropped by a server too far behind (ServerCore.SHED_BEHIND)
    bad_data_datagrams: int = 0
    protocol_errors: int = 0
    busy: int = 0
    pending_evicted: int = 0
    handshake_timeouts: int = 0
    clients_total: int = 0
    timed_out: int = 0
    slow_dropped: int = 0
    tokens_sent: int = 0
    tokens_limited: int = 0
    resets: int = 0
    resets_limited: int = 0
    resets_joined: int = 0  # requests while a countdown of their kind or a stronger one was pending
    assigns_limited: int = 0
    status_limited: int = 0  # status requests over the rate, not answered
