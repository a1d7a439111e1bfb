"""The live page as a sink of the stream: frames, the layout, the panel, resets and the server's
presence to every page; the page's requests (reset, assign) back to the server, checked first."""

from __future__ import annotations

import time

from hanim_tools.mutup.events import MAX_NAME, PERFORMER_NAME, RESET_KINDS
from hanim_tools.stream import POSES, Sink
from hanim_tools.viewer.server import ViewerServer, frame_message

__all__ = ["ViewerSink"]


class ViewerSink(Sink):
    """``viewer`` shows what ``client`` (a MutupClient or NatsClient) streams; the page's buttons ask
    ``client`` for resets and assignments."""

    def __init__(self, viewer: ViewerServer, client) -> None:
        self.viewer = viewer
        self.client = client
        viewer.on_message = self.page_message

    async def page_message(self, msg: dict) -> None:
        """A page's request, as it came over its WebSocket (possibly hostile)."""
        kind = msg.get("type")
        if kind == "reset":
            what, who = msg.get("kind", "full"), msg.get("performer", "")
            await self.client.request_reset(what if what in RESET_KINDS else "full",
                                            who if isinstance(who, str) and PERFORMER_NAME.match(who) else "")
        elif kind == "assign":
            tracker, joint = msg.get("tracker"), msg.get("joint")
            if isinstance(tracker, str) and isinstance(joint, str) and len(tracker) <= MAX_NAME \
                    and len(joint) <= MAX_NAME:
                await self.client.request_assign(tracker, joint)

    def on_layout(self, layout) -> None:
        v = self.viewer
        v.config["frame_joints"] = list(layout.names)
        v.config["performers"] = layout.roster.to_json()
        v.config["sensor_calibration"] = "nominal" if layout.calibrated is False else "file"
        v.config["replay"] = layout.replay  # a recording the server replays: the page says so
        # where each performer's root rests: the page moves the humanoid by how far the root has gone from it
        v.config["rest_roots"] = {str(pid): list(layout.rest_root(pid)) for pid in layout.roster.ids}
        v.broadcast({"type": "hello", **v.config})

    def on_frame(self, f) -> None:
        for r in f.resets:
            self.viewer.broadcast({"type": "reset_done", "kind": r.kind, "by": r.by, "seq": f.seq,
                                   "time": time.strftime("%H:%M:%S")})
        self.viewer.broadcast(frame_message(f))

    def on_pending(self, p) -> None:
        self.viewer.broadcast({**p.to_json(), "pose": POSES[p.kind]})

    def on_panel(self, panel) -> None:
        self.viewer.config["sensors"] = list(panel.rows) if panel is not None else []
        self.viewer.broadcast({"type": "sensors", "rows": self.viewer.config["sensors"]})

    def on_upstream(self, state: str, reason: str) -> None:
        self.viewer.set_upstream(state, reason)

    async def close(self) -> None:
        await self.viewer.close()
