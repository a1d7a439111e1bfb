"""One performer's side of the server's core: the sensors of its suit decoded and estimated into its
hub, or the frames made elsewhere (trackers, a replay, an edge) with their latest state; its resets."""

from __future__ import annotations

import numpy as np

from hanim_tools.errors import ProtocolError
from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.frames import CounterClock, Decoder
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.config import PerformerSpec, ServerConfig
from hanim_tools.mutup.hub import Hub, HubConfig
from hanim_tools.mutup.resets import ResetScheduler

__all__ = ["Performer"]


class Performer:
    """One performer's side of the core: its hub (sensors decoded here) or the frames made elsewhere."""

    def __init__(self, pid: int, spec: PerformerSpec, cfg: ServerConfig) -> None:
        self.pid = pid
        self.name = spec.name
        self.sensor_port = spec.sensor_port
        cal = spec.calibration if spec.calibration is not None else cfg.calibration
        self.sensors = cfg.layout != "none"
        # Without sensor ports the bank estimates nothing; the welcome names the source's estimator.
        self.bank = SensorBank(cal, cfg.rate_hz, estimator=cfg.estimator if self.sensors else "quest",
                               n_sensors=cfg.n_sensors)
        self.hub = Hub(self.bank, HubConfig(cfg.n_sensors, cfg.stale_after, cfg.coalesce, cfg.heartbeat,
                                            performer=pid))
        self.resets = ResetScheduler(cfg.reset_delay, cfg.reset_when_still, cfg.reset_still_timeout)
        self.upstream_resets = False  # True: its source decides resets (an edge: the origin's countdown)
        clock = CounterClock()  # compact samples carry 4 counter bits: one clock for the suit's streams
        n_ports = cfg.n_sensors if cfg.layout in ("sensor", "compact") else 1
        self.decoders = [] if not self.sensors else [
            Decoder(k, clock) if cfg.layout == "compact" else Decoder() for k in range(n_ports)]
        self.published_seq = 0
        self.published = 0
        n = cfg.n_sensors
        self.quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))  # frames made elsewhere: the latest of each sensor
        self.status = np.full(n, D.STATUS_NOT_SEEN, dtype=np.uint8)
        self.heard = -float("inf")
        self.rows: list[dict] = []  # the panel rows its source gave
        self.stale_after = cfg.stale_after
        self.n_sensors = n

    @property
    def seq(self) -> int:
        """The sequence number of this performer's newest frame."""
        return self.hub.seq if self.sensors else self.published_seq

    @property
    def frames_out(self) -> int:
        return self.hub.frames if self.sensors else self.published

    @property
    def calibrated(self) -> bool:
        return not self.bank.nominal

    def take_frames(self, frames: list[bytes], now: float, renumber: bool) -> list[bytes]:
        """Frames made elsewhere, as this performer's (its byte 5), numbered here (``renumber``) or as
        they came; the latest sensor state is kept from the last."""
        out = []
        for f in frames:
            if len(f) > 5 and f[5] != self.pid:
                f = f[:5] + bytes((self.pid,)) + f[6:]
            if renumber:
                self.published_seq = (self.published_seq + 1) & 0xFFFFFFFF
                f = D.restamp(f, self.published_seq)
            else:
                self.published_seq = int.from_bytes(f[6:10], "little")
            out.append(f)
        if out:
            self.published += len(out)
            self.heard = now
            try:
                last = D.decode_frame(out[-1], self.n_sensors)
                self.quats, self.status = last.quats, last.status
            except ProtocolError:
                pass
        return out

    def latest(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """The latest sensor orientations (n, 4) and which are live."""
        if self.sensors:
            return self.hub.quats, now - self.hub.last_seen <= self.stale_after
        live = (self.status & (D.STATUS_STALE | D.STATUS_NOT_SEEN)) == 0
        if now - self.heard > self.stale_after:
            live = np.zeros_like(live)
        return self.quats, live

    def stale(self, now: float) -> list[int]:
        if self.sensors:
            return self.hub.stale(now)
        return [int(k) for k in np.flatnonzero(~self.latest(now)[1])]

    def panel(self, now: float, names, single: bool) -> list[dict]:
        """Its rows of the sensor panel: each MARG sensor's state, or the rows its source gave."""
        if not self.sensors:
            return list(self.rows)
        rows = []
        for k, joint in enumerate(names):
            seen = self.hub.last_seen[k]
            state = "not seen" if seen == -float("inf") else "live" if now - seen <= self.stale_after else "stale"
            ident = f"sensor {k}" if single else f"{self.name} {k}"
            rows.append({"id": ident, "joint": joint, "state": state, "assigned": True, "battery": None})
        return rows

