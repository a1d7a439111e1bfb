"""Send one datagram to many addresses with as few system calls as possible.

On Linux, ``sendmmsg(2)`` (through ctypes) sends the frame to every client
in one call per batch of up to 1024 messages; elsewhere, or if anything about
it fails, a plain ``sendto`` loop does the same work. At 1000 clients and
100 frames a second the per-call cost of Python's ``sendto`` is what keeps
the latency tail long, so this is on the server's hot path.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import logging
import queue
import socket
import struct
import sys
import threading
import time

__all__ = ["Fanout", "FanoutThread"]

log = logging.getLogger(__name__)

_BATCH = 1024
BACKLOG = 8  # queued items the data plane's thread may be behind before the older ones are skipped


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [
        ("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
        ("msg_iov", ctypes.POINTER(_IoVec)), ("msg_iovlen", ctypes.c_size_t),
        ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t), ("msg_flags", ctypes.c_int),
    ]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


def _load_sendmmsg():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.sendmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_MMsgHdr), ctypes.c_uint, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_SENDMMSG = _load_sendmmsg()


def _sockaddr(family: int, addr: tuple) -> bytes:
    if family == socket.AF_INET:
        return struct.pack("<H", socket.AF_INET) + struct.pack(">H", addr[1]) + socket.inet_aton(addr[0]) + b"\0" * 8
    flowinfo = addr[2] if len(addr) > 2 else 0
    scope = addr[3] if len(addr) > 3 else 0
    return (struct.pack("<H", socket.AF_INET6) + struct.pack(">H", addr[1]) + struct.pack(">I", flowinfo)
            + socket.inet_pton(socket.AF_INET6, addr[0]) + struct.pack("<I", scope))


class Fanout:
    """Sends a datagram to a list of addresses from one (non-blocking) socket."""

    def __init__(self, sock: socket.socket, max_size: int = 2048) -> None:
        self.sock = sock
        self.family = sock.family
        self._buf = ctypes.create_string_buffer(max_size)
        self._iov = _IoVec(ctypes.cast(self._buf, ctypes.c_void_p), 0)
        self._addrs: list | None = None
        self._names: list = []
        self._msgs = None
        self.enabled = _SENDMMSG is not None and self.family in (socket.AF_INET, socket.AF_INET6)

    def _prepare(self, addrs: list) -> None:
        self._addrs = addrs
        self._names = [ctypes.create_string_buffer(_sockaddr(self.family, a)) for a in addrs]
        msgs = (_MMsgHdr * max(1, len(addrs)))()
        for m, name in zip(msgs, self._names):
            m.msg_hdr.msg_name = ctypes.cast(name, ctypes.c_void_p)
            m.msg_hdr.msg_namelen = len(name.raw) - 1  # create_string_buffer adds a NUL
            m.msg_hdr.msg_iov = ctypes.pointer(self._iov)
            m.msg_hdr.msg_iovlen = 1
        self._msgs = msgs

    def send(self, data: bytes, addrs: list) -> tuple[int, int]:
        """Send ``data`` to every address; returns (sent, dropped)."""
        if not addrs:
            return 0, 0
        if self.enabled and len(data) <= len(self._buf):
            try:
                return self._sendmmsg(data, addrs)
            except (OSError, ValueError, TypeError) as exc:
                log.warning("sendmmsg failed (%s); falling back to sendto", exc)
                self.enabled = False
        sent = dropped = 0
        send = self.sock.sendto
        for a in addrs:
            try:
                send(data, a)
                sent += 1
            except OSError:
                dropped += 1
        return sent, dropped

    def _sendmmsg(self, data: bytes, addrs: list) -> tuple[int, int]:
        if addrs is not self._addrs:
            self._prepare(addrs)
        ctypes.memmove(self._buf, data, len(data))
        self._iov.iov_len = len(data)
        fd = self.sock.fileno()
        n = len(addrs)
        done = dropped = 0
        msgs = self._msgs
        size = ctypes.sizeof(_MMsgHdr)
        base = ctypes.addressof(msgs)
        while done < n:
            count = min(_BATCH, n - done)
            ptr = ctypes.cast(base + done * size, ctypes.POINTER(_MMsgHdr))
            r = _SENDMMSG(fd, ptr, count, 0)
            if r < 0:
                err = ctypes.get_errno()
                if err == errno.EINTR:
                    continue
                # The message at `done` could not go (full buffer, unreachable): skip it.
                dropped += 1
                done += 1
                continue
            done += r
        return n - dropped, dropped


class FanoutThread:
    """The data plane: frames handed over by the event loop and sent from a thread of its own, so what
    the loop does between frames (logins, pings, panels, status) cannot hold them back. The thread's
    ``sendmmsg`` runs without the GIL; the loop only queues ``(frames, targets)``.

    ``counts()`` gives (sent, dropped) since the last call, for the core's status; ``on_sent(frames, ns)``,
    if set, is called from the thread with each item's frames and the wall-clock time (ns) its last
    frame was handed to the kernel for the last address (the benchmark's clock). ``close()`` sends what is queued and ends the thread."""

    def __init__(self, sock: socket.socket, multicast: tuple | None = None) -> None:
        self._fanout = Fanout(sock)
        self._sock = sock
        self._multicast = multicast
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._sent = self._dropped = 0
        self.skipped = 0  # items (a performer's frames of one instant) skipped as the thread fell behind
        self.on_sent = None
        self._thread = threading.Thread(target=self._run, name="hanim-fanout", daemon=True)
        self._thread.start()

    def submit(self, frames: tuple, targets) -> None:
        self._queue.put((frames, targets))

    def counts(self) -> tuple[int, int]:
        with self._lock:
            out = (self._sent, self._dropped)
            self._sent = self._dropped = 0
        return out

    def close(self, timeout: float = 2.0) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)

    def _take(self) -> list | None:
        """What is queued, at least one item (None: closed). Behind by more than :data:`BACKLOG` items
        (the thread cannot keep up with this many clients), the older ones are skipped and counted as
        dropped: a client wants the newest pose, and a queue that only grows made it seconds late."""
        first = self._queue.get()
        items = [first]
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                break
        if None in items:
            return None
        if len(items) > BACKLOG:
            skipped, items = items[:-BACKLOG], items[-BACKLOG:]
            lost = sum(len(frames) * len(targets) for frames, targets in skipped)
            with self._lock:
                self._dropped += lost
                self.skipped += len(skipped)
        return items

    def _run(self) -> None:
        while True:
            items = self._take()
            if items is None:
                return
            for frames, targets in items:
                self._send(frames, targets)

    def _send(self, frames: tuple, targets) -> None:
        sent = dropped = 0
        for frame in frames:
            try:
                s, d = self._fanout.send(frame, targets)
            except Exception as exc:  # noqa: BLE001 - the data plane must outlive any one frame
                log.warning("fan-out: %s", exc)
                s, d = 0, len(targets)
            sent, dropped = sent + s, dropped + d
            if self._multicast is not None:
                try:
                    self._sock.sendto(frame, self._multicast)
                    sent += 1
                except OSError:
                    dropped += 1
        if self.on_sent is not None:
            self.on_sent(frames, time.time_ns())
        with self._lock:
            self._sent += sent
            self._dropped += dropped
