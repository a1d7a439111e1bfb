"""What the tests share: free ports, simulated sensors, console scripts with their log, and waits for
events with a deadline (never for a fixed time)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from lxml import etree

from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid import model as humanoid
from hanim_tools.humanoid.model import Skin
from hanim_tools.humanoid.rebase import RebaseOptions
from hanim_tools.marg import sim
from hanim_tools.marg.frames import encode_sample
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.server import MutupServer, ServerConfig

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# Each pytest-xdist worker takes ports from its own range, below the kernel's ephemeral ports (32768 on):
# two workers never probe the same port, and a port probed free is not handed out for a connection.
_WORKERS = max(int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1), 1)
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0) % _WORKERS
_WIDTH = 22000 // _WORKERS
_RANGE = (10000 + _WIDTH * _WORKER, 10000 + _WIDTH * (_WORKER + 1))
_next_base = [_RANGE[0] + (os.getpid() % 50) * 100]


_LOCKS: list = []  # the lock files of the ports this process took lately (its last 16 claims)
_LOCK_DIR = Path(os.environ.get("TMPDIR", "/tmp")) / "hanim-test-ports"
_LOCK_BLOCK = 32  # ports a lock file stands for


def _claim(base: int, n: int) -> bool:
    """Hold locks on the blocks of ports base..base+n-1: another suite on the same machine (its workers
    number their port ranges alike) skips them, where a probe alone raced it (a hanim-serve found its
    port taken by the other suite's). A worker runs one test at a time, so its 16 latest claims are kept
    and older ones released."""
    import fcntl

    _LOCK_DIR.mkdir(exist_ok=True)
    got = []
    for block in range(base // _LOCK_BLOCK, (base + n - 1) // _LOCK_BLOCK + 1):
        fd = os.open(_LOCK_DIR / str(block), os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            for f in got:
                os.close(f)
            return False
        got.append(fd)
    _LOCKS.append(got)
    while len(_LOCKS) > 16:
        for f in _LOCKS.pop(0):
            os.close(f)
    return True


def free_ports(n: int) -> int:
    """A base port with n consecutive free UDP (and TCP) ports; each call starts past the last, so two
    test processes (pytest-xdist) and two calls in one test do not collide, and the ports are locked for
    this process's life, so a second suite beside it does not take them either."""
    base = _next_base[0]
    if base + n >= _RANGE[1]:
        base = _RANGE[0]
    while base + n < _RANGE[1]:
        if not _claim(base, n):
            base = (base // _LOCK_BLOCK + 1) * _LOCK_BLOCK  # the next block
            continue
        socks = []
        try:
            for k in range(n):
                for t in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
                    s = socket.socket(socket.AF_INET, t)
                    socks.append(s)
                    s.bind(("127.0.0.1", base + k))
            _next_base[0] = base + n + 1
            return base
        except OSError:
            base += n + 1
        finally:
            for s in socks:
                s.close()
    _next_base[0] = _RANGE[0]
    raise RuntimeError("no free ports")


async def until(condition: Callable[[], bool], timeout: float = 10.0, what: str = "the condition") -> None:
    """Wait until ``condition()`` holds, checking every 10 ms; AssertionError after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"{what} did not happen within {timeout:g} s")
        await asyncio.sleep(0.01)


def until_sync(condition: Callable[[], bool], timeout: float = 10.0, what: str = "the condition") -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"{what} did not happen within {timeout:g} s")
        time.sleep(0.01)


def run(coro, timeout: float = 60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


class Sensors:
    """Simulated sensor datagrams (per-sensor layout) sent at 100 Hz: ``await run(seconds)`` or, from
    a task, ``start()`` ... ``await stop()``."""

    def __init__(self, base: int, sensors=range(15), motion="arm-raise", rec=None) -> None:
        self.base = base
        self.sensors = list(sensors)
        self.rec = rec if rec is not None else sim.simulate(sim.builtin_motion(motion), duration=8.0)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.i = 0
        self._task: asyncio.Task | None = None

    async def run(self, seconds: float = float("inf")) -> None:
        end = time.monotonic() + seconds
        start = time.monotonic()
        first = self.i
        while time.monotonic() < end:
            k = self.i % len(self.rec.t)
            for j in self.sensors:
                self.sock.sendto(encode_sample(j, self.i & 0xFFFF, self.rec.counts[k, j]), ("127.0.0.1", self.base + j))
            self.i += 1
            await asyncio.sleep(max(0.0, start + (self.i - first) * 0.01 - time.monotonic()))

    def start(self) -> Sensors:
        self._task = asyncio.ensure_future(self.run())
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def close(self) -> None:
        self.sock.close()

    async def __aenter__(self) -> Sensors:
        return self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()
        self.close()


class Frames:
    """A client's frames, collected by a task: ``await got.until(n)``, then ``await got.close()``."""

    def __init__(self, client, source=None) -> None:
        self.client = client
        self.items: list = []
        self._gen = source if source is not None else client.frames()
        self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        async for f in self._gen:
            self.items.append(f)

    async def until(self, n: int | Callable[[list], bool], timeout: float = 10.0) -> list:
        cond = (lambda: len(self.items) >= n) if isinstance(n, int) else (lambda: n(self.items))
        await until(lambda: cond() or self._task.done(), timeout, f"{n} frames")
        if self._task.done() and not self._task.cancelled() and self._task.exception() is not None:
            raise self._task.exception()
        assert cond(), f"the stream ended after {len(self.items)} frames"
        return self.items

    async def close(self) -> list:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await self._task
        await self.client.close()
        with contextlib.suppress(Exception):
            await self._gen.aclose()
        return self.items


async def collect(client, n: int | Callable[[list], bool], timeout: float = 10.0) -> list:
    """Frames from ``client`` until ``n`` arrived (or ``n(frames)`` holds); then the client is closed."""
    got = Frames(client)
    try:
        await got.until(n, timeout)
    finally:
        await got.close()
    return got.items


def make_config(**kw) -> tuple[ServerConfig, int, int]:
    base = free_ports(16)
    kw.setdefault("status_interval", 60)
    return ServerConfig(port=base + 15, sensor_port=base, **kw), base, base + 15


@contextlib.asynccontextmanager
async def serving(sources=(), **kw):
    """A started MutupServer on free ports: ``async with serving(...) as (server, base, port)``."""
    cfg, base, port = make_config(**kw)
    async with MutupServer(cfg, list(sources)) as server:
        yield server, base, port


def client(port: int, **kw) -> MutupClient:
    return MutupClient("127.0.0.1", port, **kw)


def reset_over(port: int, kind: str = "full", performer: str = "", timeout: float = 30.0):
    """Ask the hanim-serve on ``port`` for a reset (as a client named "tester") and return its notice
    once the server has taken it."""

    async def main():
        c = client(port, name="tester")
        got = Frames(c)
        try:
            await got.until(1, timeout)
            await c.request_reset(kind, performer)
            notices: list = []
            await until(lambda: bool(notices.extend(c.take_resets()) or notices), timeout, "the reset notice")
            return notices[0]
        finally:
            await got.close()

    return run(main(), timeout + 10)


class Process:
    """A console script with its stderr read line by line in a thread: ``wait_line(regex)``; ``stop()``
    ends it with SIGINT and returns (exit status, all of stderr)."""

    def __init__(self, name: str, *args, stdout=None, env=None) -> None:
        cmd = [str(BIN / name), *map(str, args)]
        self.proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=stdout, text=True, env=env)
        self.lines: list[str] = []
        self._new: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        with self.proc.stderr:
            for line in self.proc.stderr:
                self.lines.append(line)
                self._new.put(line)
        self._new.put(None)

    @property
    def log(self) -> str:
        return "".join(self.lines)

    def wait_line(self, pattern: str, timeout: float = 15.0) -> re.Match:
        """The first line of stderr (seen so far or to come) that matches ``pattern``."""
        rx = re.compile(pattern)
        for line in list(self.lines):
            m = rx.search(line)
            if m:
                return m
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no line matching {pattern!r} within {timeout:g} s; stderr so far:\n{self.log}")
            try:
                line = self._new.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"the process ended without a line matching {pattern!r}:\n{self.log}")
            m = rx.search(line)
            if m:
                return m

    def stop(self, timeout: float = 10.0) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # Every long-running command ends on SIGINT within 0.2 s: one that did not is named in the
            # suite's warnings, with its signal state and its last words, before it is killed.
            try:
                with open(f"/proc/{self.proc.pid}/status") as fh:
                    st = " ".join(re.findall(r"^(?:State|SigBlk|SigIgn|SigCgt):.*$", fh.read(), re.M))
            except OSError:
                st = ""
            warnings.warn(f"{' '.join(self.proc.args[:2])} did not end on SIGINT within {timeout} s ({st}); "
                          f"killed. Its stderr ends: {self.log[-600:]}", stacklevel=2)
            self.proc.kill()
            rc = self.proc.wait()
        self._reader.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return rc, self.log

    def wait(self, timeout: float = 60.0) -> tuple[int, str]:
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return rc, self.log

    def __enter__(self) -> Process:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def make_server(**kw) -> tuple[MutupServer, int, int]:
    """A MutupServer (not started) on free ports: (server, first sensor port, client port)."""
    cfg, base, port = make_config(**kw)
    return MutupServer(cfg), base, port


