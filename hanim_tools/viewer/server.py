"""The browser viewer's local server: one port for the page (HTTP) and its WebSocket.

Serves the viewer page (``static/``), X_ITE from the project's
``node_modules`` (installed from package-lock.json by the set-up; never a
CDN, so the page works with no internet), the humanoid as X3D (a ``.wrl``
is rebased on the fly), and a WebSocket that carries frames to the page
and the page's requests (reset) back.
"""

from __future__ import annotations

import asyncio
import json
import logging
import mimetypes
import os
from pathlib import Path

from ..errors import HanimError

__all__ = ["ViewerServer", "xite_dir", "load_model"]

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "AndyLow.wrl"


def xite_dir() -> Path:
    """X_ITE's dist folder: $HANIM_XITE_DIR, or node_modules/x_ite/dist of the checkout."""
    env = os.environ.get("HANIM_XITE_DIR")
    path = Path(env) if env else ROOT / "node_modules" / "x_ite" / "dist"
    if not (path / "x_ite.min.js").exists():
        raise HanimError(f"X_ITE is not installed ({path} has no x_ite.min.js); run 'npm ci' in {ROOT} "
                         "(make test does it), or set HANIM_XITE_DIR")
    return path


def load_model(path: str | None) -> tuple[bytes, list[str], bool]:
    """The humanoid as X3D bytes, its joints in set_pose order, and whether it has a MotionUpdater.

    ``.x3d`` files are served as they are; anything else (VRML97) is rebased
    with the default options. ``None`` means the bundled Andy.
    """
    from .. import files, x3d, x3d_reader
    from ..rebase import rebase

    src = Path(path) if path else BUNDLED
    text = files.read_text(src)
    if text.lstrip("\ufeff \t\r\n").startswith("<"):
        h = x3d_reader.read_x3d(text, src.name)
        data = text.encode("utf-8")
        has_script = b'DEF="MotionUpdater"' in data or b"DEF='MotionUpdater'" in data
        return data, x3d.pose_order(h), has_script
    h = rebase(files.read_humanoid(src))
    return x3d.to_x3d(h), x3d.pose_order(h), True


class ViewerServer:
    """HTTP + WebSocket on one port. ``broadcast()`` frames; ``on_message`` gets the page's messages."""

    def __init__(self, model: bytes, joints: list[str], has_script: bool, *, mode: str, host: str = "127.0.0.1",
                 port: int = 8080, on_message=None, title: str = "Andy") -> None:
        self.model = model
        self.config = {"mode": mode, "joints": joints, "script": has_script, "title": title}
        self.host = host
        self.port = port
        self.on_message = on_message
        self.clients: set = set()
        self.xite = xite_dir()
        self._server = None
        self.sent = 0
        self.dropped = 0

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    async def start(self) -> None:
        from websockets.asyncio.server import serve

        self._server = await serve(self._ws, self.host, self.port, process_request=self._http,
                                   compression=None, max_size=65536, ping_interval=10, ping_timeout=20)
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

    def _http(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = request.path.split("?", 1)[0]
        if path == "/ws":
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
        elif path.startswith("/static/"):
            f = self._file(STATIC, path[len("/static/"):])
            if f is not None:
                body = f.read_bytes()
                ctype = mimetypes.guess_type(f.name)[0] or ctype
        elif path.startswith("/x_ite/"):
            f = self._file(self.xite, path[len("/x_ite/"):])
            if f is not None:
                body = f.read_bytes()
                ctype = mimetypes.guess_type(f.name)[0] or ctype
                if f.suffix in (".js", ".mjs"):
                    ctype = "text/javascript"
        if body is None:
            return connection.respond(404, "not found\n")
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-cache")])
        return Response(200, "OK", headers, body)

    async def _ws(self, ws) -> None:
        self.clients.add(ws)
        try:
            await ws.send(json.dumps({"type": "hello", **self.config}))
            async for text in ws:
                try:
                    msg = json.loads(text)
                except ValueError:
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
