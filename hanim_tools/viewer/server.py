"""The browser viewer's local server: one port for the page (HTTP) and its WebSocket.

Serves the viewer page (``static/``), X_ITE (found by :func:`xite_dir`:
never a CDN, so the page works with no internet), the humanoid as X3D (a
``.wrl`` is rebased on the fly), and a WebSocket that carries frames to the
page and the page's requests (reset) back.

Only this machine's pages may drive it: HTTP answers only requests whose
``Host`` is a loopback name or the configured host (no DNS rebinding), and the
WebSocket accepts only the page's own origin and ``allow_origins``
(docs/security.md). Page requests are rate-limited per page.
"""

from __future__ import annotations

import asyncio
import json
import logging
import mimetypes
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from websockets.asyncio.server import serve
from websockets.datastructures import Headers
from websockets.http11 import Response

from hanim_tools import jsonin
from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid.model import baked, transform_matrix

MAX_PAGES = 64

__all__ = ["MAX_PAGES", "ViewerServer", "Model", "xite_dir", "load_model", "model_bounds", "model_placement", "frame_message",
           "XITE_HINT"]

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
_CHECKOUT = Path(__file__).resolve().parents[2]
_LOOPBACK_HOSTS = {"localhost", "127.0.0.1", "[::1]", "::1"}
_MAX_PATH = 1024
XITE_HINT = ("install it with 'npm install --prefix ~/.local/share/hanim-tools x_ite@15.0.1', "
             "or set HANIM_XITE_DIR to a folder holding x_ite.min.js")


def _user_xite() -> Path:
    base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / "hanim-tools" / "node_modules" / "x_ite" / "dist"


def nats_ws_dir() -> Path | None:
    """nats.ws's browser bundle (the page's NATS client for ``hanim-view --nats``), beside X_ITE: the
    checkout's node_modules or the per-user place; None when it is not installed."""
    for base in (_CHECKOUT / "node_modules", _user_xite().parents[1]):
        path = base / "nats.ws" / "esm"
        if (path / "nats.js").exists():
            return path
    return None


def xite_dir() -> Path:
    """X_ITE's dist folder: $HANIM_XITE_DIR, else the checkout's node_modules, else the per-user place."""
    env = os.environ.get("HANIM_XITE_DIR")
    candidates = [Path(env)] if env else [_CHECKOUT / "node_modules" / "x_ite" / "dist", _user_xite()]
    for path in candidates:
        if (path / "x_ite.min.js").exists():
            return path
    where = " or ".join(str(p) for p in candidates)
    if not env and (_CHECKOUT / "package-lock.json").exists():  # a checkout: its lock file says which X_ITE
        hint = f"run 'make viewer' in {_CHECKOUT} (npm ci, from its package-lock.json)"
    else:
        hint = XITE_HINT
    raise HanimError(f"X_ITE (the viewer's X3D browser) is not installed ({where} has no x_ite.min.js): {hint}")


@dataclass
class Model:
    """The humanoid the page shows: its X3D bytes, its joints in set_pose order, whether it has a
    MotionUpdater, its box in the default pose ([[x, y, z] min, [x, y, z] max], metres, in the world:
    its own scale and place applied) and where its root is (:func:`model_placement`)."""

    data: bytes
    joints: list[str]
    script: bool
    bounds: list
    placement: dict


def load_model(path: str | None) -> Model:
    """The humanoid to show, read through :func:`~hanim_tools.files.read_humanoid`: X3D is served as it
    is; anything else (VRML97) is rebased with the default options. ``None`` means the bundled Andy."""

    src = Path(path) if path else files.bundled_model()
    h, as_read = files.shown_humanoid(src)
    if as_read:
        return Model(files.read_bytes(src), x3d.pose_order(h), h.motion_updater, model_bounds(h), model_placement(h))
    return Model(x3d.to_x3d(h), x3d.pose_order(h), True, model_bounds(h), model_placement(h))


def _placed(h):
    """The humanoid's own transform (translation, rotation, scale about its center), as a 4x4 matrix."""
    return transform_matrix(h.translation, h.rotation, h.scale, h.scale_orientation, h.center)