async def collect_for(client, seconds: float) -> list:
    """Frames from ``client`` over a window of ``seconds`` (an attack's length, not a wait)."""
    got = Frames(client)
    await asyncio.sleep(seconds)
    return await got.close()


def start(cmd, **kw) -> subprocess.Popen:
    """A console script (``cmd[0]``) started with its arguments."""
    return subprocess.Popen([str(BIN / cmd[0]), *map(str, cmd[1:])], **kw)


def run_together(*cmds, timeout: float = 60.0) -> list[subprocess.CompletedProcess]:
    """Console scripts (each ``cmd[0]``, with its arguments) run at once, their output captured as
    text; each one's outcome, in order. One still running after ``timeout`` is killed."""
    procs = [start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for cmd in cmds]
    done = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return done


def stop(*procs) -> None:
    """End each process with SIGINT (SIGKILL after 10 s) and close its pipes."""
    from hanim_tools.processes import stop_processes

    running = [p for p in procs if p is not None and p.poll() is None]
    killed = [p for p, code in zip(running, stop_processes(running)) if code == -signal.SIGKILL]
    for p in procs:  # closed before any warning: the suite turns warnings into errors, which skipped this
        if p is not None:
            for pipe in (p.stdout, p.stderr):
                if pipe is not None:
                    pipe.close()
    for p in killed:
        warnings.warn(f"{' '.join(map(str, p.args[:2]))} did not end on SIGINT within 10 s; killed", stacklevel=2)


