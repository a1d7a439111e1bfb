"""MCAP records read with limits: a recording is a file people exchange, so nothing in it may make the
reader use unbounded memory or time, and nothing in it ends in a traceback.

Each record's length is capped (:data:`MAX_RECORD`), a chunk may decompress to at most
:data:`MAX_CHUNK` bytes (zstd and lz4 are decompressed by this module, a bounded amount at a time, and
the result must be the size the chunk claims, its CRC right), and a message may hold at most
:data:`MAX_MESSAGE` bytes. A file that breaks any of these, or ends early, is read up to the damage:
:func:`messages` then yields a :class:`Damage` saying where and why, and stops.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from io import BytesIO
from struct import error as struct_error
from typing import BinaryIO, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader

__all__ = ["messages", "Damage", "Entry", "MAX_CHUNK", "MAX_RECORD", "MAX_MESSAGE"]

MAX_RECORD = 64 << 20  # bytes of one record as stored (a chunk compressed)
MAX_CHUNK = 16 << 20  # bytes a chunk may decompress to (hanim-record writes 32 KiB chunks)
MAX_MESSAGE = 1 << 20  # bytes of one message (a frame is under 600, a layout a few KB)
MAX_CHANNELS = 1024
_CHANNEL_OPCODE, _MESSAGE_OPCODE = 0x04, 0x05


@dataclass(frozen=True)
class Entry:
    """One message: its channel's topic, log time (ns), publish time and bytes."""

    topic: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class Damage:
    """Where the file stops being readable, and why."""

    reason: str


class _Bad(Exception):
    pass


def _decompress(chunk: Chunk) -> bytes:
    claimed = chunk.uncompressed_size
    if claimed > MAX_CHUNK:
        raise _Bad(f"a chunk claims {claimed} bytes decompressed, more than the {MAX_CHUNK >> 20} MiB limit")
    if chunk.compression == "zstd":
        import zstandard

        try:
            with zstandard.ZstdDecompressor().stream_reader(BytesIO(chunk.data)) as r:
                data = r.read(claimed + 1)
        except zstandard.ZstdError as exc:
            raise _Bad(f"a zstd chunk does not decompress ({exc})") from None
    elif chunk.compression == "lz4":
        import lz4.frame

        try:
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=claimed + 1)
        except RuntimeError as exc:
            raise _Bad(f"an lz4 chunk does not decompress ({exc})") from None
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Bad(f"a chunk compressed with {chunk.compression[:32]!r}, which this reader does not know")
    if len(data) != claimed:
        raise _Bad(f"a chunk decompresses to {'more' if len(data) > claimed else 'fewer'} bytes than the "
                   f"{claimed} it claims")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Bad("a chunk's CRC does not match its data")
    return data


def _inner(data: bytes, channels: dict) -> Iterator[Entry]:
    """The channel and message records of a decompressed chunk (others skipped)."""
    stream = ReadDataStream(BytesIO(data))
    end = len(data)
    while stream.count < end:
        opcode = stream.read1()
        length = stream.read8()
        if length > end - stream.count:
            raise _Bad("a record in a chunk runs past the chunk's end")
        if opcode == _CHANNEL_OPCODE:
            _channel(Channel.read(stream), channels)
        elif opcode == _MESSAGE_OPCODE:
            if length > MAX_MESSAGE + 22:
                raise _Bad(f"a message of {length} bytes, more than the {MAX_MESSAGE >> 10} KiB limit")
            yield _entry(Message.read(stream, length), channels)
        else:
            stream.read(length)


def _channel(ch: Channel, channels: dict) -> None:
    if len(channels) >= MAX_CHANNELS and ch.id not in channels:
        raise _Bad(f"more than {MAX_CHANNELS} channels")
    channels[ch.id] = ch.topic[:256]


def _entry(m: Message, channels: dict) -> Entry:
    if len(m.data) > MAX_MESSAGE:
        raise _Bad(f"a message of {len(m.data)} bytes, more than the {MAX_MESSAGE >> 10} KiB limit")
    return Entry(channels.get(m.channel_id, ""), int(m.log_time), int(m.publish_time), bytes(m.data))


BYTES_PER_MESSAGE = 8  # a recording's messages take at least this many bytes of its file each, compressed


def _message_budget(f: BinaryIO) -> int:
    """The most messages the whole file may hold: 10,000 and one per BYTES_PER_MESSAGE bytes of it (a raw
    sensor datagram of 21 bytes compresses to no less; 14.8 million tiny messages in 185 KB took hanim-export
    178 s). A stream of unknown size is not capped."""
    try:
        size = os.fstat(f.fileno()).st_size
    except (OSError, AttributeError, ValueError):
        return 1 << 62
    return 10_000 + size // BYTES_PER_MESSAGE


def messages(f: BinaryIO) -> Iterator[Entry | Damage]:
    """Every message of an MCAP stream in file order (not sorted by time: sorting would read the whole
    file first, and a killed recording has no end to read); a :class:`Damage` last if it is damaged."""
    channels: dict[int, str] = {}
    budget = _message_budget(f)
    count = 0
    try:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=MAX_RECORD).records:
            if isinstance(record, Chunk):
                for entry in _inner(_decompress(record), channels):
                    count += 1
                    if count > budget:
                        raise _Bad(f"more than {budget} messages, more than a file of its size holds (a file of "
                                   "tiny messages: each chunk under its cap, the whole past any recording's)")
                    yield entry
            elif isinstance(record, Channel):
                _channel(record, channels)
            elif isinstance(record, Message):
                yield _entry(record, channels)
    except _Bad as exc:
        yield Damage(str(exc))
    except EndOfFile:
        yield Damage("the file ends in the middle of a record")
    except (McapError, EOFError, ValueError, OSError, struct_error, UnicodeDecodeError, MemoryError,
            OverflowError) as exc:
        yield Damage(f"{type(exc).__name__}: {str(exc)[:120]}")
