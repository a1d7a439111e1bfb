"""The data plane: who hands the frames to the kernel for every client.

A small server sends from a thread of its own (:class:`~.fanout.FanoutThread`): cheap, and nothing on
the event loop holds a frame back, but the thread and the loop share one interpreter lock, so what the
loop's Python does while a frame is being sent (thousands of clients' pings, the intake) makes the
sender wait for the lock between its system calls: at 5,000 and 10,000 clients the thread handed the
kernel 0.54-0.57 times the datagrams a second that a process did. From ``ServerConfig.data_plane_process_at``
clients of a performer (``"auto"``, the default), or always (``"process"``), the frames go from a process
of its own instead (:class:`FanoutProcess`): it holds the same UDP socket (passed to it when it starts), so
clients see the frames come from the server's data port as before; the loop writes each performer's
frames once into a pipe, and the list of its followers only when it changes. The process sends with
``sendmmsg`` and its own interpreter; nothing the server does can delay it but the machine.

The pipe carries records of a 9-byte head (kind, key, length) and a body:

* ``T`` key: the destinations of one list of targets, their sockaddrs side by side;
* ``F`` key: a tag (8 bytes, 0: not timed), the frame count, the performer (4) and the frames (each a 2-byte length and its bytes), for
  the destinations of ``T`` key;
* ``Q``: send what came before, then end.

The process answers on a second pipe with 25-byte records: ``C`` and its totals so far (sent, dropped,
skipped: a lost record loses no count) after each batch, and ``S`` tag and the wall-clock time (ns) an
item's last frame was handed to the kernel, for items with a tag (the benchmark's clock). Behind by more
than :data:`~.fanout.BACKLOG` of a performer's items it skips the older ones, as the thread does. If the process cannot be
started or ends, the frames go from a thread again, with a warning: nothing is lost but that process.
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

from hanim_tools.mutup.fanout import Fanout, FanoutThread, behind, kept

__all__ = ["DataPlane", "FanoutProcess", "MODES"]

log = logging.getLogger(__name__)

MODES = ("auto", "thread", "process")
_HEAD = struct.Struct("<BII")  # kind, key, body length
_TAG = struct.Struct("<QHI")  # an F record's tag, frame count and performer
_LEN = struct.Struct("<H")
_BACK = struct.Struct("<BQQQ")  # C: sent, dropped, skipped; S: tag, ns, 0
_PIPE_SIZE = 1 << 20  # F_SETPIPE_SZ: room for 10,000 clients' addresses in one T record
_PENDING_LIMIT = 8 << 20  # bytes the loop holds for a process that does not read: past it, frames are dropped
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_KEYS = 64  # target lists the process keeps (one or two per performer)


class FanoutProcess:
    """The data plane in a process of its own, with :class:`~.fanout.FanoutThread`'s interface:
    ``submit(frames, targets)``, ``counts()``, ``skipped``, ``on_sent``, ``close()``. Called from one
    thread (the event loop's); ``submit`` never blocks."""

    def __init__(self, sock: socket.socket, multicast: tuple | None = None) -> None:
        self._sock = sock
        self._multicast = multicast
        self._names = Fanout(sock)  # only to make sockaddrs
        self.on_sent = None
        self.skipped = 0
        self._keys: dict[int, tuple] = {}  # id(targets) -> (targets, key): fanout.kept
        self._next_key = 1
        self._tags: dict[int, tuple] = {}  # tag -> frames, while on_sent is set
        self._next_tag = 1
        self._pending = bytearray()
        self._writer_loop = None
        self._back = bytearray()
        self._totals = (0, 0, 0)  # the process's, as last told
        self._told = (0, 0)  # what counts() has returned of them
        self._local_dropped = 0  # frames dropped here (the process did not read)
        self._fallback: FanoutThread | None = None
        in_r, self._in = os.pipe()
        self._out, out_w = os.pipe()
        try:
            fcntl.fcntl(self._in, _F_SETPIPE_SZ, _PIPE_SIZE)
        except OSError:
            pass  # the default 64 KiB: a large list of targets is written over several turns
        os.set_blocking(self._in, False)
        os.set_blocking(self._out, False)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        args = [sys.executable, "-m", "hanim_tools.mutup.dataplane", str(sock.fileno()), str(in_r), str(out_w)]
        if multicast is not None:
            args += [str(multicast[0]), str(multicast[1])]
        try:
            self.process = subprocess.Popen(args, pass_fds=(sock.fileno(), in_r, out_w), stdin=subprocess.DEVNULL,
                                            start_new_session=True, env=env)
        finally:
            os.close(in_r)
            os.close(out_w)

    # -- the loop's side ------------------------------------------------------------------------------
    def submit(self, frames: tuple, targets, performer: int = 0) -> None:
        if self._fallback is not None:
            self._fallback.submit(frames, targets, performer)
            return
        if len(self._pending) > _PENDING_LIMIT:
            self._local_dropped += len(frames) * len(targets)
            return
        key = kept(self._keys, targets, _KEYS, self._new_key)
        tag = 0
        if self.on_sent is not None:
            tag = self._next_tag
            self._next_tag += 1
            self._tags[tag] = frames
            if len(self._tags) > 10_000:
                del self._tags[next(iter(self._tags))]
        body = [_TAG.pack(tag, len(frames), performer)]
        for f in frames:
            body += (_LEN.pack(len(f)), f)
        data = b"".join(body)
        self._write(_HEAD.pack(ord("F"), key, len(data)) + data)
        if self._fallback is not None:  # the process ended on this item: the thread sends it
            self._tags.pop(tag, None)
            self._fallback.submit(frames, targets, performer)

    def _new_key(self, targets) -> int:
        """A key for a list of targets the process has not been given: its sockaddrs go to it (a T record)."""
        key = self._next_key
        self._next_key = key % 0xFFFFFFFF + 1
        names = self._names.names(targets)
        self._write(_HEAD.pack(ord("T"), key, len(names)) + names)
        return key

    def _write(self, record: bytes) -> None:
        if self._fallback is not None:
            return
        if self._pending:
            self._pending += record
            return
        try:
            n = os.write(self._in, record)
        except BlockingIOError:
            n = 0
        except OSError as exc:  # the process is gone (EPIPE)
            self._lost(exc)
            return
        if n < len(record):
            self._pending += record[n:]
            self._watch()

    def _watch(self) -> None:
        """Write the rest when the pipe has room (from the running loop; else at the next submit)."""
        if self._writer_loop is not None:
            return
        import asyncio

        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return
        loop.add_writer(self._in, self._flush)
        self._writer_loop = loop

    def _flush(self) -> None:
        try:
            n = os.write(self._in, self._pending) if self._pending else 0
        except BlockingIOError:
            return
        except OSError as exc:
            self._lost(exc)
            return
        del self._pending[:n]
        if not self._pending and self._writer_loop is not None:
            self._writer_loop.remove_writer(self._in)
            self._writer_loop = None

    def _lost(self, why) -> None:
        """The process ended: frames go from a thread of the server from now on."""
        if self._fallback is not None:
            return
        log.warning("the data plane's process ended (%s); frames go from a thread of the server now", why)
        self._stop_writer()
        self._pending.clear()
        self._fallback = FanoutThread(self._sock, self._multicast)
        self._fallback.on_sent = self.on_sent

    def _stop_writer(self) -> None:
        if self._writer_loop is not None:
            try:
                self._writer_loop.remove_writer(self._in)
            except (ValueError, OSError, RuntimeError):
                pass
            self._writer_loop = None

    def _read_back(self) -> None:
        while self._out >= 0:
            try:
                data = os.read(self._out, 1 << 16)
            except BlockingIOError:
                break
            except OSError:
                break
            if not data:
                break
            self._back += data
        size = _BACK.size
        whole = len(self._back) - len(self._back) % size
        for at in range(0, whole, size):
            kind, a, b, c = _BACK.unpack_from(self._back, at)
            if kind == ord("C"):
                self._totals = (a, b, c)
            elif kind == ord("S"):
                frames = self._tags.pop(a, None)
                if frames is not None and self.on_sent is not None:
                    self.on_sent(frames, b)
        del self._back[:whole]
        self.skipped = self._totals[2]

    def counts(self) -> tuple[int, int]:
        """(sent, dropped) since the last call."""
        self._read_back()
        sent, dropped, _ = self._totals
        out = (sent - self._told[0], dropped - self._told[1] + self._local_dropped)
        self._told = (sent, dropped)
        self._local_dropped = 0
        if self._fallback is not None:
            s, d = self._fallback.counts()
            out = (out[0] + s, out[1] + d)
        return out

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued, end the process (killed after ``timeout`` seconds) and read its last counts."""
        if self._in < 0:
            return
        if self._fallback is not None:
            self._fallback.close()
        self._stop_writer()
        end = time.monotonic() + timeout
        rest = bytes(self._pending) + _HEAD.pack(ord("Q"), 0, 0)
        self._pending.clear()
        while rest and time.monotonic() < end and self.process.poll() is None:
            try:
                n = os.write(self._in, rest)
                rest = rest[n:]
            except BlockingIOError:
                select.select([], [self._in], [], max(0.0, end - time.monotonic()))
            except OSError:
                break
        try:
            self.process.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("the data plane's process did not end; killed")
            self.process.kill()
            self.process.wait()
        os.set_blocking(self._out, True)
        self._read_back()
        os.close(self._in)
        os.close(self._out)
        self._in = self._out = -1


class DataPlane:
    """The server's data plane, by ``mode`` (:data:`MODES`): a thread, a process, or (``"auto"``) the
    thread until a performer has ``process_at`` clients (the server's ``data_plane_process_at``), then a
    process for good."""

    def __init__(self, sock: socket.socket, multicast: tuple | None, mode: str, process_at: int) -> None:
        if mode not in MODES:
            raise ValueError(f"the data plane is one of {', '.join(MODES)}, not {mode!r}")
        self._sock, self._multicast = sock, multicast
        self.mode = mode
        self.process_at = process_at
        self._plane: FanoutThread | FanoutProcess | None = None
        self._old: FanoutThread | None = None
        self._on_sent = None
        self._can_process = Fanout(sock).enabled  # sendmmsg, or there is nothing a process would do better
        if mode == "process" and self._can_process:
            self._start_process()
        else:
            self._plane = FanoutThread(sock, multicast)

    @property
    def in_process(self) -> bool:
        return isinstance(self._plane, FanoutProcess)

    @property
    def on_sent(self):
        return self._on_sent

    @on_sent.setter
    def on_sent(self, fn) -> None:
        self._on_sent = fn
        self._plane.on_sent = fn

    @property
    def skipped(self) -> int:
        return self._plane.skipped + (self._old.skipped if self._old is not None else 0)

    def _start_process(self) -> None:
        try:
            plane = FanoutProcess(self._sock, self._multicast)
        except OSError as exc:
            log.warning("the data plane's process did not start (%s); frames go from a thread", exc)
            if self._plane is None:
                self._plane = FanoutThread(self._sock, self._multicast)
            self.mode = "thread"
            return
        plane.on_sent = self._on_sent
        if self._plane is not None:  # the thread sends what it holds and ends; its counts are read below
            self._old = self._plane
            self._old.finish()
        self._plane = plane

    def submit(self, frames: tuple, targets, performer: int = 0) -> None:
        if self.mode == "auto" and self._can_process and not self.in_process and len(targets) >= self.process_at:
            log.info("%d clients of a performer: the frames go from a process of their own now", len(targets))
            self._start_process()
        self._plane.submit(frames, targets, performer)

    def counts(self) -> tuple[int, int]:
        sent, dropped = self._plane.counts()
        if self._old is not None:
            s, d = self._old.counts()
            sent, dropped = sent + s, dropped + d
        return sent, dropped

    def close(self) -> None:
        if self._old is not None:
            self._old.close()
        self._plane.close()


# -- the process ----------------------------------------------------------------------------------------
def _records(buf: bytearray) -> tuple[list, bool]:
    """The whole records at the front of ``buf`` (taken out of it) as (kind, key, body), and whether a
    ``Q`` came: what follows it is not read."""
    at, items = 0, []
    while len(buf) - at >= _HEAD.size:
        kind, key, size = _HEAD.unpack_from(buf, at)
        if len(buf) - at - _HEAD.size < size:
            break
        body = bytes(buf[at + _HEAD.size:at + _HEAD.size + size])
        at += _HEAD.size + size
        if kind == ord("Q"):
            del buf[:at]
            return items, True
        if kind in (ord("T"), ord("F")):
            items.append((chr(kind), key, body))
    del buf[:at]
    return items, False


class _Sender:
    """The process's state: the target lists by key, the totals, what is to be told."""

    def __init__(self, sock: socket.socket, multicast: tuple | None) -> None:
        self.sock, self.multicast = sock, multicast
        self.fan = Fanout(sock)
        if not self.fan.enabled:
            raise SystemExit("sendmmsg is not available here")
        self.batches: dict[int, object] = {}
        self.sent = self.dropped = self.skipped = 0
        self.told = bytearray()

    def take(self, items: list) -> None:
        """Records in order (a target list applies to the items after it); of a performer's frame items
        past :data:`~.fanout.BACKLOG`, the older ones are skipped."""
        frames_in = [k for k, item in enumerate(items) if item[0] == "F"]
        skip = {frames_in[i] for i in behind([_TAG.unpack_from(items[k][2], 0)[2] for k in frames_in])}
        for k, (kind, key, body) in enumerate(items):
            if kind == "T":
                if key not in self.batches and len(self.batches) >= _KEYS:
                    del self.batches[next(iter(self.batches))]
                self.batches[key] = self.fan.batch(body)
                continue
            batch = self.batches.get(key)
            tag, count, _ = _TAG.unpack_from(body, 0)
            if k in skip or batch is None:
                self.dropped += count * (batch.count if batch is not None else 0)
                self.skipped += 1
                continue
            self._send(body, count, batch)
            if tag:
                self.told += _BACK.pack(ord("S"), tag, time.time_ns(), 0)
        if items:
            self.told += _BACK.pack(ord("C"), self.sent, self.dropped, self.skipped)

    def _send(self, body: bytes, count: int, batch) -> None:
        pos = _TAG.size
        for _ in range(count):
            (size,) = _LEN.unpack_from(body, pos)
            frame = body[pos + _LEN.size:pos + _LEN.size + size]
            pos += _LEN.size + size
            if batch.count:
                s, d = self.fan.send_batch(frame, batch)
                self.sent, self.dropped = self.sent + s, self.dropped + d
            if self.multicast is not None:
                try:
                    self.sock.sendto(frame, self.multicast)
                    self.sent += 1
                except OSError:
                    self.dropped += 1

    def tell(self, back: int) -> None:
        try:
            n = os.write(back, self.told)
            del self.told[:n]
        except BlockingIOError:
            pass
        if len(self.told) > 1 << 16:  # the server does not read: only the newest totals matter
            self.told.clear()


def _serve(sock: socket.socket, src: int, back: int, multicast: tuple | None) -> None:
    """Until a ``Q`` or the pipe's end: read what the pipe holds, send it, tell the server."""
    sender = _Sender(sock, multicast)
    buf = bytearray()
    while True:
        select.select([src], [], [])
        ended = False
        while True:  # everything the pipe holds now
            try:
                data = os.read(src, 1 << 20)
            except BlockingIOError:
                break
            if not data:
                ended = True
                break
            buf += data
        items, quit_ = _records(buf)
        sender.take(items)
        if quit_ or ended:
            os.set_blocking(back, True)
            os.write(back, bytes(sender.told) + _BACK.pack(ord("C"), sender.sent, sender.dropped, sender.skipped))
            return
        if sender.told:
            sender.tell(back)


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server ends it (or its pipe does), not the terminal
    fd, src, back = (int(a) for a in argv[:3])
    multicast = (argv[3], int(argv[4])) if len(argv) >= 5 else None
    sock = socket.socket(fileno=fd)
    os.set_blocking(src, False)
    os.set_blocking(back, False)
    try:
        _serve(sock, src, back, multicast)
    except (BrokenPipeError, KeyboardInterrupt):
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