def wait_url(proc: subprocess.Popen, timeout: float = 20.0) -> str:
    """The viewer's URL, as the process prints it on stdout."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        m = re.search(r"viewer: (http://\S+)", line or "")
        if m:
            return m.group(1)
        if proc.poll() is not None:
            break
    raise AssertionError("the viewer did not print its URL")


def wait_port(port: int, timeout: float = 30.0, host: str = "127.0.0.1") -> None:
    """Until something accepts TCP connections on ``port`` (30 s: a server starting beside a loaded
    machine's other suite took more than 15)."""
    def up() -> bool:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            return False

    until_sync(up, timeout, f"a listener on port {port}")


# -- models, schemas and an independent X3D oracle (lxml alone, none of hanim_tools' code) --

SHARED = ROOT.parent / "shared"


ANDYLOW = ROOT / "models" / "AndyLow.wrl"


NANCY = SHARED / "data" / "hanim" / "nancy.wrl"


SCHEMAS = SHARED / "schemas" / "x3d"


GOLDEN = ROOT / "tests" / "golden"


_schemas: dict[str, etree.XMLSchema] = {}


def x3d_schema(version: str) -> etree.XMLSchema:
    path = SCHEMAS / f"x3d-{version}.xsd"
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared, beside the checkout)")
    if version not in _schemas:
        _schemas[version] = etree.XMLSchema(etree.parse(str(path)))
    return _schemas[version]


def floats(text: str | None, default) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=float)
    return np.array(text.replace(",", " ").split(), dtype=float)


