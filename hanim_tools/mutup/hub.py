"""A suit's samples grouped by instant, sans-I/O: decoded samples and the time in; instants, sensor
events, deadlines out.

The hub is the thesis's "shared array": the latest orientation and status
of every sensor, handed out once per sample instant (an :class:`Instant`) to
the performer, which solves the body and encodes the frame. It groups the
samples of one instant (the per-sensor datagrams of one sample counter), out
as soon as every sensor heard from lately has reported, or
:attr:`HubConfig.coalesce` after the first; while sensors are silent it still
gives an instant every :attr:`HubConfig.heartbeat`, so clients see them go stale. Nothing here
touches a socket or reads a clock: the caller passes ``now`` (monotonic
seconds) and ``now_us`` (wall-clock microseconds, the frame's timestamp).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.frames import Sample
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.config import ServerConfig

__all__ = ["HubConfig", "Hub", "SensorChange"]


@dataclass(frozen=True)
class HubConfig:
    """One performer's hub; the defaults are the server's (:class:`~.config.ServerConfig`)."""

    n_sensors: int = len(ServerConfig.names)
    stale_after: float = ServerConfig.stale_after  # seconds without a sample before a sensor is stale
    coalesce: float = ServerConfig.coalesce  # longest wait, after an instant's first sample, for the rest
    heartbeat: float = ServerConfig.heartbeat  # a frame at least this often, samples or not


@dataclass(frozen=True)
class SensorChange:
    """A sensor's state changed: 'live', 'stale' or 'invalid' (its samples were rejected)."""

    sensor: int
    state: str


class Instant(NamedTuple):
    """One sample instant of a suit, as its frame will carry it: the frame's sequence number, the sensors'
    sample counter, when its first sample arrived (µs), each sensor's orientation (n, 4) and status bits
    (n,), and, for the body's stance, each sensor's angular speed (n,, rad/s) and specific force (n, 3,
    m/s², sensor frame), NaN where none has come yet. Copies: the hub goes on."""

    seq: int
    counter: int
    timestamp_us: int
    quats: np.ndarray
    bits: np.ndarray
    angular_speed: np.ndarray
    acc: np.ndarray


