"""The server's sans-I/O data path, driven with a fake clock: grouping per instant, coalescing,
heartbeats, stale and invalid sensors. No sockets, no sleeps. (The hub gives instants; the performer
encodes them, tested through the core.)"""

from __future__ import annotations

import numpy as np
import pytest

from hanim_tools.marg import sim
from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.frames import Sample
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.hub import Hub, HubConfig, SensorChange


@pytest.fixture(scope="module")
def rec():
    return sim.simulate(sim.builtin_motion("arm-raise"), duration=2.0)


def samples(rec, i: int, sensors=range(15)) -> list[Sample]:
    return [Sample(j, i & 0xFFFF, tuple(int(v) for v in rec.counts[i, j])) for j in sensors]


def hub_for(rec, **kw) -> Hub:
    return Hub(SensorBank(rec.calibration, 100.0), HubConfig(**kw))


def test_one_frame_per_instant_as_soon_as_every_sensor_reported(rec):
    hub = hub_for(rec)
    t = 10.0
    out = []
    for i in range(5):
        parts = samples(rec, i)
        assert hub.add(parts[:7], t, 1000) == []  # half the sensors: wait for the rest
        got = hub.add(parts[7:], t + 0.0005, 1000)
        assert len(got) == 1
        out += got
        t += 0.01
    frames = out
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4] and [f.counter for f in frames] == [0, 1, 2, 3, 4]
    assert all((f.bits == 0).all() for f in frames)


def test_two_instants_in_one_batch_give_two_frames_in_order(rec):
    hub = hub_for(rec)
    got = hub.add(samples(rec, 0) + samples(rec, 1), 1.0, 0)
    assert [f.counter for f in got] == [0, 1]


def test_a_missing_sensor_is_waited_for_only_the_coalescing_time_then_goes_stale(rec):
    hub = hub_for(rec, coalesce=0.002, stale_after=0.2, heartbeat=0.1)
    hub.add(samples(rec, 0), 0.0, 0)
    t = 0.01
    frames = []
    for i in range(1, 40):  # sensor 4 falls silent
        assert hub.add(samples(rec, i, [j for j in range(15) if j != 4]), t, 0) == [] or i > 20
        deadline = hub.next_deadline()
        if deadline <= t + 0.002 + 1e-9:
            assert hub.tick(deadline - 1e-4, 0) == []  # not yet
            frames += hub.tick(deadline, 0)
        t += 0.01
    status = [f.bits for f in frames]
    assert status[0][4] == 0 and status[-1][4] & D.STATUS_STALE and status[-1][3] == 0
    assert SensorChange(4, "stale") in hub.take_events()
    # Once stale, the silent sensor is no longer waited for: frames go out at once.
    assert len(hub.add(samples(rec, 40, [j for j in range(15) if j != 4]), t, 0)) == 1


def test_heartbeats_while_every_sensor_is_silent(rec):
    hub = hub_for(rec, heartbeat=0.1)
    hub.add(samples(rec, 0), 0.0, 0)
    assert hub.next_deadline() == pytest.approx(0.1)
    assert hub.tick(0.05, 0) == []
    beats = hub.tick(0.1, 123) + hub.tick(0.2, 456) + hub.tick(0.31, 789)
    frames = beats
    assert [f.timestamp_us for f in frames] == [123, 456, 789]
    assert frames[-1].bits.tolist() == [D.STATUS_STALE] * 15


def test_a_degenerate_sample_is_flagged_and_never_reaches_a_frame_as_nan(rec):
    hub = Hub(SensorBank(None, 100.0, estimator="quest"), HubConfig())
    hub.add(samples(rec, 0), 0.0, 0)
    bad = samples(rec, 1)
    bad[6] = Sample(6, 1, (2048,) * 9)  # zero gyro, acceleration and field on nominal calibration
    (f,) = hub.add(bad, 0.01, 0)
    assert f.bits[6] & D.STATUS_INVALID and np.isfinite(f.quats).all()
    assert SensorChange(6, "invalid") in hub.take_events()
    (f,) = hub.add(samples(rec, 2), 0.02, 0)
    assert f.bits[6] == 0


def test_sensor_numbers_beyond_the_skeleton_are_ignored_and_counted(rec):
    hub = Hub(SensorBank(rec.calibration, 100.0, n_sensors=4), HubConfig(n_sensors=4))
    got = hub.add(samples(rec, 0, range(6)), 0.0, 0)
    assert len(got) == 1 and hub.ignored == 2
    assert got[0].quats.shape == (4, 4) and got[0].bits.shape == (4,)


def test_stragglers_of_a_sent_instant_ride_with_the_next_frame(rec):
    """On a busy server an instant may go out on its coalescing deadline with sensors missing;
    they are taken when they come and sent with the next instant, so there is still one frame
    per instant."""
    hub = hub_for(rec, coalesce=0.002)
    hub.add(samples(rec, 0), 0.0, 0)
    parts = samples(rec, 1)
    assert hub.add(parts[:10], 0.01, 0) == []
    (first,) = hub.tick(0.0121, 0)  # the deadline: sent without sensors 10-14
    assert hub.add(parts[10:], 0.013, 0) == []  # the stragglers: no frame of their own
    assert hub.stragglers == 5
    (second,) = hub.add(samples(rec, 2), 0.02, 0)
    assert (first.counter, second.counter) == (1, 2) and hub.frames == 3


def test_a_restarted_sensor_counter_is_not_taken_for_stragglers(rec):
    hub = hub_for(rec)
    def at(i, counter):
        return [s._replace(counter=counter) for s in samples(rec, i)]

    for i in range(5):
        assert len(hub.add(at(i, 300 + i), i * 0.01, 0)) == 1
    # The sensors restart counting from 0: far behind the last instant sent, so new instants.
    assert len(hub.add(at(5, 0), 0.05, 0)) == 1 and hub.stragglers == 0
