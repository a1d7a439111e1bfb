"""Raw MARG sample codec: per-sensor samples and 15-channel frames (spec: docs/marg.md).

A MARG sample is nine 12-bit ADC counts (0..4095): angular rate x, y, z,
acceleration x, y, z, magnetic field x, y, z, in that order. Two wire
layouts carry them:

*sample* (one sensor per stream, the thesis's 3-channel control unit)::

    AA 55 | id | counter (u16 LE) | 9 x 12 bit + 4 status bits (14 bytes) | CRC-16 (LE)   = 21 bytes

*frame* (all sensors in one stream, the planned 15-channel unit)::

    AA 66 | counter (u16 LE) | mask (u16 LE) | 14 bytes per sensor set in mask | CRC-16 (LE)
    = 8 + 14 n bytes (218 for 15 sensors)

*compact* (one sensor per stream, fits the thesis's 19,200 baud link at 100 Hz)::

    A5 | counter (4 bit) + 9 x 12 bit (14 bytes, LE) | CRC-8   = 16 bytes

The compact sample names no sensor (its stream, a port per sensor, does) and keeps a
4-bit counter, which the decoder unwraps against the other sensors' counters; a
saturated channel shows as a count of 0 or 4095, so no status bits are sent.

The CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF) over
everything after the sync bytes; the compact layout's is CRC-8/SMBUS
(polynomial 0x07, initial 0) over the 14 bytes between sync and check. Serial adapters cut the byte stream into
datagrams of a fixed size without regard for these boundaries, so the
:class:`Decoder` is incremental: bytes in, samples out. It finds the sync
pattern, checks length and CRC, resynchronises after garbage, loss or a
split, counts what it drops, and never raises on bad bytes.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

__all__ = [
    "Sample",
    "Decoder",
    "DecoderStats",
    "encode_sample",
    "encode_frame",
    "pack_counts",
    "unpack_counts",
    "crc16",
    "SAMPLE_SIZE",
    "FRAME_HEADER",
    "PAYLOAD_SIZE",
    "frame_size",
    "MAX_SENSORS",
    "COMPACT_SIZE",
    "LAYOUTS",
    "encode_compact",
    "crc8",
    "CounterClock",
]

SYNC_SAMPLE = b"\xaa\x55"
SYNC_FRAME = b"\xaa\x66"
PAYLOAD_SIZE = 14
SAMPLE_SIZE = 2 + 1 + 2 + PAYLOAD_SIZE + 2
FRAME_HEADER = 2 + 2 + 2
MAX_SENSORS = 16
CHANNELS = 9
SYNC_COMPACT = 0xA5
COMPACT_SIZE = 1 + 14 + 1
LAYOUTS = ("sensor", "frame", "compact")  # the raw layouts; 'sensor' and 'compact' use a port per sensor


def _crc8_table(poly: int = 0x07) -> bytes:
    table = bytearray(256)
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[b] = c
    return bytes(table)


_CRC8 = _crc8_table()


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS of ``data`` (polynomial 0x07, initial 0, no reflection; b"123456789" gives 0xF4)."""
    c = 0
    for b in data:
        c = _CRC8[c ^ b]
    return c


def frame_size(n_sensors: int) -> int:
    """Bytes of a 15-channel-layout frame carrying ``n_sensors`` samples."""
    return FRAME_HEADER + PAYLOAD_SIZE * n_sensors + 2


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1).

    binascii.crc_hqx is this CRC (polynomial 0x1021, not reflected), in C.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def pack_counts(counts, status: int = 0) -> bytes:
    """Nine 12-bit counts and 4 status bits as 14 bytes (little-endian nibble packing)."""
    c = [int(v) for v in counts]
    if len(c) != CHANNELS or any(not 0 <= v <= 0xFFF for v in c):
        raise ValueError(f"need nine counts in 0..4095, got {c}")
    if not 0 <= status <= 0xF:
        raise ValueError(f"status must fit in 4 bits, got {status}")
    out = bytearray()
    for i in range(0, 8, 2):
        a, b = c[i], c[i + 1]
        out += bytes((a & 0xFF, (a >> 8) | ((b & 0xF) << 4), b >> 4))
    out += bytes((c[8] & 0xFF, (c[8] >> 8) | (status << 4)))
    return bytes(out)