def rotation_matrix(r) -> np.ndarray:
    x, y, z, a = r
    n = np.linalg.norm([x, y, z])
    if n == 0 or a == 0:
        return np.eye(3)
    k = np.array([x, y, z]) / n
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def element_matrix(el, rotation=None) -> np.ndarray:
    """X3D Transform rule: T * C * R * SR * S * -SR * -C (ISO/IEC 19775-1 10.4.4)."""
    t = floats(el.get("translation"), (0, 0, 0))
    c = floats(el.get("center"), (0, 0, 0))
    R = rotation_matrix(rotation if rotation is not None else floats(el.get("rotation"), (0, 0, 1, 0)))
    s = floats(el.get("scale"), (1, 1, 1))
    SR = rotation_matrix(floats(el.get("scaleOrientation"), (0, 0, 1, 0)))
    L = R @ SR @ np.diag(s) @ SR.T
    M = np.eye(4)
    M[:3, :3] = L
    M[:3, 3] = t + c - L @ c
    return M


def x3d_world_points(data: bytes, rotations: dict | None = None) -> dict[str, np.ndarray]:
    """Segment name -> (N, 3) world vertices of an X3D humanoid, optionally posed.

    ``rotations`` maps joint names to SFRotation tuples that replace the
    joints' own rotation.
    """
    rotations = rotations or {}
    root = etree.fromstring(data)
    defs = {el.get("DEF"): el for el in root.iter() if el.get("DEF")}
    hum = root.find(".//HAnimHumanoid")
    out: dict[str, np.ndarray] = {}

    def resolve(el):
        return defs[el.get("USE")] if el.get("USE") else el

    def walk(joint, parent):
        M = parent @ element_matrix(joint, rotations.get(joint.get("name")))
        for child in joint:
            if child.tag == "HAnimSegment":
                pts = []
                for shape in child.iter("Shape"):
                    for g in shape:
                        g = resolve(g)
                        coord = g.find("Coordinate")
                        if coord is not None:
                            pts.append(floats(coord.get("point"), ()).reshape(-1, 3))
                p = np.concatenate(pts) if pts else np.zeros((0, 3))
                out[child.get("name")] = p @ M[:3, :3].T + M[:3, 3]
            elif child.tag == "HAnimJoint" and not child.get("USE"):
                walk(child, M)

    Mh = element_matrix(hum)
    for j in hum:
        if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton":
            walk(j, Mh)
    return out


def x3d_joint_positions(data: bytes) -> dict[str, np.ndarray]:
    """Joint name -> world position (its center through its chain) of an X3D humanoid."""
    root = etree.fromstring(data)
    hum = root.find(".//HAnimHumanoid")
    out: dict[str, np.ndarray] = {}

    def walk(joint, parent):
        M = parent @ element_matrix(joint)
        c = floats(joint.get("center"), (0, 0, 0))
        out[joint.get("name")] = (M @ np.append(c, 1.0))[:3]
        for child in joint:
            if child.tag == "HAnimJoint" and not child.get("USE"):
                walk(child, M)

    for j in hum:
        if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton":
            walk(j, element_matrix(hum))
    return out


CORPUS = SHARED / "data" / "hanim" / "corpus"


FILES = ["DonHumanoid.x3d", "Humanoid2.x3d", "JoeKick.x3d", "JohnJoint2.x3d", "KoreanCharacter01Jin.x3d",
         "KoreanCharacterMotionAnnexB01Jin.x3d", "gunner.wrl", "joe_1.1.wrl", "nancy_h-anim.wrl", "sarge.wrl",
         "surprise.wrl", "yt_005.wrl", "marvin_005.wrl"]


