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
from array import array

__all__ = ["Fanout", "FanoutThread", "Batch", "sockaddr", "kept", "behind"]

log = logging.getLogger(__name__)

_BATCH = 1024
BACKLOG = 8  # a performer's queued instants the data plane may be behind before its older ones are skipped


def kept(cache: dict, obj, limit: int, make):
    """What ``cache`` keeps for ``obj`` (by identity: the core hands over the same tuple of targets until a
    client comes or goes), made by ``make(obj)`` when new; at most ``limit`` kept, the oldest dropped."""
    got = cache.get(id(obj))
    if got is None or got[0] is not obj:
        if len(cache) >= limit:
            del cache[next(iter(cache))]
        got = cache[id(obj)] = (obj, make(obj))
    return got[1]


def behind(performers: list) -> set[int]:
    """Of queued items, in order, of these performers: the ones to skip, all but each performer's
    :data:`BACKLOG` newest. A client wants the newest pose; one queue for all made a server of twenty
    performers skip some of them on a busy turn, and one that only grows made frames seconds late."""
    kept: dict = {}
    skip = set()
    for i in range(len(performers) - 1, -1, -1):
        n = kept.get(performers[i], 0)
        if n >= BACKLOG:
            skip.add(i)
        else:
            kept[performers[i]] = n + 1
    return skip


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
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


# The message headers of a batch are written as one array of machine words, not built field by field as
# ctypes objects (10,000 of those took the data plane ~50 ms a rebuild): where the headers are not laid out
# as 64-bit words (msg_name, msg_namelen, msg_iov, msg_iovlen, ... at 0, 8, 16, 24), sendto is used.
_WORDS = ctypes.sizeof(_MMsgHdr) // 8
_LAID_OUT = (sys.byteorder == "little" and ctypes.sizeof(ctypes.c_void_p) == 8 and ctypes.sizeof(_MMsgHdr) % 8 == 0
             and [getattr(_MsgHdr, f).offset for f in ("msg_name", "msg_namelen", "msg_iov", "msg_iovlen")]
             == [0, 8, 16, 24])
_SENDMMSG = _load_sendmmsg() if _LAID_OUT else None


def sockaddr(family: int, addr: tuple) -> bytes:
    """The C ``sockaddr_in``/``sockaddr_in6`` of an address tuple, as sendmmsg takes it."""
    if family == socket.AF_INET:
        return struct.pack("<H", socket.AF_INET) + struct.pack(">H", addr[1]) + socket.inet_aton(addr[0]) + b"\0" * 8
    flowinfo = addr[2] if len(addr) > 2 else 0
    scope = addr[3] if len(addr) > 3 else 0
    return (struct.pack("<H", socket.AF_INET6) + struct.pack(">H", addr[1]) + struct.pack(">I", flowinfo)
            + socket.inet_pton(socket.AF_INET6, addr[0]) + struct.pack("<I", scope))


def name_size(family: int) -> int:
    return 16 if family == socket.AF_INET else 28


class Batch:
    """A list of destinations made ready for ``sendmmsg``: their sockaddrs (``names``, each
    ``namelen`` bytes, side by side) and one message header each, every header pointing at the
    sender's one frame buffer (``iov``)."""

    __slots__ = ("count", "_names", "headers", "address")

    def __init__(self, names: bytes, namelen: int, iov: int) -> None:
        self.count = len(names) // namelen
        self._names = ctypes.create_string_buffer(names, max(1, len(names)))
        n = max(1, self.count)
        headers = array("Q", bytes(8 * _WORDS * n))
        base = ctypes.addressof(self._names)
        headers[0::_WORDS] = array("Q", range(base, base + namelen * n, namelen))
        headers[1::_WORDS] = array("Q", [namelen]) * n
        headers[2::_WORDS] = array("Q", [iov]) * n
        headers[3::_WORDS] = array("Q", [1]) * n
        self.headers = headers
        self.address = headers.buffer_info()[0]


