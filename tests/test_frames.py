"""Raw MARG codec: round trips, resynchronisation, splits, counting, never raising."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hanim_tools.marg import frames
from hanim_tools.marg.frames import Decoder, encode_frame, encode_sample

counts9 = st.lists(st.integers(0, 4095), min_size=9, max_size=9)


def test_crc_check_value():
    assert frames.crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE


def test_sizes():
    assert len(encode_sample(3, 7, [0] * 9)) == frames.SAMPLE_SIZE == 21
    assert len(encode_frame(0, {j: [0] * 9 for j in range(15)})) == frames.frame_size(15) == 218


@given(counts9, st.integers(0, 15))
def test_pack_round_trip(c, status):
    got, st_ = frames.unpack_counts(frames.pack_counts(c, status))
    assert list(got) == c and st_ == status


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 14), st.integers(0, 65535), counts9, st.integers(0, 15)), min_size=1,
                max_size=20), st.lists(st.integers(1, 60), min_size=1, max_size=10))
def test_sample_stream_round_trips_through_any_split(samples, cuts):
    # Each sample one counter on from the previous one of its sensor (a repeated counter is a duplicate).
    start: dict[int, int] = {}
    samples = [(s, start.setdefault(s, c) + sum(1 for x in samples[:i] if x[0] == s), v, f)
               for i, (s, c, v, f) in enumerate(samples)]
    samples = [(s, c & 0xFFFF, v, f) for s, c, v, f in samples]
    stream = b"".join(encode_sample(s, c, v, f) for s, c, v, f in samples)
    dec = Decoder()
    got, pos, k = [], 0, 0
    while pos < len(stream):
        step = cuts[k % len(cuts)]
        got.extend(dec.feed(stream[pos:pos + step]))
        pos += step
        k += 1
    assert [(g.sensor, g.counter, list(g.counts), g.status) for g in got] == [
        (s, c, v, f) for s, c, v, f in samples]
    assert dec.stats.crc_errors == 0 and dec.stats.bytes_skipped == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.dictionaries(st.integers(0, 15), counts9, min_size=1, max_size=16), min_size=1, max_size=8),
       st.integers(1, 250))
def test_frame_stream_round_trips_in_fixed_packets(frames_, packet):
    stream = b"".join(encode_frame(i, f) for i, f in enumerate(frames_))
    dec = Decoder()
    got = []
    for i in range(0, len(stream), packet):
        got.extend(dec.feed(stream[i:i + packet]))
    want = [(i, s, f[s]) for i, f in enumerate(frames_) for s in sorted(f)]
    assert [(g.counter, g.sensor, list(g.counts)) for g in got] == want
    assert dec.stats.frames == len(frames_)


def test_resynchronises_after_garbage_and_counts_it():
    good = [encode_sample(1, i, [i] * 9) for i in range(5)]
    junk = b"\xaa\x55garbage\xaa\xaa\x66\x01"
    stream = good[0] + junk + good[1] + b"\x00" * 7 + good[2] + good[3][:10] + good[4]
    dec = Decoder()
    got = dec.feed(stream)
    assert [g.counter for g in got] == [0, 1, 2, 4]
    assert dec.stats.bytes_skipped > 0 and dec.stats.crc_errors >= 1
    assert dec.stats.lost == 1 and dec.stats.lost_by_sensor == {1: 1}  # counter 3 never arrived


def test_corrupted_crc_is_dropped():
    s = bytearray(encode_sample(2, 9, [5] * 9))
    s[8] ^= 0x01
    dec = Decoder()
    assert dec.feed(bytes(s) + encode_sample(2, 10, [6] * 9))[0].counter == 10
    assert dec.stats.crc_errors == 1


def test_counter_wraps_without_counting_loss():
    dec = Decoder()
    dec.feed(encode_sample(0, 65535, [0] * 9) + encode_sample(0, 0, [0] * 9))
    assert dec.stats.lost == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_never_raises_and_never_grows_on_hostile_bytes(data):
    dec = Decoder()
    dec.feed(data)
    dec.feed(data[::-1])
    assert len(dec._buf) <= frames.frame_size(16)
    # A good sample after any garbage is still found.
    got = dec.feed(b"\x00" * 240 + encode_sample(4, 1, [1] * 9))
    assert any(g.sensor == 4 and g.counter == 1 for g in got)


def test_bad_arguments_to_the_encoder():
    with pytest.raises(ValueError):
        encode_sample(1, 0, [4096] + [0] * 8)
    with pytest.raises(ValueError):
        encode_frame(0, {16: [0] * 9})
    assert frames.unpack_counts(frames.pack_counts(range(9)))[0] == tuple(range(9))


def test_duplicates_and_late_samples_are_dropped_and_loss_is_counted_right():
    """The findings: 400 duplicated datagrams gave 400 samples; 200 shuffled samples were 6,652 'lost'."""
    rng = np.random.default_rng(1)
    dec = Decoder()
    got = []
    for c in range(200):
        d = encode_sample(5, c, [c % 4096] * 9)
        got += dec.feed(d) + dec.feed(d)  # every datagram twice
    assert [g.counter for g in got] == list(range(200))
    assert dec.stats.duplicates == 200 and dec.stats.lost == 0
    dec = Decoder()
    order = np.arange(200)
    for k in range(0, 200, 10):  # reordered within blocks of ten, as a network may
        rng.shuffle(order[k:k + 10])
    got = [g for c in order for g in dec.feed(encode_sample(6, int(c), [1] * 9))]
    counters = [g.counter for g in got]
    assert counters == sorted(counters)  # what goes on is in order: late ones are dropped
    assert len(got) + dec.stats.late == 200 and dec.stats.lost == 0 and dec.stats.duplicates == 0
    # Real loss is still loss: every third sample never comes.
    dec = Decoder()
    for c in range(300):
        if c % 3:
            dec.feed(encode_sample(7, c, [1] * 9))
    assert dec.stats.lost == 99 and dec.stats.late == 0


# -- the compact layout: 16 bytes a sample, for the thesis's 19,200 baud serial link ---------------------

def test_compact_sample_fits_the_thesis_link():
    assert frames.crc8(b"123456789") == 0xF4  # CRC-8/SMBUS
    assert len(frames.encode_compact(0, [0] * 9)) == frames.COMPACT_SIZE == 16
    bits_per_s = lambda size: size * 10 * 100  # 8N1 framing: 10 line bits a byte, 100 samples a second
    assert bits_per_s(frames.SAMPLE_SIZE) == 21_000 > 19_200 >= bits_per_s(frames.COMPACT_SIZE) == 16_000


@settings(max_examples=200, deadline=None)
@given(st.lists(counts9, min_size=1, max_size=40), st.integers(0, 65535), st.lists(st.integers(1, 50), min_size=1,
                                                                                  max_size=10))
def test_compact_stream_round_trips_through_any_split(counts, c0, cuts):
    stream = b"".join(frames.encode_compact(c0 + i, c) for i, c in enumerate(counts))
    dec = Decoder(compact_sensor=6)
    out, pos, k = [], 0, 0
    while pos < len(stream):
        n = cuts[k % len(cuts)]
        out += dec.feed(stream[pos:pos + n])
        pos += n
        k += 1
    assert [s.counts for s in out] == [tuple(c) for c in counts]
    assert all(s.sensor == 6 for s in out)
    # The first counter is its low 4 bits; from then on they count on, unwrapped.
    assert [s.counter for s in out] == [((c0 & 0xF) + i) & 0xFFFF for i in range(len(counts))]
    assert [s.status for s in out] == [int(0 in c or 4095 in c) for c in counts]  # saturation from the counts
    assert dec.stats.lost == dec.stats.crc_errors == dec.stats.bytes_skipped == 0


def test_compact_resynchronises_counts_loss_and_shares_one_clock_across_sensors():
    clock = frames.CounterClock()
    a, b = Decoder(0, clock), Decoder(1, clock)
    # Sensor 0's first sample is counter 15, sensor 1's first is 16 (its low bits 0): one instant apart,
    # so the clock must place 16 after 15, not at 0.
    assert [s.counter for s in a.feed(frames.encode_compact(15, [5] * 9))] == [15]
    assert [s.counter for s in b.feed(frames.encode_compact(16, [5] * 9))] == [16]
    # Garbage, a corrupted sample, then 3 samples lost: resynchronised, each counted.
    bad = bytearray(frames.encode_compact(17, [7] * 9))
    bad[5] ^= 0x40
    data = b"\xa5\x00junk" + bytes(bad) + frames.encode_compact(21, [9] * 9)
    got = a.feed(data)
    assert [(s.counter, s.counts[0]) for s in got] == [(21, 9)]
    assert a.stats.crc_errors >= 1 and a.stats.bytes_skipped > 0 and a.stats.lost == 5  # 16 through 20
    assert a.feed(frames.encode_compact(21, [9] * 9)) == [] and a.stats.duplicates == 1


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=400))
def test_compact_never_raises_and_never_grows_on_hostile_bytes(data):
    dec = Decoder(compact_sensor=2)
    for k in range(0, len(data), 37):
        dec.feed(data[k:k + 37])
    assert len(dec._buf) <= frames.COMPACT_SIZE


def test_one_sample_numbered_far_ahead_does_not_freeze_its_sensor():
    """Issue 31, item 12: one MARG sample numbered 250 ahead made every true sample after it "late" and the
    live sensor stale from 0.21 s to 2.45 s. A leap is taken only when the next sample continues from it."""
    from hanim_tools.marg.frames import Decoder, encode_sample

    dec = Decoder()
    c = [2048] * 9
    got = []
    for k in range(30):
        got += dec.feed(encode_sample(3, k, c))
        if k == 20:
            got += dec.feed(encode_sample(3, k + 250, c))  # the rogue one
    assert [s.counter for s in got] == list(range(30)) and dec.stats.leaps == 1
    # a real leap (a sensor that lost a second) is taken at its second sample
    for k in (200, 201, 202):
        got += dec.feed(encode_sample(3, k, c))
    assert [s.counter for s in got][-2:] == [201, 202]
