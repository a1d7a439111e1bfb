"""When a reset is taken, sans-I/O: a delay with a countdown, and optionally a body that keeps still.

People ask for a reset and then need a moment to stand in the pose (SlimeVR's resets count down
for the same reason). :class:`ResetScheduler` takes requests and the time, and says what to tell
the clients: :class:`~.events.ResetPending` notices while it counts or waits, then the reset to
take at the current frame. The server feeds it the sensors' latest orientations so that, with
``when_still``, the reset waits until every live sensor turned less than ``still_degrees`` over
``still_window`` seconds, or gives up after ``still_timeout``.

A countdown cannot be blocked: while one is pending, a new request replaces it only if it is of a
stronger kind (yaw < mounting < full) or comes from an operator; any other request joins it (the
reset asked for is coming) and is told so, not everyone. So one client asking twice a second can
neither cancel an honest reset nor keep one from being taken, and each countdown sends at most
four notices to everyone: counting, two escalations, and the end.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hanim_tools.mutup.events import ResetPending

__all__ = ["ResetScheduler", "Take", "Joined", "STRENGTH"]

STRENGTH = {"yaw": 0, "mounting": 1, "full": 2}


@dataclass(frozen=True)
class Take:
    """Take this reset now."""

    kind: str
    by: str


@dataclass(frozen=True)
class Joined:
    """The request was not taken on its own: a countdown of an equal or stronger kind is pending."""

    kind: str
    by: str
    pending: str  # the kind counting down
    pending_by: str
    remaining: float  # seconds until it is due


class ResetScheduler:
    def __init__(self, delay: float = 3.0, when_still: bool = False, still_timeout: float = 10.0,
                 still_degrees: float = 3.0, still_window: float = 0.5, poll_interval: float = 0.05) -> None:
        self.delay = max(0.0, delay)
        self.when_still = when_still
        self.still_timeout = still_timeout
        self.still_cos = np.cos(np.radians(still_degrees) / 2)
        self.still_window = still_window
        self._kind: str | None = None
        self._by = ""
        self._due = 0.0
        self._waiting_since: float | None = None
        self._history: deque = deque()
        self.poll_interval = poll_interval
        self.next_poll = 0.0  # while pending: when to call poll() next

    @property
    def pending(self) -> bool:
        return self._kind is not None

    def request(self, kind: str, by: str, now: float, operator: bool = False) -> list:
        """A reset asked for. While one is pending, a stronger kind or an ``operator`` replaces it (the
        pending one is cancelled); any other request joins it (:class:`Joined`)."""
        out: list = []
        if self._kind is not None:
            if not operator and STRENGTH[kind] <= STRENGTH[self._kind]:
                return [Joined(kind, by, self._kind, self._by, max(0.0, self._due - now))]
            out.append(ResetPending(self._kind, self._by, 0.0, "cancelled", f"replaced by a {kind} reset from {by}"))
        if self.delay == 0 and not self.when_still:
            self._kind = None
            return out + [Take(kind, by)]
        self._kind, self._by, self._due = kind, by, now + self.delay
        self.next_poll = now + min(self.poll_interval, self.delay)
        self._waiting_since = None
        self._history.clear()
        return out + [ResetPending(kind, by, self.delay, "counting")]

    def poll(self, now: float, quats: np.ndarray | None = None, live: np.ndarray | None = None) -> list:
        """Called often while :attr:`pending`: the sensors' latest orientations (n, 4) and which are live."""
        if self._kind is None:
            return []
        self.next_poll = now + self.poll_interval
        if quats is not None and self.when_still:
            self._history.append((now, np.array(quats, dtype=float), np.asarray(live, dtype=bool)))
            while self._history and now - self._history[0][0] > 2 * self.still_window:
                self._history.popleft()
        if now < self._due:
            return []
        kind, by = self._kind, self._by
        if not self.when_still or self._still(now):
            self._kind = None
            return [Take(kind, by)]
        if self._waiting_since is None:
            self._waiting_since = now
            return [ResetPending(kind, by, 0.0, "waiting")]
        if now - self._waiting_since >= self.still_timeout:
            self._kind = None
            return [ResetPending(kind, by, 0.0, "cancelled",
                                 f"the body did not keep still for {self.still_timeout:g} s")]
        return []

    def _still(self, now: float) -> bool:
        """Every sensor live over the window turned less than the threshold from each of its samples to now."""
        if not self._history or now - self._history[0][0] < self.still_window:
            return False
        t_last, q_last, live_last = self._history[-1]
        for t, q, live in self._history:
            if t_last - t > self.still_window:
                continue
            both = live & live_last
            dots = np.abs(np.sum(q[both] * q_last[both], axis=1))
            if np.any(dots < self.still_cos):
                return False
        return True