class Fanout:
    """Sends a datagram to a list of addresses from one (non-blocking) socket.

    The lists are made ready once each (:class:`Batch`) and kept while they are in use: the core
    hands over the same tuple of addresses for a performer until a client comes or goes, and with
    several performers each has its own (the last :data:`KEPT` lists are kept)."""

    KEPT = 64

    def __init__(self, sock: socket.socket, max_size: int = 2048) -> None:
        self.sock = sock
        self.family = sock.family
        self.namelen = name_size(self.family)
        self._buf = ctypes.create_string_buffer(max_size)
        self._iov = _IoVec(ctypes.cast(self._buf, ctypes.c_void_p), 0)
        self._batches: dict[int, tuple] = {}  # id(addrs) -> (addrs, Batch)
        self._names: dict[tuple, bytes] = {}  # address -> its sockaddr
        self.enabled = _SENDMMSG is not None and self.family in (socket.AF_INET, socket.AF_INET6)

    def batch(self, names: bytes) -> Batch:
        """A :class:`Batch` of sockaddrs laid side by side (as :meth:`names` gives them)."""
        return Batch(names, self.namelen, ctypes.addressof(self._iov))

    def names(self, addrs) -> bytes:
        """The sockaddrs of ``addrs``, side by side (each made once)."""
        cache = self._names
        if len(cache) > 4 * len(addrs) + 4096:
            cache.clear()
        out = []
        for a in addrs:
            name = cache.get(a)
            if name is None:
                name = cache[a] = sockaddr(self.family, a)
            out.append(name)
        return b"".join(out)

    def send(self, data: bytes, addrs) -> tuple[int, int]:
        """Send ``data`` to every address; returns (sent, dropped)."""
        if not addrs:
            return 0, 0
        if self.enabled:
            try:
                batch = kept(self._batches, addrs, self.KEPT, lambda a: self.batch(self.names(a)))
                return self.send_batch(data, batch)
            except (OSError, ValueError, TypeError, struct.error) as exc:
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

    def send_batch(self, data: bytes, batch: Batch) -> tuple[int, int]:
        """Send ``data`` to every destination of ``batch``: (sent, dropped)."""
        if len(data) > len(self._buf):  # a larger frame (a skeleton of many joints): a larger buffer
            self._buf = ctypes.create_string_buffer(len(data))
            self._iov.iov_base = ctypes.addressof(self._buf)
        ctypes.memmove(self._buf, data, len(data))
        self._iov.iov_len = len(data)
        fd = self.sock.fileno()
        n = batch.count
        done = dropped = 0
        size = 8 * _WORDS
        base = batch.address
        while done < n:
            count = min(_BATCH, n - done)
            r = _SENDMMSG(fd, base + done * size, count, 0)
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

    def submit(self, frames: tuple, targets, performer: int = 0) -> None:
        self._queue.put((frames, targets, performer))

    def counts(self) -> tuple[int, int]:
        with self._lock:
            out = (self._sent, self._dropped)
            self._sent = self._dropped = 0
        return out

    def finish(self) -> None:
        """Send what is queued and end, without waiting for it (:meth:`close` waits)."""
        self._queue.put(None)

    def close(self, timeout: float = 2.0) -> None:
        if self._thread.is_alive():
            self.finish()
            self._thread.join(timeout)

    def _take(self) -> list | None:
        """What is queued, at least one item (None: closed); behind by more than :data:`BACKLOG` of a
        performer's items (the thread cannot keep up with this many clients), its older ones are skipped
        and counted as dropped (:func:`behind`)."""
        first = self._queue.get()
        items = [first]
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                break
        if None in items:
            return None
        skip = behind([performer for _, _, performer in items])
        if skip:
            lost = sum(len(items[i][0]) * len(items[i][1]) for i in skip)
            items = [item for i, item in enumerate(items) if i not in skip]
            with self._lock:
                self._dropped += lost
                self.skipped += len(skip)
        return items

    def _run(self) -> None:
        while True:
            items = self._take()
            if items is None:
                return
            for frames, targets, _ in items:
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
