"""Recordings from strangers: a generated corpus of hostile MCAP files (compression bombs, chunks that
lie about their size, damaged chunks, messages that are not what their channel says, numbers beyond any
clock) and random damage to a real one. Each is read in bounded memory and time and ends in one line
(exit 2) or a warning and what came before it, in hanim-export, hanim-replay and hanim-view; nothing
ends in a traceback."""

from __future__ import annotations

import json
import resource
import subprocess
import zlib

import numpy as np
import pytest
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message

from hanim_tools.errors import HanimError
from hanim_tools.mutup import datagrams as D
from hanim_tools.recording import mcap_io as recording
from hanim_tools.recording.mcap_safe import MAX_CHUNK
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

from .helpers import BIN, free_ports

MAGIC = b"\x89MCAP0\r\n"
LAYOUT = json.dumps({"names": list(ANDY15_NAMES), "parents": list(ANDY15_PARENTS), "rate": 100.0}).encode()
TOPICS = {1: "/hanim/layout", 2: "/hanim/frames", 3: "/hanim/resets"}


def _frame(seq: int, ts: int = 1_000_000) -> bytes:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (15, 1))
    return D.encode_frame(seq, seq, ts, q, np.zeros(15, np.uint8), local=q, root=(0, 0.92, 0), calibrated=True)


def _records(messages) -> bytes:
    """Channel records and Message records (channel id, data[, log time]), uncompressed."""
    b = RecordBuilder()
    for cid, topic in TOPICS.items():
        Channel(id=cid, topic=topic, message_encoding="json", metadata={}, schema_id=0).write(b)
    for k, m in enumerate(messages):
        cid, data, t = (*m, 1000 + k) if len(m) == 2 else m
        Message(channel_id=cid, log_time=t, data=data, publish_time=t, sequence=k).write(b)
    return b.end()


def _chunk(payload: bytes, compression: str = "", data: bytes | None = None, size: int | None = None,
           crc: int | None = None) -> bytes:
    b = RecordBuilder()
    Chunk(compression=compression, data=payload if data is None else data, message_end_time=0, message_start_time=0,
          uncompressed_crc=zlib.crc32(payload) if crc is None else crc,
          uncompressed_size=len(payload) if size is None else size).write(b)
    return b.end()


def _file(*records: bytes) -> bytes:
    b = RecordBuilder()
    Header(profile="hanim", library="a stranger").write(b)
    return MAGIC + b.end() + b"".join(records)


def _zeros_zstd(n: int) -> bytes:
    import zstandard

    c = zstandard.ZstdCompressor(level=1).compressobj()
    block = bytes(1 << 20)
    out = [c.compress(block) for _ in range(n >> 20)]
    return b"".join(out) + c.flush()


def _zeros_lz4(n: int) -> bytes:
    import lz4.frame

    with lz4.frame.LZ4FrameCompressor() as c:
        out = [c.begin()] + [c.compress(bytes(1 << 20)) for _ in range(n >> 20)] + [c.flush()]
    return b"".join(out)


def _deep(n: int) -> bytes:
    return b"[" * n + b"]" * n


def hostile() -> dict[str, bytes]:
    good = _records([(1, LAYOUT)] + [(2, _frame(k)) for k in range(20)])
    layout_first = _records([(1, LAYOUT)])
    corpus = {
        "zstd bomb, small claim": _file(layout_first, _chunk(b"x" * 100, "zstd", _zeros_zstd(300 << 20))),
        "zstd bomb, claimed": _file(layout_first, _chunk(b"", "zstd", _zeros_zstd(300 << 20), size=300 << 20)),
        "lz4 bomb": _file(layout_first, _chunk(b"x" * 100, "lz4", _zeros_lz4(300 << 20))),
        "a chunk claiming 1 TiB": _file(layout_first, _chunk(b"", "zstd", b"\x28\xb5\x2f\xfd" + bytes(20), size=1 << 40)),
        "a corrupt zstd header": _file(_chunk(good, "zstd", b"\x28\xb5\x2f\xfd\xff\xff\xff" + bytes(40))),
        "200 MB of zeros, stored": _file(layout_first, _chunk(b"", "", bytes(1), size=200 << 20)),
        "an unknown compression": _file(_chunk(good, "brotli", good)),
        "a wrong chunk CRC": _file(_chunk(good, crc=12345)),
        "a record longer than the file": MAGIC + bytes([Opcode.CHUNK]) + (1 << 50).to_bytes(8, "little"),
        "a layout that is a list": _file(_records([(1, b"[1, 2, 3]")])),
        "a layout nested 100,000 deep": _file(_records([(1, _deep(100_000))])),
        "a layout rate of 1e-300": _file(_records([(1, LAYOUT.replace(b'"rate": 100.0', b'"rate": 1e-300'))])),
        "a layout of 3 joints, frames of 15": _file(_records(
            [(1, json.dumps({"names": ["a", "b", "c"], "parents": [-1, 0, 1]}).encode())]
            + [(2, _frame(k)) for k in range(5)])),
        "a reset nested 100,000 deep": _file(_records([(1, LAYOUT), (3, _deep(100_000))] + [(2, _frame(k)) for k in range(5)])),
        "a reset with seq Infinity": _file(_records([(1, LAYOUT), (3, b'{"seq": Infinity, "kind": "full"}')]
                                                    + [(2, _frame(k)) for k in range(5)])),
        "an unknown reset kind": _file(_records([(1, LAYOUT), (3, b'{"seq": 2, "kind": "sideways"}')]
                                                + [(2, _frame(k)) for k in range(5)])),
        "timestamps near 2^63": _file(_records([(1, LAYOUT)] + [(2, _frame(k, (1 << 63) - 10 + k), (1 << 63) + k)
                                                                 for k in range(5)])),
        "a message of 2 MB": _file(_records([(1, LAYOUT), (2, bytes(2 << 20))])),
        "a frame layout message of 2 MB": _file(_chunk(_records([(1, b" " * (2 << 20))]))),
        "no MCAP at all": b"\x89MCAP0\r\n" + bytes(64),
        "a truncated header": MAGIC + b"\x01\x10",
    }
    return corpus