class Hub:
    """Samples in, instants out: ``add()`` and ``tick()`` return the instants due now, which the
    performer (:class:`~.performer.Performer`) solves and encodes as frames."""

    def __init__(self, bank: SensorBank, config: HubConfig | None = None) -> None:
        self.cfg = config or HubConfig(n_sensors=bank.n)
        n = self.cfg.n_sensors
        if bank.n != n:
            raise ValueError(f"the bank has {bank.n} sensors, the hub {n}")
        self.bank = bank
        self.quats = np.zeros((n, 4))
        self.quats[:, 0] = 1.0
        self.last_seen = np.full(n, -np.inf)
        self.saturated = np.zeros(n, dtype=bool)
        self.counter = 0
        self.seq = 0
        self.frames = 0
        self.samples = 0
        self.ignored = 0  # samples of sensor numbers this hub does not have
        self.stragglers = 0  # samples that came after their instant's frame; sent with the next one
        self._sent_counter: int | None = None  # the sample counter of the last instant sent
        self._pending: list[Sample] = []
        self._arrivals: list[tuple[float, int]] = []  # each pending sample's (now, now_us) as it came
        self._pending_sensors: set[int] = set()
        self._pending_since = 0.0  # when the oldest pending sample came: the deadline counts from it
        self._active: set[int] = set(range(n))  # sensors heard from lately
        self._last_frame = -np.inf
        self._state = ["not seen"] * n
        self._events: list[SensorChange] = []

    # -- in ------------------------------------------------------------------
    def add(self, samples: list[Sample], now: float, now_us: int) -> list[Instant]:
        """Take decoded samples; the instants to send now (when every active sensor has reported)."""
        n = self.cfg.n_sensors
        fresh = [s for s in samples if s.sensor < n]
        self.ignored += len(samples) - len(fresh)
        if self._sent_counter is not None:
            # Stragglers of instants already sent (one goes out on its coalescing deadline when a
            # busy server falls behind): taken into the state now and sent with the next frame,
            # not as frames of their own, which would double the frames and the fan-out work.
            late, fresh = _split_behind(fresh, self._sent_counter)
            if late:
                self._apply(late, now, advance=False)
                self.stragglers += len(late)
                self.samples += len(late)
        if not fresh:
            return []
        if not self._pending:
            self._pending_since = now
        self._pending.extend(fresh)
        self._arrivals.extend([(now, now_us)] * len(fresh))
        self._pending_sensors.update(s.sensor for s in fresh)
        self.samples += len(fresh)
        if self._pending_sensors >= self._active:
            return self._flush(now)
        return []

    def next_deadline(self) -> float:
        """When :meth:`tick` has something to do next (monotonic seconds)."""
        if self._pending:
            return self._pending_since + self.cfg.coalesce
        return self._last_frame + self.cfg.heartbeat

    def tick(self, now: float, now_us: int) -> list[Instant]:
        """The instants due at ``now``: a pending one past its coalescing time, or a heartbeat."""
        if self._pending:
            if now >= self._pending_since + self.cfg.coalesce:
                return self._flush(now, due=True)
            return []
        if now >= self._last_frame + self.cfg.heartbeat:
            return [self._frame(now, now_us)]
        return []

    def take_events(self) -> list[SensorChange]:
        """Sensors that went stale, came back or were rejected since the last call."""
        out, self._events = self._events, []
        return out

    # -- out -----------------------------------------------------------------
    def status_bits(self, now: float) -> np.ndarray:
        bits = np.zeros(self.cfg.n_sensors, dtype=np.uint8)
        bits[now - self.last_seen > self.cfg.stale_after] |= D.STATUS_STALE
        bits[~np.isfinite(self.last_seen)] |= D.STATUS_NOT_SEEN
        bits[self.saturated] |= D.STATUS_SATURATED
        bits[self.bank.invalid] |= D.STATUS_INVALID
        return bits

    def stale(self, now: float) -> list[int]:
        return [int(k) for k in np.flatnonzero(self.status_bits(now) & (D.STATUS_STALE | D.STATUS_NOT_SEEN))]

    def _flush(self, now: float, due: bool = False) -> list[Instant]:
        """The pending instants that are whole, as instants: one per sample counter, in order.

        Adapters may deliver several samples of a sensor in one datagram (two in the thesis's setup), so
        the pending samples can span instants; each instant gets its own frame, so clients still see the
        sensor rate. An instant is whole when every sensor heard from lately has given its sample, or a
        later one (a sensor's samples come in order: a later one means this one is lost). One that is not
        waits, with every instant after it, until its deadline (``due``: then it goes as it is). A loaded
        machine delivers a suit's datagrams late and out of step with each other: solving the body on
        half an instant's sensors, the rest one sample old, made a 11.6 m walk come out 9.8 m.
        """
        pending, arrivals = self._pending, self._arrivals
        first = pending[0].counter
        groups: dict[int, dict[int, Sample]] = {}
        came: dict[int, tuple[float, int]] = {}
        newest: dict[int, int] = {}
        for smp, arrival in zip(pending, arrivals):  # a sensor twice in one instant: the later sample wins
            key = (smp.counter - first) & 0xFFFF
            groups.setdefault(key, {})[smp.sensor] = smp
            came.setdefault(key, arrival)
            newest[smp.sensor] = max(newest.get(smp.sensor, -1), key)
        out, sent = [], set()
        for key in sorted(groups):
            if not due and any(newest.get(k, -1) < key for k in self._active):
                break
            due = False  # the deadline lets the oldest go; the ones after it go when they are whole
            group = list(groups[key].values())
            self._apply(group, now)
            out.append(self._frame(now, came[key][1]))
            self._sent_counter = group[-1].counter
            sent.add(key)
        keep = [i for i, smp in enumerate(pending) if (smp.counter - first) & 0xFFFF not in sent]
        self._pending = [pending[i] for i in keep]
        self._arrivals = [arrivals[i] for i in keep]
        self._pending_sensors = {smp.sensor for smp in self._pending}
        if self._pending:
            self._pending_since = self._arrivals[0][0]
        self._active = set(np.flatnonzero(now - self.last_seen <= self.cfg.stale_after).tolist())
        return out

    def _apply(self, samples: list[Sample], now: float, advance: bool = True) -> None:
        sensors = [s.sensor for s in samples]
        self.quats[sensors] = self.bank.update(sensors, [s.counts for s in samples])
        self.last_seen[sensors] = now
        self.saturated[sensors] = [bool(s.status & 1) for s in samples]
        if advance:
            self.counter = samples[-1].counter

    def _frame(self, now: float, timestamp_us: int) -> Instant:
        """The instant now, stamped ``timestamp_us`` (when its first sample came, or the heartbeat's time)."""
        self._last_frame = now
        bits = self.status_bits(now)
        self._note_states(bits)
        bank = self.bank
        instant = Instant(self.seq, self.counter, timestamp_us, self.quats.copy(), bits,
                          bank.angular_speed.copy(), bank.acc.copy())
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.frames += 1
        return instant

    def _note_states(self, bits: np.ndarray) -> None:
        for k, b in enumerate(bits.tolist()):
            state = ("invalid" if b & D.STATUS_INVALID else "not seen" if b & D.STATUS_NOT_SEEN
                     else "stale" if b & D.STATUS_STALE else "live")
            if state != self._state[k]:
                self._state[k] = state
                self._events.append(SensorChange(k, state))


_STRAGGLER_WINDOW = 256  # instants: a counter this far behind the last one sent is a straggler; further, a restart


def _split_behind(samples: list[Sample], sent: int) -> tuple[list[Sample], list[Sample]]:
    """(samples of instants already sent, the others), by 16-bit sample counter."""
    late, rest = [], []
    for s in samples:
        (late if (sent - s.counter) & 0xFFFF < _STRAGGLER_WINDOW else rest).append(s)
    return late, rest