def model_bounds(h) -> list:
    """The humanoid's box in its default pose, in the world (its own transform applied: a humanoid modelled
    in inches with a scale of 0.0254 is 1.8 m tall here): segment vertices, or joint places when it has none."""

    b = baked(h)
    pts = [j.segment.points for j in b.root.walk() if j.segment is not None and j.segment.vertex_count]
    pts += [np.array([j.center for j in b.root.walk()])]
    allp = np.concatenate(pts)
    M = _placed(h)
    allp = allp @ M[:3, :3].T + M[:3, 3]
    return [np.round(allp.min(axis=0), 4).tolist(), np.round(allp.max(axis=0), 4).tolist()]


def model_placement(h) -> dict:
    """Where the page moves the root from: the root joint's own ``translation`` (its units), the height of
    its place in the world (metres) and the humanoid's scale (metres per unit of its frame)."""
    M = _placed(h)
    root = h.root
    place = M @ np.append(root.translation + root.center, 1.0)
    scale = float(np.mean(np.abs(np.asarray(h.scale, dtype=float)))) or 1.0
    return {"root": np.round(root.translation, 6).tolist(), "hip": round(float(place[1]), 6), "scale": scale}


def frame_message(f) -> dict:
    """A :class:`~hanim_tools.stream.StreamFrame` as the page's frame message."""
    return {"type": "frame", "seq": f.seq, "counter": f.counter, "t_us": f.timestamp_us,
            "rot": np.round(f.rotations, 6).tolist(), "stale": f.stale, "calibrated": f.calibrated,
            "performer": f.performer, "root": np.round(f.root, 4).tolist(), "inferred": f.inferred,
            "contact": f.contact}