def _limits():  # each command may use at most 1.5 GB (the bombs want 300 MB to 1 TiB) and 60 s of CPU
    resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, 1536 << 20))
    resource.setrlimit(resource.RLIMIT_CPU, (60, 60))


CORPUS = hostile()


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_a_hostile_recording_is_read_in_bounds_or_refused_in_one_line(name, tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(CORPUS[name])
    try:
        rec = recording.read(path)
    except HanimError as exc:
        assert "\n" not in str(exc)
        return
    # what it could read, it read with its limits: nothing bad in the frames it kept
    assert all(1 <= rec.layout.rate <= 10000 for _ in [0])
    times = recording.sample_times(rec) if rec.frames else np.zeros(1)
    assert np.isfinite(times).all()
    for r in rec.resets:
        assert r.kind in ("full", "yaw", "mounting") and 0 <= r.seq < 1 << 32


def _run(cmd: list[str], ready: str | None) -> tuple[int | None, str]:
    """Run a command within the limits: (exit status, stderr), or (None, stderr) once it prints ``ready``
    (a replay or a viewer of what could be read serves until stopped: it is then stopped)."""
    import selectors
    import time

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_limits)
    out, err = [], []
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ, out)
    sel.register(proc.stderr, selectors.EVENT_READ, err)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and sel.get_map():
            for key, _ in sel.select(timeout=0.5):
                line = key.fileobj.readline()
                if not line:
                    sel.unregister(key.fileobj)
                    continue
                key.data.append(line)
                if ready and ready in line:
                    return None, "".join(err)
        return proc.wait(timeout=max(1.0, deadline - time.monotonic())), "".join(err)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


# hanim-export's main() on each file in one process (the limits for them all): 33 processes' start-ups
# were most of the test's 12 s of CPU. Per file: its exit status and what it wrote to stderr, as the
# console script would give them; an exception out of main() is what would have been a traceback.
_EXPORT_EACH = """
import contextlib, io, json, logging, sys, traceback
from hanim_tools.cli.export import main
for path, out in zip(sys.argv[1::2], sys.argv[2::2]):
    err = io.StringIO()
    logging.root.handlers.clear()  # each run sets up its own handler, on this run's stderr
    with contextlib.redirect_stderr(err):
        try:
            code = main([path, "-o", out])
        except BaseException:
            code = None
            traceback.print_exc()
    print(json.dumps([code, err.getvalue()]), flush=True)
"""


