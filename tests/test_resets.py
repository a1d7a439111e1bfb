"""Resets people expect: a countdown before the reset is taken, optionally a body that keeps still,
the latest request winning; the sans-I/O scheduler, then a live server and two clients."""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from hanim_tools import quat
from hanim_tools.mutup.events import ResetPending
from hanim_tools.mutup.resets import Joined, ResetScheduler, Take

from .helpers import Frames, Sensors, client, serving, until


def test_a_reset_is_taken_after_its_countdown():
    s = ResetScheduler(delay=3.0)
    assert s.request("full", "alice", 10.0) == [ResetPending("full", "alice", 3.0, "counting")]
    assert s.poll(12.9) == [] and s.pending
    assert s.poll(13.0) == [Take("full", "alice")] and not s.pending
    assert s.poll(14.0) == []


def test_no_delay_takes_it_at_once_and_only_a_stronger_request_replaces_a_pending_one():
    assert ResetScheduler(delay=0).request("yaw", "bob", 1.0) == [Take("yaw", "bob")]
    s = ResetScheduler(delay=2.0)
    s.request("yaw", "alice", 0.0)
    out = s.request("mounting", "bob", 1.0)  # stronger: the yaw countdown is cancelled, the mounting one runs
    assert out[0].state == "cancelled" and "mounting reset from bob" in out[0].reason
    assert out[1] == ResetPending("mounting", "bob", 2.0, "counting")
    # equal or weaker: it joins the pending countdown, which goes on undisturbed
    assert s.request("mounting", "mallory", 1.5) == [Joined("mounting", "mallory", "mounting", "bob", 1.5)]
    assert s.request("yaw", "mallory", 2.0)[0].pending == "mounting"
    assert s.poll(2.5) == [] and s.poll(3.0) == [Take("mounting", "bob")]
    # an operator replaces any
    s.request("full", "alice", 4.0)
    out = s.request("yaw", "operator", 4.5, operator=True)
    assert [x.state for x in out] == ["cancelled", "counting"] and out[1].kind == "yaw"


def _turning(t: float) -> np.ndarray:
    q = np.tile(quat.identity(), (15, 1))
    q[9] = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), 0.5 * t)  # the left upper arm swings, 29°/s
    return q


def test_when_still_waits_for_the_body_and_gives_up_after_its_timeout():
    live = np.ones(15, dtype=bool)
    s = ResetScheduler(delay=1.0, when_still=True, still_timeout=2.0)
    s.request("full", "alice", 0.0)
    out = []
    for k in range(1, 60):  # moving for 2 s, still after
        t = k * 0.05
        out += s.poll(t, _turning(min(t, 2.0)), live)
    assert out[0] == ResetPending("full", "alice", 0.0, "waiting")
    assert out[1] == Take("full", "alice")
    assert len(out) == 2
    # Taken at the first instant the last 0.5 s turned less than 3°: still from 2.0 s, and the
    # 0.1 s before that turned 2.9°, so at 2.4 s.
    s.request("full", "alice", 0.0)
    taken = None
    for k in range(1, 60):
        t = k * 0.05
        if s.poll(t, _turning(min(t, 2.0)), live) == [Take("full", "alice")]:
            taken = t
    assert taken is not None and abs(taken - 2.4) < 1e-9
    # A body that never keeps still: cancelled after the timeout, with the reason.
    s.request("yaw", "bob", 0.0)
    out = []
    for k in range(1, 100):
        out += s.poll(k * 0.05, _turning(k * 0.05), live)
    assert [o.state for o in out] == ["waiting", "cancelled"] and "did not keep still for 2 s" in out[1].reason
    assert not s.pending
    # A stale sensor does not count, however it moves.
    s.request("full", "carol", 0.0)
    dead = live.copy()
    dead[9] = False
    out = []
    for k in range(1, 40):
        out += s.poll(k * 0.05, _turning(k * 0.05), dead)
    assert out == [Take("full", "carol")]


def test_the_server_counts_down_tells_every_client_and_logs_who(caplog):
    async def main():
        async with serving(reset_delay=0.6) as (server, base, port), Sensors(base):
            asker, watcher = client(port, name="alice"), client(port, name="watcher")
            got = [Frames(asker), Frames(watcher)]
            await got[0].until(10)
            await got[1].until(10)
            seq_asked = server.core.performers[0].next_seq
            t_asked = time.monotonic()
            await asker.request_reset("yaw")
            pending, notices = [], []

            def heard() -> bool:
                pending.extend(watcher.take_pending())
                notices.extend((n, time.monotonic() - t_asked) for n in watcher.take_resets())
                return bool(notices)

            await until(heard, 5, "the reset notice")
            await got[1].until(lambda fs: fs[-1].seq >= notices[0][0].seq)
            frames = await got[1].close()
            await got[0].close()
            return seq_asked, pending, notices, frames

    with caplog.at_level(logging.INFO, logger="hanim_tools"):
        seq_asked, pending, notices, frames = asyncio.run(asyncio.wait_for(main(), 30))
    assert pending == [ResetPending("yaw", "alice", 0.6, "counting")]
    assert len(notices) == 1
    notice, after = notices[0]
    assert notice.kind == "yaw" and notice.by == "alice" and notice.performer == "default"
    assert 0.55 <= after <= 1.2, after  # after the countdown, not at once
    assert notice.seq >= seq_asked + 40  # at 100 frames a second, 0.6 s of frames later
    assert any(f.seq == notice.seq for f in frames)
    text = caplog.text
    assert "yaw reset asked for by client" in text and "(alice), taken in 0.6 s" in text
    assert f"yaw reset by alice taken at frame {notice.seq}" in text