def andy(layout="local") -> humanoid.Humanoid:
    h = extract.from_scene(vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl"))
    return rebase.rebase(h, RebaseOptions(layout=layout))


def make_skinned() -> humanoid.Humanoid:
    """Andy with one skin: every segment's vertices, weighted to their joint, the forearm
    blended half and half with the upper arm."""
    h = andy("centers")
    pts, faces, offset = [], [], 0
    for j in h.root.walk():
        m = j.segment.meshes[0]
        pts.append(m.points)
        idx = m.coord_index.copy()
        idx[idx >= 0] += offset
        faces.append(idx)
        n = len(m.points)
        j.skin_index = np.arange(offset, offset + n)
        j.skin_weight = np.ones(n)
        offset += n
    shoulder, elbow = h.joint("l_shoulder"), h.joint("l_elbow")
    elbow.skin_weight = np.full(len(elbow.skin_index), 0.5)
    shoulder.skin_index = np.concatenate([shoulder.skin_index, elbow.skin_index])
    shoulder.skin_weight = np.concatenate([shoulder.skin_weight, np.full(len(elbow.skin_index), 0.5)])
    first = h.root.segment.meshes[0]
    skin_mesh = humanoid.Mesh("IndexedFaceSet", np.concatenate(pts), np.concatenate(faces), {}, appearance=first.appearance)
    h.skin = Skin(np.concatenate(pts), [skin_mesh], name="andy_skin")
    return h


H11 = """#VRML V2.0 utf8
PROTO Joint [ exposedField SFString name "" exposedField SFVec3f center 0 0 0
  exposedField SFVec3f translation 0 0 0 exposedField SFRotation rotation 0 0 1 0 exposedField MFNode children [] ]
  { Transform { center IS center translation IS translation rotation IS rotation children IS children } }
PROTO Segment [ exposedField SFString name "" exposedField MFNode children [] ] { Group { children IS children } }
PROTO Humanoid [ exposedField SFString name "" exposedField SFVec3f translation 0 0 0
  exposedField MFNode humanoidBody [] ] { Transform { translation IS translation children IS humanoidBody } }
"""


BODY = """DEF H Humanoid { name "h" humanoidBody [
  DEF HR Joint { name "HumanoidRoot" center 0 1 0 children [
    DEF SACRUM Segment { name "sacrum" children [
      Shape { geometry IndexedFaceSet { coord Coordinate { point [0 1 0, 1 1 0, 0 2 0] } coordIndex [0 1 2 -1] } }
      %s ] }
  ] } ] }
"""


PROTOS = H11 + """PROTO Blinker [ exposedField SFColor color 1 0 0 field SFTime period 2 eventIn SFBool set_on
    exposedField MFString label [ "a b" "c" ] field SFNode look Material { diffuseColor 0 1 0 } ] {
  DEF T TimeSensor { cycleInterval IS period loop TRUE }
  DEF CI ColorInterpolator { key [ 0 1 ] keyValue [ 1 0 0 0 0 1 ] }
  Shape { appearance Appearance { material DEF M Material { diffuseColor IS color } } geometry Text { string IS label } }
  ROUTE T.fraction_changed TO CI.set_fraction
  ROUTE CI.value_changed TO M.set_diffuseColor
}
EXTERNPROTO Far [ exposedField SFVec3f where eventIn SFBool go ] [ "far.wrl#Far" "http://example.org/far.wrl#Far" ]
DEF B1 Blinker { color 0 0 1 label [ "hello" ] }
DEF F1 Far { where 1 2 3 }
""" + BODY % "DEF B2 Blinker { period 3 }" + """
DEF TS TouchSensor {}
ROUTE TS.isActive TO B2.set_on
ROUTE TS.isOver TO F1.go
"""


def jsonl_of_replay(path, count: int, *replay_args) -> list[dict]:
    """What `hanim-stream --format jsonl --count COUNT` prints of a `hanim-replay PATH` (a recording, a BVH
    file, a truth file), parsed: a line a frame."""
    import json

    port = free_ports(2)
    replay = Process("hanim-replay", path, "--port", port, *replay_args)
    try:
        replay.wait_line("listening on")
        r = subprocess.run([str(BIN / "hanim-stream"), "--server", f"127.0.0.1:{port}", "--format", "jsonl",
                            "--count", str(count)], capture_output=True, text=True, timeout=60)
    finally:
        replay.stop()
    assert r.returncode == 0, r.stderr
    return [json.loads(x) for x in r.stdout.splitlines()]


@contextlib.contextmanager
def loopback(n: int, family=socket.AF_INET):
    """A bound non-blocking sender and ``n`` bound receivers (3 s timeouts) on loopback, closed after."""
    host = "127.0.0.1" if family == socket.AF_INET else "::1"
    receivers = [socket.socket(family, socket.SOCK_DGRAM) for _ in range(n)]
    sender = socket.socket(family, socket.SOCK_DGRAM)
    try:
        for r in receivers:
            r.bind((host, 0))
            r.settimeout(3)
        sender.bind((host, 0))
        sender.setblocking(False)
        yield sender, receivers
    finally:
        sender.close()
        for r in receivers:
            r.close()