def unpack_counts(payload: bytes) -> tuple[tuple[int, ...], int]:
    """The inverse of :func:`pack_counts`: (nine counts, status).

    The packing puts count i at bits 12 i .. 12 i + 11 of the payload read as
    one little-endian integer, and the status at bits 108..111.
    """
    v = int.from_bytes(payload[:PAYLOAD_SIZE], "little")
    return (v & 0xFFF, v >> 12 & 0xFFF, v >> 24 & 0xFFF, v >> 36 & 0xFFF, v >> 48 & 0xFFF,
            v >> 60 & 0xFFF, v >> 72 & 0xFFF, v >> 84 & 0xFFF, v >> 96 & 0xFFF), v >> 108 & 0xF


def encode_sample(sensor: int, counter: int, counts, status: int = 0) -> bytes:
    """One per-sensor sample (21 bytes)."""
    if not 0 <= sensor <= 0xFF:
        raise ValueError(f"sensor id must be 0..255, got {sensor}")
    body = bytes((sensor,)) + struct.pack("<H", counter & 0xFFFF) + pack_counts(counts, status)
    return SYNC_SAMPLE + body + struct.pack("<H", crc16(body))


def encode_frame(counter: int, samples: dict[int, object], status: dict[int, int] | None = None) -> bytes:
    """One 15-channel frame: ``samples`` maps sensor numbers (0..15) to nine counts."""
    status = status or {}
    mask = 0
    payload = bytearray()
    for sensor in sorted(samples):
        if not 0 <= sensor < MAX_SENSORS:
            raise ValueError(f"sensor number must be 0..15 in a frame, got {sensor}")
        mask |= 1 << sensor
        payload += pack_counts(samples[sensor], status.get(sensor, 0))
    body = struct.pack("<HH", counter & 0xFFFF, mask) + bytes(payload)
    return SYNC_FRAME + body + struct.pack("<H", crc16(body))


def encode_compact(counter: int, counts) -> bytes:
    """One compact sample (16 bytes): sync, the counter's low 4 bits and nine 12-bit counts, CRC-8."""
    c = [int(v) for v in counts]
    if len(c) != CHANNELS or any(not 0 <= v <= 0xFFF for v in c):
        raise ValueError(f"need nine counts in 0..4095, got {c}")
    v = counter & 0xF
    for i, x in enumerate(c):
        v |= x << (4 + 12 * i)
    body = v.to_bytes(14, "little")
    return bytes((SYNC_COMPACT,)) + body + bytes((crc8(body),))


class CounterClock:
    """The newest full sample counter seen on any of a group's compact streams.

    A compact sample carries only its counter's low 4 bits. A sensor's first sample
    takes the full counter nearest this clock with those bits, so that every sensor
    of one suit counts alike (the hub groups an instant by the counter).
    """

    def __init__(self) -> None:
        self.latest: int | None = None

    def nearest(self, low: int) -> int:
        if self.latest is None:
            return low
        return (self.latest + ((low - self.latest + 8) & 0xF) - 8) & 0xFFFF


class Sample(NamedTuple):
    """One decoded MARG sample: raw counts of one sensor at one instant."""

    sensor: int
    counter: int
    counts: tuple[int, ...]  # nine counts: gyr xyz, acc xyz, mag xyz
    status: int = 0


@dataclass
class DecoderStats:
    """What the decoder saw and dropped (counted, never raised)."""

    bytes_in: int = 0
    samples: int = 0
    frames: int = 0
    bytes_skipped: int = 0  # garbage between valid samples/frames
    crc_errors: int = 0
    lost: int = 0  # samples missing according to the counters (and never delivered)
    duplicates: int = 0  # dropped: the same counter again
    late: int = 0  # dropped: behind the newest counter of their sensor (reordered)
    leaps: int = 0  # dropped: ahead by more than Decoder.LEAP with no sample after to confirm it
    lost_by_sensor: dict[int, int] = field(default_factory=dict)