class ViewerServer:
    """HTTP + WebSocket on one port. ``broadcast()`` frames; ``on_message`` gets the page's messages."""

    def __init__(self, model: bytes, joints: list[str], has_script: bool, *, mode: str, host: str = "127.0.0.1",
                 bounds: list | None = None, placement: dict | None = None,
                 port: int = 8080, on_message=None, title: str = "Andy", frame_joints: list[str] | None = None,
                 allow_origins: list[str] | None = None, allow_hosts: list[str] | None = None,
                 message_rate: float = 10.0, max_pages: int = MAX_PAGES) -> None:
        self.model = model
        self.max_pages = max_pages  # an honest page got 17 frames in 2 s beside 1,500 others; at most this many
        self.refused_pages = 0
        self.config = {"mode": mode, "joints": joints, "script": has_script, "title": title,
                       "frame_joints": list(frame_joints or joints),
                       "bounds": bounds or [[-0.5, 0.0, -0.3], [0.5, 1.8, 0.3]],
                       "placement": placement or {"root": [0.0, 0.0, 0.0], "hip": 0.92, "scale": 1.0},
                       "rest_roots": {}}
        self.host = host
        self.port = port
        self.on_message = on_message
        self.allow_origins = {o.rstrip("/") for o in allow_origins or []}
        self.allow_hosts = {h.lower() for h in (allow_hosts or [])} | {host.lower()}
        self.message_rate = message_rate
        self.clients: set = set()
        self.xite = xite_dir()
        self._server = None
        self.sent = 0
        self.dropped = 0
        self.refused = 0
        self.messages_dropped = 0
        self.upstream: dict = {"type": "status", "upstream": "connecting", "reason": ""}

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host  # IPv6
        return f"http://{host}:{self.port}/"

    async def start(self) -> None:
        # close_timeout: on Ctrl-C a page that does not answer the closing handshake (a frozen tab) is
        # dropped after a second; websockets' default, 10 s, held the command that long.
        self._server = await serve(self._ws, self.host, self.port, process_request=self._http,
                                   compression=None, max_size=65536, ping_interval=10, ping_timeout=20,
                                   close_timeout=1.0)
        self.port = self._server.sockets[0].getsockname()[1] if self.port == 0 else self.port

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def _file(self, base: Path, rel: str) -> Path | None:
        target = (base / rel).resolve()
        if base.resolve() not in target.parents or not target.is_file():
            return None
        return target

    def _host_ok(self, host: str | None) -> bool:
        if not host:
            return False
        name = host.lower()
        if name.startswith("["):
            name = name[:name.find("]") + 1]
        else:
            name = name.rsplit(":", 1)[0]
        return name in _LOOPBACK_HOSTS or name in self.allow_hosts

    def _origin_ok(self, origin: str | None, host: str | None) -> bool:
        if origin is None:
            return True  # not a browser page (a script or tool on this machine)
        origin = origin.rstrip("/")
        return origin == f"http://{host}" or origin in self.allow_origins

    def _http(self, connection, request):
        try:
            return self._route(connection, request)
        except Exception as exc:  # noqa: BLE001 - a request must never take the viewer down
            log.debug("viewer request failed: %s", exc)
            return connection.respond(400, "bad request\n")

    def _route(self, connection, request):
        host = request.headers.get("Host")
        if not self._host_ok(host):
            self.refused += 1
            return connection.respond(421, "this viewer answers only for its own host names\n")
        path = request.path.split("?", 1)[0]
        if len(path) > _MAX_PATH or "\x00" in path or "%00" in path:
            return connection.respond(400, "bad path\n")
        if path == "/ws":
            if not self._origin_ok(request.headers.get("Origin"), host):
                self.refused += 1
                log.warning("refused a WebSocket from origin %s (use --allow-origin to permit it)",
                            request.headers.get("Origin"))
                return connection.respond(403, "cross-origin WebSocket refused\n")
            if len(self.clients) >= self.max_pages:
                self.refused += 1
                if self.refused_pages % 100 == 0:
                    log.warning("refused a page: %d are open, the most this viewer serves",
                                len(self.clients))
                self.refused_pages += 1
                return connection.respond(503, "this viewer serves no more pages now\n")
            return None  # the WebSocket handshake goes on
        body, ctype = None, "application/octet-stream"
        if path == "/favicon.ico":
            return Response(204, "No Content", Headers([("Content-Length", "0")]), b"")
        if path in ("/", "/index.html"):
            body, ctype = (STATIC / "index.html").read_bytes(), "text/html; charset=utf-8"
        elif path == "/config.json":
            body, ctype = json.dumps(self.config).encode(), "application/json"
        elif path == "/model.x3d":
            body, ctype = self.model, "model/x3d+xml"
        elif path.startswith(("/static/", "/x_ite/", "/nats/")):
            base = {"static": STATIC, "x_ite": self.xite, "nats": nats_ws_dir()}[path.split("/", 2)[1]]
            f = self._file(base, path.split("/", 2)[2]) if base is not None else None
            if f is not None:
                body = f.read_bytes()
                ctype = "text/javascript" if f.suffix in (".js", ".mjs") else mimetypes.guess_type(f.name)[0] or ctype
        if body is None:
            return connection.respond(404, "not found\n")
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-cache"),
                           ("X-Content-Type-Options", "nosniff")])
        return Response(200, "OK", headers, body)

    async def _ws(self, ws) -> None:
        self.clients.add(ws)
        allowance, last, dropped = self.message_rate, time.monotonic(), 0
        try:
            await ws.send(json.dumps({"type": "hello", **self.config}))
            await ws.send(json.dumps(self.upstream))
            async for text in ws:
                now = time.monotonic()
                allowance = min(self.message_rate, allowance + (now - last) * self.message_rate)
                last = now
                if allowance < 1.0:
                    dropped += 1
                    self.messages_dropped += 1
                    continue
                allowance -= 1.0
                if dropped:
                    log.info("a page sent %d requests too fast; they were dropped", dropped)
                    dropped = 0
                try:
                    msg = jsonin.loads(text)
                except (ValueError, RecursionError):
                    continue
                if isinstance(msg, dict) and self.on_message is not None:
                    try:
                        await self.on_message(msg)
                    except HanimError as exc:
                        log.warning("viewer request %s failed: %s", msg.get("type"), exc)
        except Exception as exc:  # noqa: BLE001 - a page that vanishes must not take the viewer down
            log.debug("viewer connection ended: %s", exc)
        finally:
            self.clients.discard(ws)

    def set_upstream(self, state: str, reason: str = "") -> None:
        """Tell every page where the data comes from: 'connected', 'down' (and why)."""
        self.upstream = {"type": "status", "upstream": state, "reason": reason}
        self.broadcast(self.upstream)

    def broadcast(self, msg: dict) -> None:
        """Send to every page; a page still busy with the previous frame skips this one."""
        if not self.clients:
            return
        text = json.dumps(msg, separators=(",", ":"))
        for ws in list(self.clients):
            transport = getattr(ws, "transport", None)
            if transport is not None and transport.get_write_buffer_size() > 65536:
                self.dropped += 1
                continue
            asyncio.ensure_future(self._send(ws, text))

    async def _send(self, ws, text: str) -> None:
        try:
            await ws.send(text)
            self.sent += 1
        except Exception:  # noqa: BLE001 - closed pages are dropped
            self.clients.discard(ws)
