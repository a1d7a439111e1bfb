"""VRChat's OSC trackers out: the performer's body as up to eight full-body trackers and a head reference.

VRChat (and apps that take its protocol) listens for OSC over UDP on port 9000:

* ``/tracking/trackers/N/position (f)x y z`` and ``/tracking/trackers/N/rotation (f)x y z`` for N = 1..8:
  each tracker's place in metres and its orientation as Euler angles in degrees, both in the world (the
  play space), in Unity's frame;
* ``/tracking/trackers/head/position`` and ``/rotation``: where the head is, which VRChat uses only to align
  the trackers' space with the headset's.

Unity's frame is left-handed, Y up, the avatar facing +Z with its right side at +X; X3D's is right-handed,
Y up, facing +Z with its left side at +X: the map is the mirror ``x -> -x`` (:mod:`.vmc`'s
``to_unity_points`` and ``to_unity_quats``). Unity's Euler angles are those of ``Transform.eulerAngles``:
the rotation is about Z, then X, then Y, each about the world's axes, so ``q = qy ⊗ qx ⊗ qz``.

The trackers sit on the body's joints (:data:`TRACKERS`: the hip on the root, the chest on the lowest spine
joint, a foot on its ankle, a knee on its knee, an elbow on its elbow), each oriented as its segment, at the
places the body's forward kinematics gives them (the layout's offsets and each frame's segment orientations
and root), scaled by ``scale`` (the wearer's height over the body's). Fewer trackers often work better
(SlimeVR's users send hip and feet): the set is the caller's. Quaternions are (w, x, y, z), Hamilton.
"""

from __future__ import annotations

import logging
import socket
from typing import Sequence

import numpy as np
from pythonosc import osc_bundle_builder, osc_message_builder

from hanim_tools import quat
from hanim_tools.adapters.vmc import to_unity_points, to_unity_quats
from hanim_tools.skeleton import to_hanim11
from hanim_tools.stream import Sink

__all__ = ["TRACKERS", "DEFAULT_TRACKERS", "VrchatEncoder", "VrchatSink", "unity_euler", "VRCHAT_PORT"]

log = logging.getLogger(__name__)

VRCHAT_PORT = 9000
# tracker name -> the H-Anim 1.1 joints it may sit on (the first the skeleton has)
TRACKERS: dict[str, tuple[str, ...]] = {
    "hip": ("HumanoidRoot",),
    "chest": ("vt12", "vl1", "vl5", "vl3"),
    "left_foot": ("l_ankle",), "right_foot": ("r_ankle",),
    "left_knee": ("l_knee",), "right_knee": ("r_knee",),
    "left_elbow": ("l_elbow",), "right_elbow": ("r_elbow",),
}
GROUPS = {"feet": ("left_foot", "right_foot"), "knees": ("left_knee", "right_knee"),
          "elbows": ("left_elbow", "right_elbow")}
DEFAULT_TRACKERS = ("hip", "chest", "feet", "knees")
HEAD = ("skullbase", "vc4", "vc7")


def expand(names: Sequence[str]) -> list[str]:
    """Tracker names with the groups (feet, knees, elbows) expanded, in :data:`TRACKERS` order."""
    want = set()
    for n in names:
        if n in GROUPS:
            want.update(GROUPS[n])
        elif n in TRACKERS:
            want.add(n)
        else:
            raise ValueError(f"unknown tracker {n!r}; expected {', '.join([*TRACKERS, *GROUPS])}")
    return [t for t in TRACKERS if t in want]


def unity_euler(q_unity: np.ndarray) -> np.ndarray:
    """(..., 4) rotations in Unity's frame (w, x, y, z) as Unity's Euler angles (..., 3), degrees, (x, y, z):
    ``q = qy(y) ⊗ qx(x) ⊗ qz(z)``, each in [-180, 180] (x in [-90, 90])."""
    q = np.asarray(q_unity, dtype=float)
    R = quat.to_matrix(q)  # (..., 3, 3), columns the rotated axes
    # R = Ry Rx Rz: R[1,2] = -sin(x); R[0,2] = cos(x) sin(y); R[2,2] = cos(x) cos(y);
    # R[1,0] = cos(x) sin(z); R[1,1] = cos(x) cos(z)
    x = np.arcsin(np.clip(-R[..., 1, 2], -1.0, 1.0))
    y = np.arctan2(R[..., 0, 2], R[..., 2, 2])
    z = np.arctan2(R[..., 1, 0], R[..., 1, 1])
    lock = np.abs(R[..., 1, 2]) > 1.0 - 1e-9  # x at +-90 degrees: y and z turn about one axis; z taken 0
    y = np.where(lock, np.arctan2(-R[..., 2, 0], R[..., 0, 0]), y)
    z = np.where(lock, 0.0, z)
    return np.degrees(np.stack([x, y, z], axis=-1))