class Decoder:
    """Incremental decoder for both layouts, mixed freely in one stream.

    :meth:`feed` takes any bytes (a datagram, part of one, several) and
    returns the complete samples found so far. A sample split across
    datagrams is completed by the next :meth:`feed`. The buffer never holds
    more than one maximal frame, so a hostile stream cannot grow it.
    """

    _MAX = frame_size(MAX_SENSORS)
    REORDER_WINDOW = 256  # samples: a counter less than this far behind is late, further is a restart
    LEAP = 50  # samples: a counter further ahead than this waits for the next sample to confirm it
    _WINDOW_MASK = (1 << REORDER_WINDOW) - 1

    def __init__(self, compact_sensor: int | None = None, clock: CounterClock | None = None) -> None:
        """``compact_sensor``: decode the compact layout, for this sensor's stream (with the group's
        ``clock``); otherwise both the sample and the frame layout."""
        self._buf = bytearray()
        self.stats = DecoderStats()
        self.compact_sensor = compact_sensor
        self.clock = clock or CounterClock()
        self._last_counter: dict[int, int] = {}
        # per sensor: (bit k set = counter newest - k was skipped and has not come, samples since the first)
        self._missing: dict[int, tuple[int, int]] = {}
        self._leap: dict[int, int] = {}  # per sensor: a counter that leaped ahead, not yet confirmed

    def _accept(self, sensor: int, counter: int) -> bool:
        """Whether a sample is new, by its sensor's 16-bit counter; counts loss, duplicates and late ones.

        A counter ahead of the newest (by less than half the counter range) is
        new, and the counters it skips are counted lost; one more than :attr:`LEAP` ahead only once the
        next sample continues from it (a lone sample numbered far ahead is dropped, as ``leaps``). The same counter again
        is a duplicate. One up to :attr:`REORDER_WINDOW` behind is a duplicate
        of one already seen, or a late arrival: late ones are dropped too (the
        filters need samples in order) but are no longer lost. One further
        behind is a restarted sensor, whose count starts afresh.
        """
        last = self._last_counter.get(sensor)
        st = self.stats
        if last is not None:
            ahead = (counter - last) & 0xFFFF
            missing, span = self._missing[sensor]
            if ahead == 0:
                st.duplicates += 1
                return False
            if ahead >= 0x8000 and 0x10000 - ahead < self.REORDER_WINDOW:
                back = 0x10000 - ahead
                if missing >> back & 1:  # a skipped one, arriving late
                    self._missing[sensor] = (missing & ~(1 << back), span)
                    st.late += 1
                    st.lost -= 1
                    st.lost_by_sensor[sensor] -= 1
                elif back > span:  # from before this sensor's first sample here
                    st.late += 1
                else:
                    st.duplicates += 1
                return False
            if ahead < 0x8000:
                if ahead > self.LEAP:
                    # A leap ahead is taken once a second sample confirms it (it continues from it): one sample
                    # numbered 250 ahead made every true one after it "late" for 2.45 s, the sensor stale.
                    cand = self._leap.get(sensor)
                    if cand is None or not 0 < (counter - cand) & 0xFFFF <= self.LEAP:
                        self._leap[sensor] = counter
                        st.leaps += 1
                        return False
                self._leap.pop(sensor, None)
                gap = ahead - 1
                if gap:
                    st.lost += gap
                    st.lost_by_sensor[sensor] = st.lost_by_sensor.get(sensor, 0) + gap
                skipped = ((1 << gap) - 1) << 1
                self._missing[sensor] = ((missing << ahead | skipped) & self._WINDOW_MASK,
                                         min(span + ahead, self.REORDER_WINDOW))
                self._last_counter[sensor] = counter
                return True
        self._missing[sensor] = (0, 0)  # first sample, or a restart
        self._last_counter[sensor] = counter
        return True

    def _whole_samples(self, data: bytes) -> list[Sample] | None:
        """Fast path: a datagram of whole valid samples (one, or the adapter's two), nothing buffered; None
        when any is not, for the general path to take it byte by byte."""
        crc = binascii.crc_hqx
        for at in range(0, len(data), SAMPLE_SIZE):
            if data[at] != 0xAA or data[at + 1] != 0x55 or crc(data[at + 2:at + SAMPLE_SIZE - 2], 0xFFFF) != (
                    data[at + SAMPLE_SIZE - 2] | data[at + SAMPLE_SIZE - 1] << 8):
                return None
        st = self.stats
        st.bytes_in += len(data)
        out = []
        for at in range(0, len(data), SAMPLE_SIZE):
            sensor = data[at + 2]
            counter = data[at + 3] | data[at + 4] << 8
            if self._accept(sensor, counter):
                st.samples += 1
                out.append(Sample(sensor, counter, *unpack_counts(data[at + 5:at + 5 + PAYLOAD_SIZE])))
        return out

    def _feed_compact(self, data: bytes) -> list[Sample]:
        buf = self._buf
        buf += data
        st = self.stats
        st.bytes_in += len(data)
        out: list[Sample] = []
        sensor = self.compact_sensor
        pos, n = 0, len(buf)
        while True:
            i = buf.find(SYNC_COMPACT, pos)
            if i < 0:
                st.bytes_skipped += n - pos
                pos = n
                break
            st.bytes_skipped += i - pos
            pos = i
            if n - pos < COMPACT_SIZE:
                break
            body = bytes(buf[pos + 1:pos + 15])
            if crc8(body) != buf[pos + 15]:
                st.crc_errors += 1
                st.bytes_skipped += 1
                pos += 1
                continue
            v = int.from_bytes(body, "little")
            counts = tuple(v >> (4 + 12 * k) & 0xFFF for k in range(CHANNELS))
            last = self._last_counter.get(sensor)
            low = v & 0xF
            counter = self.clock.nearest(low) if last is None else (last + ((low - last) & 0xF)) & 0xFFFF
            if self._accept(sensor, counter):
                self.clock.latest = counter
                saturated = 1 if any(c == 0 or c == 0xFFF for c in counts) else 0
                out.append(Sample(sensor, counter, counts, saturated))
                st.samples += 1
            pos += COMPACT_SIZE
        del buf[:pos]
        if len(buf) > COMPACT_SIZE:  # a sync byte with too few bytes after it cannot be longer than this
            st.bytes_skipped += len(buf) - COMPACT_SIZE
            del buf[:len(buf) - COMPACT_SIZE]
        return out

    def feed(self, data: bytes) -> list[Sample]:
        if self.compact_sensor is not None:
            return self._feed_compact(data)
        if not self._buf and data and len(data) % SAMPLE_SIZE == 0:
            fast = self._whole_samples(data)
            if fast is not None:
                return fast
        buf = self._buf
        buf += data
        self.stats.bytes_in += len(data)
        out: list[Sample] = []
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(b"\xaa", pos)
            if i < 0:
                self.stats.bytes_skipped += n - pos
                pos = n
                break
            self.stats.bytes_skipped += i - pos
            pos = i
            if n - pos < 2:
                break
            kind = buf[pos + 1]
            if kind == 0x55:
                if n - pos < SAMPLE_SIZE:
                    break
                body = bytes(buf[pos + 2:pos + SAMPLE_SIZE - 2])
                (crc,) = struct.unpack_from("<H", buf, pos + SAMPLE_SIZE - 2)
                if crc16(body) != crc:
                    self.stats.crc_errors += 1
                    self.stats.bytes_skipped += 1
                    pos += 1
                    continue
                sensor = body[0]
                (counter,) = struct.unpack_from("<H", body, 1)
                if self._accept(sensor, counter):
                    out.append(Sample(sensor, counter, *unpack_counts(body[3:])))
                    self.stats.samples += 1
                pos += SAMPLE_SIZE
            elif kind == 0x66:
                if n - pos < FRAME_HEADER:
                    break
                counter, mask = struct.unpack_from("<HH", buf, pos + 2)
                sensors = [s for s in range(MAX_SENSORS) if mask >> s & 1]
                size = frame_size(len(sensors))
                if n - pos < size:
                    break
                body = bytes(buf[pos + 2:pos + size - 2])
                (crc,) = struct.unpack_from("<H", buf, pos + size - 2)
                if not sensors or crc16(body) != crc:
                    self.stats.crc_errors += 1
                    self.stats.bytes_skipped += 1
                    pos += 1
                    continue
                for k, sensor in enumerate(sensors):
                    if self._accept(sensor, counter):
                        off = 4 + k * PAYLOAD_SIZE
                        out.append(Sample(sensor, counter, *unpack_counts(body[off:off + PAYLOAD_SIZE])))
                        self.stats.samples += 1
                self.stats.frames += 1
                pos += size
            else:
                self.stats.bytes_skipped += 1
                pos += 1
        del buf[:pos]
        if len(buf) > self._MAX:  # cannot happen with the checks above; a guard all the same
            self.stats.bytes_skipped += len(buf) - self._MAX
            del buf[: len(buf) - self._MAX]
        return out
