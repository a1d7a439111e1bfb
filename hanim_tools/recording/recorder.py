"""Recording a live session: a client's frames into MCAP files split by size or time, or every raw
sensor datagram that reaches a set of ports.

:class:`PartedOutput` is the current file of a recording split into parts (each part starts with
the layout, so each exports on its own). :func:`record_frames` writes what a client receives;
:class:`SensorCapture` listens on sensor ports as a hanim-serve would (the allowed sources may be
networks) and writes each datagram with its arrival time.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from pathlib import Path
from typing import Callable

from hanim_tools import files
from hanim_tools.aio import cancel_and_wait
from hanim_tools.errors import HanimError
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.limits import SourceFilter
from hanim_tools.mutup.udp import drain, udp_socket
from hanim_tools.recording.mcap_io import FrameRecorder, SensorRecorder

__all__ = ["PartedOutput", "record_frames", "record_sensors", "SensorCapture", "part_path"]

log = logging.getLogger(__name__)


def part_path(path: Path, k: int, split: bool) -> Path:
    """The path of part ``k`` (from 1) of a recording split into parts."""
    return path if not split else path.with_name(f"{path.stem}-{k:03d}{path.suffix or '.mcap'}")


class PartedOutput:
    """The current MCAP file of a recording, split after ``max_bytes`` or ``max_seconds``; each part
    starts with the layout."""

    def __init__(self, path: str | Path, *, max_bytes: int | None = None, max_seconds: float | None = None) -> None:
        self.path = Path(path)
        self.split = bool(max_bytes or max_seconds)
        self.max_bytes = max_bytes
        self.max_s = max_seconds
        self.k = 0
        self.file = None
        self.rec: FrameRecorder | None = None
        self.opened = 0.0
        self.parts: list[Path] = []
        self.total_bytes = 0

    def open(self, layout) -> None:
        self.close()
        self.k += 1
        part = part_path(self.path, self.k, self.split)
        self.file = files.create_binary(part, "recording")
        self.rec = FrameRecorder(self.file)
        self.parts.append(part)
        self.opened = time.monotonic()
        if layout is not None:
            self.rec.write_layout(layout)

    def size(self) -> int:
        return self.file.tell() if self.file is not None else 0

    def due(self) -> bool:
        return self.split and ((self.max_bytes is not None and self.size() >= self.max_bytes)
                               or (self.max_s is not None and time.monotonic() - self.opened >= self.max_s))

    def flush(self) -> None:
        if self.file is not None:
            self.file.flush()

    def close(self) -> None:
        """Finish the part (its summary and footer) and close it; on a full disk the part is closed as it
        is, readable up to its last complete chunk."""
        if self.rec is None:
            return
        try:
            self.rec.finish()
            self.total_bytes += self.size()
        except OSError as exc:
            log.warning("%s: could not finish the recording (%s); it reads up to its last complete chunk",
                        self.parts[-1], exc.strerror or exc)
        finally:
            rec, f = self.rec, self.file
            self.rec = self.file = None
            try:
                f.close()
            except OSError:
                pass  # what the disk took is what the file holds
            del rec


FIRST_FRAME_WAIT = 10.0  # s a recorder with a duration waits for its first frame at least: a server busy with a
# crowd lets a client in after seconds (1,000 in after 5-11 s, docs/benchmarks.md); a loaded test machine took
# more than 2 s to give a "--duration 2" recorder its first frame, which then ended with nothing recorded


def _write_failed(path, exc: OSError) -> HanimError:
    return HanimError(f"{path}: cannot write the recording: {exc.strerror or exc} (it is closed, and reads up to "
                      "its last complete chunk)")


async def record_frames(client, out: PartedOutput, *, duration: float | None = None,
                        progress: Callable[[float, int, int, float], None] | None = None) -> int:
    """Write every frame ``client`` receives (the datagram as the server sent it), every layout and
    reset, into ``out`` until the client ends or ``duration`` seconds have been recorded (counted from the
    first frame; with none ``duration`` seconds after the start, or :data:`FIRST_FRAME_WAIT` if longer,
    the time is up all the same: no server holds a recorder for ever, and one that lets a crowd in late
    does not end a short recording before it has begun); returns the frames written. ``progress(seconds, frames, bytes, loss %)`` is called twice a second.

    A :class:`~hanim_tools.mutup.client.MutupClient` hands each datagram over as it arrives
    (``on_raw``), undecoded and unqueued; any other client (a NATS subscriber) goes through its frames."""
    state = {"start": None, "last": time.monotonic(), "layout": None, "frames": 0, "error": None}
    done = asyncio.Event()

    def take(raw: bytes, timestamp_us: int) -> None:
        if done.is_set():
            return
        now = time.monotonic()
        try:
            if client.layout is not None and client.layout != state["layout"]:
                state["layout"] = client.layout
                if out.rec is None:
                    out.open(client.layout)
                else:
                    out.rec.write_layout(client.layout)
            if state["start"] is None:
                state["start"] = now
                log.info("recording into %s", out.parts[-1])
            for r in client.take_resets():
                out.rec.write_reset(r)
            out.rec.write_frame(raw, timestamp_us)
            state["frames"] += 1
            if now - state["last"] >= 0.5:
                out.flush()  # what a SIGKILL may lose: the chunk being filled and half a second
                if progress is not None:
                    r = client.receiver
                    seen = r.received + r.gaps
                    progress(now - state["start"], out.rec.frames, out.total_bytes + out.size(),
                             100.0 * r.gaps / seen if seen else 0.0)
                state["last"] = now
            if out.due():
                out.open(state["layout"])
        except OSError as exc:  # a full disk: the part is closed as it is, and the command says so in one line
            state["error"] = (out.parts[-1] if out.parts else out.path, exc)
            out.close()
            done.set()
            return
        if duration and now - state["start"] >= duration:
            done.set()

    async def consume() -> None:
        async for f in client.frames():  # with on_raw, none: it runs the connection
            take(f.raw, f.timestamp_us)
            if done.is_set():
                break

    async def clock() -> None:
        began = time.monotonic()
        while True:
            await asyncio.sleep(0.1)
            first = state["start"]
            since = time.monotonic() - (began if first is None else first)
            if since >= (max(duration, FIRST_FRAME_WAIT) if first is None else duration):
                done.set()
                return

    if isinstance(client, MutupClient):  # its datagrams straight to the recording (a NATS subscriber decodes)
        client.on_raw = take
    task = asyncio.ensure_future(consume())
    stop = asyncio.ensure_future(done.wait())
    timer = asyncio.ensure_future(clock()) if duration else None
    try:
        await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stop.cancel()
        await cancel_and_wait(timer)
        await cancel_and_wait(task)  # what ended the client (an error of its own) is raised here
    if state["error"] is not None:
        where, exc = state["error"]
        raise _write_failed(where, exc) from None
    return state["frames"]


class SensorCapture:
    """Every datagram that reaches the sensor ports, with its arrival time (a raw recording): ``ports``
    ports from ``base_port`` on ``bind``, from the allowed ``sources`` (addresses or networks). ``out`` is
    the file, or a function that opens it, called once the ports are bound: a port in use then leaves the
    output as it was (it replaced a 502 KB recording with a 2.1 KB one before saying so)."""

    def __init__(self, out, *, layout: str, base_port: int, sensors: int = 15, bind: str = "0.0.0.0",
                 sources=("127.0.0.1", "::1"), rate: float = 100.0) -> None:
        self.ports = sensors if layout in ("sensor", "compact") else 1
        self.base_port = base_port
        self.bind = bind
        self.sources = SourceFilter(sources)
        self._out = out
        self._setup = {"layout": layout, "ports": self.ports, "base_port": base_port, "sensors": sensors,
                       "rate": rate}
        self.rec: SensorRecorder | None = None if callable(out) else SensorRecorder(out, self._setup)
        self.rejected = 0
        self.failed: OSError | None = None  # the write that failed (a full disk)
        self.on_failure = None  # called once when a write fails
        self._socks: list[socket.socket] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            for k in range(self.ports):
                sock = udp_socket(self.bind, self.base_port + k)
                self._socks.append(sock)
                self._loop.add_reader(sock.fileno(), self._readable, sock, k)
        except OSError as exc:
            self.close()
            last = self.base_port + self.ports - 1
            ports = f"{self.base_port}" if last == self.base_port else f"{self.base_port}-{last}"
            raise HanimError(f"cannot listen on the sensor ports {self.bind}:{ports}: {exc.strerror or exc}") from exc
        if self.rec is None:
            try:
                self.rec = SensorRecorder(self._out(), self._setup)
            except BaseException:
                self.close()
                raise

    def _readable(self, sock: socket.socket, k: int) -> None:
        drain(sock, lambda data, addr: self._datagram(k, data, addr))

    def _datagram(self, k: int, data: bytes, addr: tuple) -> None:
        if addr[0] not in self.sources:
            self.rejected += 1
            return
        if self.failed is not None:
            return
        try:
            self.rec.write(k, data)
        except OSError as exc:  # a full disk: stop writing, and let the command end with one line
            self.failed = exc
            self.close()
            if self.on_failure is not None:
                self.on_failure()

    @property
    def datagrams(self) -> int:
        return 0 if self.rec is None else self.rec.datagrams

    def close(self) -> None:
        for sock in self._socks:
            if self._loop is not None:
                self._loop.remove_reader(sock.fileno())
            sock.close()
        self._socks.clear()

    def finish(self) -> None:
        self.close()
        if self.rec is None:
            return
        try:
            self.rec.finish()
        except OSError as exc:
            self.failed = self.failed or exc


async def record_sensors(output: str, stop: asyncio.Event, *, duration: float | None = None, **capture) -> SensorCapture:
    """Every datagram that reaches the sensor ports into the raw recording ``output``, with its arrival
    time, until ``stop`` is set or ``duration`` seconds have passed (``capture``: :class:`SensorCapture`'s
    layout, ports, sensors, address and sources). A recording that cannot be written ends in one line."""
    opened: list = []

    def open_output():
        opened.append(files.create_binary(output, "recording"))
        return opened[0]

    cap = SensorCapture(open_output, **capture)
    try:
        cap.start()
        log.info("recording sensor datagrams on UDP %s:%d-%d", cap.bind, cap.base_port, cap.base_port + cap.ports - 1)
        cap.on_failure = stop.set
        loop = asyncio.get_running_loop()
        start, said = loop.time(), 0
        while not stop.is_set():
            try:
                async with asyncio.timeout(1.0):
                    await stop.wait()
            except asyncio.TimeoutError:
                pass
            if cap.datagrams != said:  # once a second while datagrams come
                said = cap.datagrams
                log.info("%d sensor datagrams recorded", said)
            if duration and loop.time() - start >= duration:
                break
    finally:
        cap.finish()
        try:
            for f in opened:
                f.close()
        except OSError as exc:
            cap.failed = cap.failed or exc
    if cap.failed is not None:
        raise HanimError(f"{output}: cannot write the recording: {cap.failed.strerror or cap.failed} "
                         f"({cap.datagrams} datagrams written; it is closed, and reads up to its last complete chunk)")
    return cap
