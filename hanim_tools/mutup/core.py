"""Every decision of the MUTUP server, sans-I/O: the time and what arrived in, typed actions out.

Like h11's ``Connection``, :class:`ServerCore` owns the server's state and decides; the asyncio
layer (:mod:`.server`) reads sockets, calls it with the time, and does what it returns: write
these bytes to a client (:class:`SendControl`), send a token datagram (:class:`SendDatagram`),
send frames to these data addresses (:class:`SendFrames`), close a client (:class:`Close`), tell
the listeners (:class:`Notify`), pass a reset to the source that decides it
(:class:`ForwardReset`), put a tracker on a joint (:class:`Assign`). Nothing here touches a
socket, an event loop or the clock.

What it decides:

* **admission**: the pre-login pool (per address, the oldest evicted when full), login (the
  client limit, per address), the handshake and keepalive deadlines (:mod:`.protocol`);
* **routing**: each performer's frames to the proven data addresses of the clients that follow it;
* **performers' data**: sensor datagrams from allowed sources, decoded (:mod:`~hanim_tools.marg.frames`)
  into the performer's hub (:mod:`.hub`), or frames made elsewhere (an edge, a replay, trackers),
  numbered per performer;
* **resets**: rate-limited per client, counted down (:mod:`.resets`), taken at a frame, told to
  every client of the performer;
* **rates**: tokens to unproven addresses (a bucket for all), resets, assignments;
* **status**: one :class:`~.events.ServerStatus` for every performer.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from hanim_tools.mutup import events as E
from hanim_tools.mutup.actions import Assign, Close, ForwardReset, Notify, Refuse, SendControl, SendDatagram, SendFrames
from hanim_tools.mutup.config import PerformerSpec, ServerConfig, ServerStats
from hanim_tools.mutup.links import ClientLinks
from hanim_tools.mutup.performer import Performer
from hanim_tools.mutup.protocol import encode_panel, shown
from hanim_tools.mutup.resets import Joined, Take
from hanim_tools.mutup.limits import SourceFilter, TokenBucket, shed

__all__ = [
    "ServerConfig", "ServerCore", "ServerStats", "PerformerSpec",
    "SendControl", "SendDatagram", "SendFrames", "Close", "Refuse", "Notify", "ForwardReset", "Assign",
]

PANEL_SLICES = 10  # the streaming clients get the panel in this many slices over its interval
BATCH_BUDGET, SHED_BEHIND = 600, 0.1  # datagrams a turn decodes at most while the timers are this late (s)
BEHIND_WARN = 0.1  # seconds late past which the status line says the server is behind

log = logging.getLogger("hanim_tools.mutup.server")

# A reset takes each sensor heard from within this many seconds, with its latest orientation (the wearer
# stands in the pose as the countdown ends). Longer than the stale time (0.2 s): a loaded machine can be
# that late with a sample, and a sensor a reset leaves out keeps its old calibration.
RESET_HEARD = 1.0


class ServerCore:
    """The server's decisions. Every method takes ``now`` (monotonic seconds) where time matters and
    returns the actions to do, in order."""

    def __init__(self, config: ServerConfig) -> None:
        self.cfg = c = config
        if len(c.parents) != len(c.names):
            raise ValueError("the skeleton needs one parent per joint")
        specs = c.performer_specs()
        self.performers = [Performer(k, s, c) for k, s in enumerate(specs)]
        self.roster = E.Roster(tuple((p.pid, p.name) for p in self.performers))
        self.stats = ServerStats()
        self.sources = SourceFilter(c.sensor_sources)
        self.upstream = E.Upstream("connected", "")
        self.links = ClientLinks(c, self.stats, self.roster, self.layout)
        self._next_panel = 0.0
        self._panel_slice = 0
        self._layout: tuple | None = None  # (what it depends on, the welcome's Layout)
        self._next_status = 0.0
        self._rate = (0.0, 0, 0)  # (time, samples, frames) of the last status line
        self._asked = float("inf")  # the deadline next_deadline last gave
        self._behind = 0.0
        self._reset_peers: dict[tuple, float] = {}  # (address, performer) -> its last reset request
        self._reset_started: dict[int, float] = {}  # performer -> when its last countdown started
        # resets asked for from outside the clients (NATS's .control): at most one a performer per interval
        remote = 1.0 / max(c.reset_interval, 0.05)
        self._remote_resets = [TokenBucket(remote, 2.0) for _ in self.performers]

    # -- what the I/O layer found when it started, and what it counted -----------------------------------
    def bound(self, udp_port: int) -> None:
        """The data socket is bound to ``udp_port`` (the welcome names it; the multicast port follows)."""
        self.links.udp_port = udp_port

    def resets_decided_upstream(self) -> None:
        """Every performer's resets are decided where its frames come from (an edge's origin, a replay,
        an app that solves the pose): requests are forwarded, not counted down here."""
        for p in self.performers:
            p.upstream_resets = True

    def rejected(self, n: int = 1) -> None:
        """Datagrams a source refused before the core saw them (from outside the allowed sources)."""
        self.stats.rejected_sensor_datagrams += n

    # -- the clients' links (the link table decides what is theirs; requests come back here) ---------------
    def accept(self, peer: str, now: float) -> tuple[int, list]:
        """A new TCP connection from ``peer``: its session and the actions (a refused one's are a
        :class:`Refuse`, and :meth:`has` is false for it)."""
        return self.links.accept(peer, now)

    def has(self, session: int) -> bool:
        return self.links.has(session)

    def deadline(self, session: int) -> float:
        """When :meth:`expire` has something to do for this client."""
        return self.links.deadline(session)

    def receive(self, session: int, data: bytes, now: float) -> list:
        """Bytes from a client's control link."""
        out, requests = self.links.receive(session, data, now)
        for client, ev in requests:
            out += self._request(client, ev, now)
        return out + self.links.flush(session)

    def expire(self, session: int, now: float) -> list:
        """The client's deadline passed: a ping, or a drop for a link that timed out."""
        return self.links.expire(session, now)

    def lost(self, session: int, reason: str) -> list:
        """The connection ended (closed by the peer, an error): forget it, say nothing."""
        return self.links.lost(session, reason)

    def slow(self, session: int, reason: str) -> list:
        """The client does not read its control link (its queue passed the limit, or a write did not drain)."""
        return self.links.slow(session, reason)

    def shutdown(self) -> list:
        """Say bye to every client."""
        return self.links.shutdown()

    def datagram(self, data: bytes, addr: tuple, now: float) -> list:
        """A datagram on the data port: a client's probe gets a token for its source address."""
        return self.links.datagram(data, addr, now)

    def targets(self, pid: int) -> tuple:
        return self.links.targets(pid)

    def sent(self, datagrams: int, drops: int) -> None:
        """What the I/O layer managed to send (for the status)."""
        self.stats.datagrams_out += datagrams
        self.stats.send_drops += drops

    def _request(self, client, ev, now: float) -> list:
        """What a logged-in client asked for: the status, a reset, an assignment."""
        conn = client.conn
        if isinstance(ev, E.StatusRequest):
            if not client.may_ask_status(now):
                self.stats.status_limited += 1
                return []
            conn.status(self.status(now).to_json())
            return []
        if isinstance(ev, E.ResetRequest):
            return self._reset_request(client, ev, now)
        if isinstance(ev, E.AssignRequest):
            if not client.may_assign(now, self.cfg.assign_interval):
                self.stats.assigns_limited += 1
                return []
            return [Assign(conn.session, ev.tracker, ev.joint)]
        return []

    def _reset_request(self, client, ev: E.ResetRequest, now: float) -> list:
        """A client's reset: at most one per ``reset_interval`` per connection, and per address and
        performer; (unless from an operator) one countdown started per performer per interval; a
        request while a countdown is pending joins it unless it is stronger (:mod:`.resets`)."""
        conn, interval = client.conn, self.cfg.reset_interval
        operator = conn.name in self.cfg.reset_operators
        if not client.may_reset(now, interval):
            self.stats.resets_limited += 1
            return []
        if ev.performer:
            pid = self.roster.id_of(ev.performer)
            if pid is None:
                log.info("client %d (%s) asked to reset %s, which is no performer here", conn.session,
                         conn.name, shown(ev.performer))
                return []
            pids = [pid]
        else:
            pids = [p.pid for p in self.performers if self.links.follows(client, p.pid)]
        pids = [pid for pid in pids if now - self._reset_peers.get((client.peer, pid), -interval) >= interval]
        if not pids:
            client.drop_reset()
            self.stats.resets_limited += 1
            return []
        dropped = client.reset_taken(now)
        if dropped:
            log.info("client %d (%s): %d reset requests dropped (at most one per %.1f s)", conn.session,
                     conn.name, dropped, interval)
        if len(self._reset_peers) >= 4096:  # the addresses heard from lately, no more
            self._reset_peers = {k: t for k, t in self._reset_peers.items() if now - t < interval}
        out: list = []
        for pid in pids:
            self._reset_peers[(client.peer, pid)] = now
            p = self.performers[pid]
            if not operator and not p.resets.pending and not p.upstream_resets \
                    and now - self._reset_started.get(pid, -interval) < interval:
                self.stats.resets_limited += 1
                continue
            log.info("%s reset%s asked for by client %d (%s)%s", ev.kind, self._of(p), conn.session,
                     conn.name, f", taken in {self.cfg.reset_delay:g} s" if self.cfg.reset_delay else "")
            out += self.request_reset(pid, ev.kind, conn.name, now, operator=operator, requester=client)
        return out

    # -- the performers' data ------------------------------------------------------------------------------
    def performer(self, name: str) -> int | None:
        return self.roster.id_of(name)

    def sensor_datagram(self, pid: int, port_index: int, data: bytes, addr: tuple, now: float, now_us: int) -> list:
        """A datagram that reached sensor port ``port_index`` of performer ``pid``'s suit."""
        if addr[0] not in self.sources:
            self.stats.rejected_sensor_datagrams += 1
            return []
        p = self.performers[pid]
        if not p.intake.take(now):
            # a performer's share: past four times its suit's own rate (and a second's burst) its datagrams are
            # dropped before they are decoded; 71,000-98,000 a second on alice's ports took bob from 100 to
            # 60-92 frames/s and his median latency to 0.7-0.96 s
            self.stats.flooded_sensor_datagrams += 1
            return []
        return self._hub_frames(p, p.take_datagram(port_index, data, now, now_us))

    def sensor_datagrams(self, batch: list[tuple], now: float, now_us: int) -> list:
        """Datagrams that arrived together, each (performer, port index, data, address), in order: each
        performer's frames of the batch go out in one :class:`SendFrames`."""
        if len(batch) > BATCH_BUDGET and self.links.behind > SHED_BEHIND:  # too far behind: the newest of each port
            batch, n = shed(batch, BATCH_BUDGET), len(batch)
            self.stats.shed_sensor_datagrams += n - len(batch)
        out, frames = [], {}
        for pid, port_index, data, addr in batch:
            for a in self.sensor_datagram(pid, port_index, data, addr, now, now_us):
                if isinstance(a, SendFrames):
                    frames.setdefault(a.performer, []).extend(a.frames)
                else:
                    out.append(a)
        return out + [SendFrames(pid, tuple(f), self.targets(pid)) for pid, f in frames.items()]

    def frames(self, pid: int, frames: list[bytes], now: float, *, renumber: bool = False) -> list:
        """Frames made elsewhere (encoded data datagrams: trackers, a replay, an edge), sent as performer
        ``pid``'s (its byte 5); ``renumber``: give them this server's sequence numbers (an edge, whose
        origin may restart)."""
        out = self.performers[pid].take_frames(frames, now, renumber)
        return [SendFrames(pid, tuple(out), self.targets(pid))] if out else []

    def orientations(self, pid: int, quats: np.ndarray, status: np.ndarray, counter: int, now: float,
                     now_us: int) -> list:
        """Orientations fused elsewhere (SlimeVR trackers; an older recording's frames): performer
        ``pid``'s body solves its pose from them here, and its frame goes to its followers."""
        frame = self.performers[pid].take_orientations(quats, status, counter, now_us, now)
        return [SendFrames(pid, (frame,), self.targets(pid))]

    def set_panel(self, rows: list[dict], now: float, push: bool = False) -> list:
        """The panel rows of a source (its trackers), sent with the next panel, or at once (``push``:
        an assignment changed them)."""
        self.performers[0].rows = list(rows)
        return self._panels(now, push=True) if push else []

    def _hub_frames(self, p: Performer, frames: list[bytes]) -> list:
        out: list = []
        for ev in p.hub.take_events():
            name = self.cfg.names[ev.sensor]
            if ev.state == "invalid":
                log.warning("%s: sensor %d (%s): degenerate samples rejected; its estimate is held",
                            self._who(p), ev.sensor, name)
            elif ev.state in ("stale", "live"):
                log.info("%s: sensor %d (%s) is %s", self._who(p), ev.sensor, name, ev.state)
        if frames:
            out.append(SendFrames(p.pid, tuple(frames), self.targets(p.pid)))
        return out

    def _who(self, p: Performer) -> str:
        return f"performer {p.pid} ({p.name})"

    def latest(self, pid: int, now: float) -> tuple[np.ndarray, np.ndarray]:
        """A performer's latest sensor orientations (n, 4) and which are live."""
        return self.performers[pid].latest(now)

    def stale(self, pid: int, now: float) -> list[int]:
        return self.performers[pid].stale(now)

    # -- resets ----------------------------------------------------------------------------------------
    def request_reset(self, pid: int, kind: str, by: str, now: float, *, operator: bool = False,
                      requester=None) -> list:
        """A reset of performer ``pid`` asked for (by a client, a tracker's button, NATS): after the
        countdown, as any; a performer whose resets are decided upstream passes it on."""
        p = self.performers[pid]
        if p.upstream_resets:
            return [ForwardReset(pid, kind, by)]
        actions = p.resets.request(kind, by, now, operator=operator)
        if any(not isinstance(a, Joined) for a in actions):
            self._reset_started[pid] = now
        return self._reset_actions(p, actions, now, requester)

    def remote_reset(self, pid: int, kind: str, by: str, now: float) -> tuple[str, list]:
        """A reset asked for from outside the clients (NATS's ``.control``): why it is refused (empty:
        it is not) and the actions. At most one a performer per reset interval, a burst of two."""
        if not self._remote_resets[pid].take(now):
            self.stats.resets_limited += 1
            return f"rate limited: one per {self.cfg.reset_interval:g} s", []
        return "", self.request_reset(pid, kind, by, now)

    def take_reset(self, pid: int, kind: str, by: str, now: float) -> list:
        """A reset taken now, with no countdown (a recording's, replayed at the frame it was taken at)."""
        return self._reset_actions(self.performers[pid], [Take(kind, by)], now)

    def relay_reset(self, pid: int, kind: str, by: str, behind: int = 0) -> list:
        """A reset taken where this performer's frames come from (an edge's origin): told to its clients,
        taken at the performer's next frame here, or ``behind`` frames before it (the origin's frames from
        its reset on came before the word of it)."""
        p = self.performers[pid]
        return self._take(p, E.ResetNotice((p.next_seq - behind) & 0xFFFFFFFF, by, kind, p.name))

    def relay_pending(self, pid: int, pending: E.ResetPending) -> list:
        return self._tell_pending(self.performers[pid], pending)

    def _reset_actions(self, p: Performer, actions: list, now: float, requester=None) -> list:
        out: list = []
        for a in actions:
            if isinstance(a, Joined):
                # Told to the one who asked, not to everyone: its reset is the one counting down.
                self.stats.resets_joined += 1
                log.debug("%s reset%s by %s joins the pending %s reset by %s", a.kind, self._of(p), shown(a.by),
                          a.pending, shown(a.pending_by))
                if requester is not None:
                    pending = E.ResetPending(a.pending, a.pending_by, a.remaining, "counting", "", p.name)
                    out += self.links.tell([requester], lambda conn: conn.reset_pending(pending))
                continue
            if isinstance(a, Take):
                # The body takes it now: the performer's next frame is the first it calibrates, for every client.
                quats, live = p.latest(now, within=RESET_HEARD)
                changed = p.body.reset(quats, live, a.kind)
                log.info("%s reset%s by %s taken at frame %d (%d sensors)", a.kind, self._of(p), a.by, p.next_seq,
                         len(changed))
                if p.sensors:  # a sensor heard from before, silent now, is named (one never heard has no tracker)
                    silent = np.flatnonzero(~live & np.isfinite(p.hub.last_seen))
                    if len(silent):
                        log.warning("%s reset%s: nothing from %s in the last %g s: %s calibration is unchanged",
                                    a.kind, self._of(p), ", ".join(f"sensor {k} ({self.cfg.names[k]})" for k in silent),
                                    RESET_HEARD, "its" if len(silent) == 1 else "their")
                out += self._take(p, E.ResetNotice(p.next_seq, a.by, a.kind, p.name))
                continue
            if a.state == "cancelled":
                log.info("%s reset%s by %s cancelled: %s", a.kind, self._of(p), a.by, a.reason)
            elif a.state == "waiting":
                log.info("%s reset%s by %s waits for the body to keep still", a.kind, self._of(p), a.by)
            out += self._tell_pending(p, a)
        return out

    def _of(self, p: Performer) -> str:
        return "" if self.roster.single else f" of {p.name}"

    def _take(self, p: Performer, notice: E.ResetNotice) -> list:
        self.stats.resets += 1
        out: list = [Notify(p.pid, notice)]
        out += self.links.tell(self.links.followers(p.pid), lambda conn: conn.reset(notice))
        return out

    def _tell_pending(self, p: Performer, pending: E.ResetPending) -> list:
        pending = dataclasses.replace(pending, performer=p.name)
        out: list = [Notify(p.pid, pending)]
        out += self.links.tell(self.links.followers(p.pid), lambda conn: conn.reset_pending(pending))
        return out

    # -- time ------------------------------------------------------------------------------------------
    def next_deadline(self) -> float:
        """When :meth:`tick` has something to do next."""
        when = min(self._next_panel, self._next_status)
        for p in self.performers:
            if p.sensors:
                when = min(when, p.hub.next_deadline())
            if p.resets.pending:
                when = min(when, p.resets.next_poll)
        self._asked = when
        return when

    @property
    def behind(self) -> float:
        """How late (seconds) the server's timers came, at most, since the last status line: a busy machine
        or a flood holds the loop, and its frames and handshakes wait (it looked like a handshake problem)."""
        return self._behind

    def tick(self, now: float, now_us: int) -> list:
        """What is due at ``now``: hub heartbeats and coalesced instants, reset countdowns, panels, the
        status line."""
        out: list = []
        if self._asked <= now:
            late = now - self._asked
            self._behind = max(self._behind, late)
            self.links.behind = late
        for p in self.performers:
            if p.sensors and now >= p.hub.next_deadline():
                out += self._hub_frames(p, p.tick(now, now_us))
            if p.resets.pending and now >= p.resets.next_poll:
                quats, live = self.latest(p.pid, now)
                out += self._reset_actions(p, p.resets.poll(now, quats, live), now)
        if now >= self._next_panel:
            out += self._panels(now)
        if now >= self._next_status:
            if self._next_status:
                self._status_line(now)
            else:
                self._rate = (now, self._samples(), self._frames_out())
            self._next_status = now + self.cfg.status_interval
        return out

    def _panels(self, now: float, push: bool = False) -> list:
        """The panel, encoded once, to a slice of the streaming clients in turn (``push``: to all now): sent
        to 10,000 at once, it held the loop half a second each second, and their pongs came too late."""
        if not push:
            self._next_panel = now + self.cfg.panel_interval / PANEL_SLICES
            self._panel_slice = (self._panel_slice + 1) % PANEL_SLICES
        clients = self.links.streaming() if push else self.links.streaming(self._panel_slice, PANEL_SLICES)
        data = encode_panel(self.panel(now)[:E.MAX_PANEL]) if clients else b""
        return self.links.tell(clients, lambda conn: conn.panel_encoded(data))

    def panel(self, now: float) -> list[dict]:
        """The sensor panel: each MARG sensor's state, or the rows the performers' source gave."""
        return [row for p in self.performers for row in p.panel(now, self.cfg.names, self.roster.single)]

    def set_upstream(self, state: str, reason: str) -> list:
        """Tell every client where this server's frames come from is down or back (an edge's NATS)."""
        self.upstream = E.Upstream(state, reason)
        if state == "connected":
            log.info("upstream connected again")
        else:
            log.warning("upstream %s: %s", state, reason)
        out: list = []
        out += self.links.tell(self.links.streaming(), lambda conn: conn.upstream(self.upstream))
        return out

    # -- status ----------------------------------------------------------------------------------------
    def layout(self) -> E.Layout:
        """What every welcome states, made again only when it changes (the data port, the calibration)."""
        cfg = self.cfg
        key = (cfg.calibrated if cfg.calibrated is not None else all(p.calibrated for p in self.performers), self.multicast_port)
        if self._layout is None or self._layout[0] != key:
            mc = {"group": cfg.multicast, "port": key[1]} if cfg.multicast else None
            self._layout = key, E.Layout(cfg.names, cfg.parents, cfg.rate_hz, cfg.estimator, mc, calibrated=key[0],
                                         roster=self.roster, bodies=tuple((p.name, p.shape) for p in self.performers),
                                         replay=cfg.replay)
        return self._layout[1]

    @property
    def udp_port(self) -> int:
        return self.links.udp_port

    @property
    def multicast_port(self) -> int:
        return self.cfg.multicast_port or self.links.udp_port + 1

    @property
    def calibrated(self) -> bool:
        return self.layout().calibrated is not False

    def _frames_out(self) -> int:
        return sum(p.frames_out for p in self.performers)

    def _samples(self) -> int:
        return sum(p.hub.samples for p in self.performers)

    def status(self, now: float) -> E.ServerStatus:
        t0, s0, f0 = self._rate
        dt = max(now - t0, 1e-9)
        dec = [d for p in self.performers for d in p.decoders]
        st = self.stats
        return E.ServerStatus(
            clients=len(self.links.streaming()), connections=len(self.links),
            samples_per_s=round((self._samples() - s0) / dt, 1), frames_per_s=round((self._frames_out() - f0) / dt, 1),
            samples=self._samples(), frames=self._frames_out(),
            lost_samples=sum(d.stats.lost for d in dec), crc_errors=sum(d.stats.crc_errors for d in dec),
            duplicate_samples=sum(d.stats.duplicates for d in dec), late_samples=sum(d.stats.late for d in dec),
            bytes_skipped=sum(d.stats.bytes_skipped for d in dec),
            rejected_samples=sum(int(p.bank.rejected.sum()) for p in self.performers),
            estimator_resets=sum(int(p.bank.resets.sum()) for p in self.performers),
            rejected_sensor_datagrams=st.rejected_sensor_datagrams, bad_data_datagrams=st.bad_data_datagrams,
            flooded_sensor_datagrams=st.flooded_sensor_datagrams, shed_sensor_datagrams=st.shed_sensor_datagrams,
            protocol_errors=st.protocol_errors, send_drops=st.send_drops, busy=st.busy,
            slow_dropped=st.slow_dropped,
            stale={p.name: self.stale(p.pid, now) for p in self.performers},
            calibrated=self.calibrated, behind_ms=round(1000 * self._behind, 1))

    def _status_line(self, now: float) -> None:
        st = self.status(now)
        stale = ", ".join(f"{name}: {','.join(self.cfg.names[k] for k in ks)}" if not self.roster.single
                          else ",".join(self.cfg.names[k] for k in ks) for name, ks in st.stale.items() if ks)
        log.info("clients %d | in %.0f samples/s | out %.0f frames/s | lost %d, dup %d, late %d, crc %d, rejected %d%s"
                 " | send drops %d | stale %s%s", st.clients, st.samples_per_s, st.frames_per_s, st.lost_samples,
                 st.duplicate_samples, st.late_samples, st.crc_errors, st.rejected_sensor_datagrams,
                 f", shed {st.shed_sensor_datagrams} (behind)" if st.shed_sensor_datagrams else "", st.send_drops,
                 stale or "none", "" if st.calibrated else " | NOMINAL calibration")
        if st.behind_ms > BEHIND_WARN * 1000:
            log.warning("the server is behind: its timers came up to %.0f ms late in the last %g s (the machine "
                        "is busy, or a flood holds it): frames go out late and logins may time out",
                        st.behind_ms, self.cfg.status_interval)
        self._behind = 0.0
        self._rate = (now, self._samples(), self._frames_out())