def test_hanim_export_ends_every_hostile_recording_in_one_line(tmp_path):
    """Every file of the corpus to hanim-export: exit 0 (what could be read, with a warning) or 2 (one
    line); never a traceback, within 1.5 GB and 60 s of CPU for the corpus."""
    import sys

    names = sorted(CORPUS)
    args = []
    for k, name in enumerate(names):
        (tmp_path / f"{k}.mcap").write_bytes(CORPUS[name])
        args += [str(tmp_path / f"{k}.mcap"), str(tmp_path / f"{k}.bvh")]
    done = subprocess.run([sys.executable, "-c", _EXPORT_EACH, *args], capture_output=True, text=True,
                          preexec_fn=_limits, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    results = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(results) == len(names)
    for name, (code, err) in zip(names, results):
        assert "Traceback" not in err, (name, err[-2000:])
        assert code in (0, 2), (name, code, err[-500:])
        if code == 2:
            errors = [x for x in err.splitlines() if ": error: " in x]
            assert len(errors) == 1, (name, err)


@pytest.mark.parametrize("command", ["hanim-replay", "hanim-view"])
def test_the_commands_end_a_hostile_recording_in_one_line(command, tmp_path):
    """The files of the corpus that once ended in tracebacks there, given to each command: exit 0, 2 (one
    line), or serving what could be read; never a traceback, within 1.5 GB and 60 s of CPU each."""
    port = free_ports(1)
    # the replay and the viewer share hanim-export's reader (every file, above)
    names = ["zstd bomb, small claim", "lz4 bomb", "a corrupt zstd header", "a layout that is a list",
             "a layout nested 100,000 deep", "a reset with seq Infinity", "timestamps near 2^63",
             "an unknown reset kind", "a layout rate of 1e-300"]
    for name in names:
        data = CORPUS[name]
        path = tmp_path / "x.mcap"
        path.write_bytes(data)
        args, ready = {"hanim-replay": ([str(path), "--port", str(port), "-v"], "replaying"),
                       "hanim-view": ([str(path), "--http-port", str(port)], "viewer: ")}[command]
        code, err = _run([str(BIN / command), *args], ready)
        assert "Traceback" not in err, (name, err[-2000:])
        assert code in (None, 0, 2), (name, code, err[-500:])
        if code == 2:
            errors = [x for x in err.splitlines() if ": error: " in x]
            assert len(errors) == 1, (name, err)


def test_random_damage_to_a_real_recording_is_survived(tmp_path):
    """Flipped bytes and cut ends of a recording hanim-record's own writer made: every variant reads, up to
    the damage, or is refused in one line."""
    path = tmp_path / "good.mcap"
    with open(path, "wb") as f:
        w = recording.FrameRecorder(f, chunk_size=2048)
        from hanim_tools.mutup.events import Layout

        w.write_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS))
        for k in range(400):
            w.write_frame(_frame(k), 1_000_000 + k * 10_000)
        w.finish()
    good = path.read_bytes()
    assert len(recording.read(path).frames) == 400
    rng = np.random.default_rng(21)
    for trial in range(60):
        data = bytearray(good)
        if trial % 3 == 0:
            data = data[: rng.integers(10, len(data))]
        else:
            for _ in range(rng.integers(1, 8)):
                data[rng.integers(0, len(data))] ^= 1 << int(rng.integers(0, 8))
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(bytes(data))
        try:
            rec = recording.read(bad)
        except HanimError as exc:
            assert "\n" not in str(exc)
            continue
        assert len(rec.frames) <= 400


def test_the_chunk_limit_is_above_what_hanim_record_writes():
    assert MAX_CHUNK >= 64 * recording.CHUNK_BYTES


def test_raw_counters_that_leap_cost_instants_bounded_by_the_samples(tmp_path):
    """Issue 31, item 2: sample counters leaping 32,767 a sample made the reader fill an array for every
    instant between (1.3 KB asked for 3.27 GB, a MemoryError traceback). Leaps are taken as breaks once the
    instants outnumber the samples; a recording that only lost some samples keeps its timing."""
    from hanim_tools.marg.frames import encode_sample
    from hanim_tools.recording.raw import raw_samples

    still = [2048] * 9
    hostile = tmp_path / "leaps.raw"
    hostile.write_bytes(b"".join(encode_sample(s, (k * 32767) & 0xFFFF, still) for k in range(200) for s in (0, 1)))
    got = raw_samples(str(hostile))
    assert got.instants <= 200 * 101 and got.counts.nbytes < 30e6
    lossy = tmp_path / "lossy.raw"
    lossy.write_bytes(b"".join(encode_sample(0, k, still) for k in range(300) if k % 7))
    got = raw_samples(str(lossy))
    assert got.instants == 299 and got.present[:, 0].sum() == len([k for k in range(300) if k % 7])
    r = subprocess.run([str(BIN / "hanim-export"), str(hostile), "-o", str(tmp_path / "x.bvh")], capture_output=True,
                       text=True, timeout=120)
    assert "Traceback" not in r.stderr and r.returncode in (0, 2), r.stderr


def test_a_file_of_tiny_messages_is_capped_as_a_whole(tmp_path):
    """Issue 31, item 3: 30 chunks of 1.4 KB in a 185 KB MCAP held 14.8 million messages, each chunk under its
    cap: hanim-export took 178 s, --repair 277 s and wrote 256 MB. The whole file's messages are capped by its
    size (10,000 and one per 8 bytes), a damage read up to there."""
    import time

    from mcap.writer import CompressionType, IndexType, Writer

    from hanim_tools.recording.mcap_safe import Damage, messages

    path = tmp_path / "tiny.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=16 << 20, compression=CompressionType.ZSTD, index_types=IndexType.NONE)
        w.start()
        schema = w.register_schema("x", "none", b"")
        ch = w.register_channel("hanim/frames", "none", schema)
        for k in range(150_000):
            w.add_message(ch, log_time=0, publish_time=0, data=b"")  # identical: they compress to nothing
        w.finish()
    size = path.stat().st_size
    t0 = time.monotonic()
    with open(path, "rb") as f:
        got = list(messages(f))
    assert isinstance(got[-1], Damage) and "more than a file of its size holds" in got[-1].reason
    assert len(got) - 1 == 10_000 + size // 8 < 150_000
    assert time.monotonic() - t0 < 30
    r = subprocess.run([str(BIN / "hanim-export"), str(path), "-o", str(tmp_path / "x.bvh")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "more than a file of its size holds" in r.stderr