class VrchatEncoder:
    """A skeleton's frames as VRChat OSC tracker bundles (sans-I/O: orientations and the root in, bytes out).

    ``names``/``parents`` the layout's skeleton; ``offsets`` (J, 3) each joint's default-pose offset from its
    parent in metres (the root's: its rest place); ``trackers`` the tracker names (:func:`expand`);
    ``scale`` the wearer's height over the body's."""

    def __init__(self, names: Sequence[str], parents: Sequence[int], offsets, trackers: Sequence[str] = DEFAULT_TRACKERS,
                 scale: float = 1.0) -> None:
        self.names = [to_hanim11(n) for n in names]
        self.parents = list(parents)
        self.offsets = np.asarray(offsets, dtype=float)
        self.scale = float(scale)
        self.slots: list[tuple[int, str, int]] = []  # (tracker number 1..8, tracker name, joint)
        for name in expand(trackers):
            joint = next((self.names.index(j) for j in TRACKERS[name] if j in self.names), None)
            if joint is None:
                log.warning("VRChat: the skeleton has no joint for the %s tracker; it is left out", name)
                continue
            self.slots.append((len(self.slots) + 1, name, joint))
        if len(self.slots) > 8:
            raise ValueError("VRChat takes at most eight trackers")
        self.head = next((self.names.index(j) for j in HEAD if j in self.names), None)
        self.frames = 0

    def places(self, world: np.ndarray, root: np.ndarray) -> np.ndarray:
        """Each joint's world place (J, 3), metres, X3D frame, unscaled."""
        at = np.zeros((len(self.names), 3))
        for k, p in enumerate(self.parents):
            at[k] = root if p < 0 else at[p] + quat.rotate(world[p], self.offsets[k])
        return at

    def poses(self, world: np.ndarray, root: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(address stem, Unity position (3,), Unity Euler angles (3,)) of each tracker, then the head."""
        at = to_unity_points(self.places(world, np.asarray(root, dtype=float))) * self.scale
        euler = unity_euler(to_unity_quats(world))
        out = [(f"/tracking/trackers/{n}", at[j], euler[j]) for n, _, j in self.slots]
        if self.head is not None:
            out.append(("/tracking/trackers/head", at[self.head], euler[self.head]))
        return out

    def encode(self, world: np.ndarray, root: np.ndarray) -> bytes:
        bundle = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        for stem, p, e in self.poses(world, root):
            for suffix, v in (("position", p), ("rotation", e)):
                m = osc_message_builder.OscMessageBuilder(f"{stem}/{suffix}")
                for x in v:
                    m.add_arg(float(x), "f")
                bundle.add_content(m.build())
        self.frames += 1
        return bundle.build().dgram


class VrchatSink(Sink):
    """The stream's VRChat output: one performer's body (the one followed, else the first) as OSC trackers
    to ``host:port``; send errors are counted, never raised."""

    def __init__(self, host: str, port: int = VRCHAT_PORT, trackers: Sequence[str] = DEFAULT_TRACKERS,
                 height: float | None = None, follows: list[str] | None = None) -> None:
        self.addr = (host, port)
        self.trackers = expand(trackers)
        self.height = height
        self.follows = follows
        self.encoder: VrchatEncoder | None = None
        self.performer = 0
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = self.errors = 0

    def on_layout(self, layout) -> None:
        from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS

        self.performer = (layout.roster.ids[0] if not self.follows else layout.roster.id_of(self.follows[0]) or 0)
        body = layout.body_of(self.performer)
        if body is not None and body.offsets is not None:
            offsets, tall = np.asarray(body.offsets, dtype=float), body.height
        elif list(layout.names) == list(ANDY15_NAMES):
            offsets, tall = np.asarray(ANDY15_OFFSETS, dtype=float), 1.75
        else:
            offsets, tall = np.zeros((len(layout.names), 3)), 1.75
            log.warning("VRChat: the server states no body; trackers sit at the root")
        scale = (self.height / tall) if self.height and tall else 1.0
        self.encoder = VrchatEncoder(layout.names, layout.parents, offsets, self.trackers, scale)

    def on_frame(self, f) -> None:
        if self.encoder is None or f.performer != self.performer:
            return
        try:
            self.sock.sendto(self.encoder.encode(f.world, f.root), self.addr)
            self.sent += 1
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                log.warning("VRChat: cannot send to %s:%d (%s); counting and going on", *self.addr, exc)

    async def close(self) -> None:
        log.info("VRChat: %d bundles sent to %s:%d, %d send errors", self.sent, *self.addr, self.errors)
        self.sock.close()
