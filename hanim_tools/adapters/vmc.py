"""VMC out: the pose as the Virtual Motion Capture protocol (OSC over UDP).

The VMC protocol (Performer to Marionette) carries a Unity humanoid's pose: one OSC bundle per
frame with

* ``/VMC/Ext/Root/Pos (s)"root" (f)px py pz (f)qx qy qz qw``: the avatar's root transform: how far
  the performer's root has moved from where it stands in the default pose (walking, crouching,
  jumping), in Unity's frame;
* ``/VMC/Ext/Bone/Pos (s)name (f)px py pz (f)qx qy qz qw`` per bone: the bone's local position
  and local rotation, named by Unity's ``HumanBodyBones`` (:data:`UNITY_BONES` maps H-Anim joints);
* ``/VMC/Ext/OK (i)loaded (i)calibration_state (i)calibration_mode (i)tracking_status``;
* ``/VMC/Ext/T (f)time`` in seconds.

Frames: Unity is left-handed and Y-up with the avatar facing +Z and its right side at +X; X3D is
right-handed, Y-up, facing +Z with the left side at +X. The map is the mirror ``x -> -x``:
a point ``(x, y, z)`` becomes ``(-x, y, z)`` and a rotation (w, x, y, z) becomes (w, x, -y, -z)
(a mirror ``M`` turns a rotation about ``a`` into one about ``-M a`` by the same angle).

Rest pose: VMC receivers (VSeeFace, Warudo, VNyan, VMC4B) apply local rotations to a VRM-style
avatar whose bones have identity rotations in the T-pose. The H-Anim humanoid's rotations are
relative to its own default pose, where the arms may hang down; with ``rest="tpose"`` each arm
chain (the shoulder joint and everything below it) carries the rotation ``R`` that turns the T-pose
arm (along the avatar's side axis) into the model's upper arm, so a segment's orientation relative
to the T-pose is ``V = W ⊗ R`` and a bone's local rotation is ``inverse(V_parent) ⊗ V`` (its parent
being the nearest joint that is itself a Unity bone). Quaternions are (w, x, y, z), Hamilton, active.
"""

from __future__ import annotations

import logging
import socket
from typing import Mapping, Sequence

import numpy as np
from pythonosc import osc_bundle_builder, osc_message_builder

from hanim_tools import quat
from hanim_tools.skeleton import UNITY_BONES, to_hanim11, tpose_rest
from hanim_tools.stream import Sink

__all__ = ["UNITY_BONES", "VmcEncoder", "VmcSender", "VmcSink", "joint_places", "to_unity_points", "to_unity_quats"]

log = logging.getLogger(__name__)



def to_unity_points(p: np.ndarray) -> np.ndarray:
    """(..., 3) X3D points as Unity points: the mirror x -> -x."""
    out = np.array(p, dtype=float, copy=True)
    out[..., 0] *= -1.0
    return out


def to_unity_quats(q: np.ndarray) -> np.ndarray:
    """(..., 4) X3D rotations (w, x, y, z) as Unity rotations (w, x, y, z) under the mirror x -> -x."""
    out = np.array(q, dtype=float, copy=True)
    out[..., 2:] *= -1.0
    return out


def joint_places(h) -> dict[str, np.ndarray]:
    """Each joint's place (3,) in a :class:`~hanim_tools.humanoid.model.Humanoid`'s default pose, humanoid frame."""
    mats = h.world_matrices()
    return {j.name: mats[j.name][:3, :3] @ j.center + mats[j.name][:3, 3] for j in h.root.walk()}


class VmcEncoder:
    """A stream skeleton's frames as VMC bundles (sans-I/O: world orientations in, bytes out).

    ``names``/``parents``: the skeleton the server's welcome names (parents first).
    ``places``: each joint's place in the default pose (metres, humanoid frame, X3D axes), from
    the humanoid being shown (:func:`joint_places`); without it bone positions are zero and no
    rest correction is made. ``rest``: ``"tpose"`` (VRM-style receivers) or ``"model"`` (the H-Anim
    default pose is the rest, rotations sent as they are).
    """

    def __init__(self, names: Sequence[str], parents: Sequence[int],
                 places: Mapping[str, np.ndarray] | None = None, rest: str = "tpose") -> None:
        if rest not in ("tpose", "model"):
            raise ValueError(f"rest must be tpose or model, got {rest!r}")
        self.names = [to_hanim11(n) for n in names]
        self.parents = list(parents)
        n = len(self.names)
        at = np.zeros((n, 3))
        if places:
            known = {to_hanim11(k): np.asarray(v, dtype=float) for k, v in places.items()}
            at = np.array([known.get(name, np.zeros(3)) for name in self.names])
        self.rest = tpose_rest(self.names, self.parents, at) if rest == "tpose" and places else \
            np.tile(quat.identity(), (n, 1))
        self.bones: list[tuple[int, str, int]] = []  # (joint, Unity bone, mapped parent joint or -1)
        mapped: list[int] = []
        for k, name in enumerate(self.names):
            bone = UNITY_BONES.get(name)
            if bone is None:
                continue
            p = self.parents[k]
            while p >= 0 and UNITY_BONES.get(self.names[p]) is None:
                p = self.parents[p]
            self.bones.append((k, bone, p))
            mapped.append(k)
        self._k = np.array([b[0] for b in self.bones], dtype=int)
        self._p = np.array([b[2] for b in self.bones], dtype=int)
        # Each bone's rest position relative to its Unity parent, in the parent's T-pose frame.
        chain = at
        pos = np.zeros((len(self.bones), 3))
        for i, (k, _, p) in enumerate(self.bones):
            if p < 0:
                pos[i] = chain[k]
            else:
                pos[i] = quat.rotate(quat.conjugate(self.rest[p]), chain[k] - chain[p])
        self.positions = to_unity_points(pos)
        self.frames = 0

    def local_rotations(self, world: np.ndarray) -> np.ndarray:
        """(B, 4) each bone's local rotation in Unity's frame (w, x, y, z), bones in :attr:`bones` order."""
        v = quat.multiply(np.asarray(world, dtype=float), self.rest)
        vk = v[self._k]
        vp = np.where((self._p >= 0)[:, None], v[np.maximum(self._p, 0)], quat.identity())
        return to_unity_quats(quat.canonical(quat.multiply(quat.conjugate(vp), vk)))

    def encode(self, world: np.ndarray, time_s: float, calibrated: bool = True, moved=(0.0, 0.0, 0.0)) -> bytes:
        """One frame's bundle: Root/Pos (``moved``: the root's displacement from its rest place, metres,
        X3D frame), a Bone/Pos per bone (parents first), OK, T."""
        rot = self.local_rotations(world)
        bundle = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        mx, my, mz = to_unity_points(np.asarray(moved, dtype=float))
        bundle.add_content(_message("/VMC/Ext/Root/Pos", ["root"], (mx, my, mz, 0.0, 0.0, 0.0, 1.0)))
        for i, (_, bone, _) in enumerate(self.bones):
            w, x, y, z = rot[i]
            px, py, pz = self.positions[i]
            bundle.add_content(_message("/VMC/Ext/Bone/Pos", [bone], (px, py, pz, x, y, z, w)))
        ok = osc_message_builder.OscMessageBuilder("/VMC/Ext/OK")
        # loaded; calibration state 3 = calibrated, 0 = not; mode 0 = normal; tracking 1 = tracking
        for v in (1, 3 if calibrated else 0, 0, 1):
            ok.add_arg(v, "i")
        bundle.add_content(ok.build())
        bundle.add_content(_message("/VMC/Ext/T", [], (time_s,)))
        self.frames += 1
        return bundle.build().dgram


def _message(address: str, strings: list[str], floats) -> object:
    m = osc_message_builder.OscMessageBuilder(address)
    for s in strings:
        m.add_arg(s, "s")
    for f in floats:
        m.add_arg(float(f), "f")
    return m.build()


class VmcSender:
    """Sends each frame's bundle to a VMC receiver over UDP; send errors are counted, never raised."""

    def __init__(self, host: str, port: int, encoder: VmcEncoder) -> None:
        self.encoder = encoder
        self.addr = (host, port)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.errors = 0
        self._t0: int | None = None

    def send(self, world: np.ndarray, timestamp_us: int, calibrated: bool = True, moved=(0.0, 0.0, 0.0)) -> None:
        """Send one frame; ``/VMC/Ext/T`` counts seconds from the first frame sent (float32 keeps ms over hours)."""
        if self._t0 is None:
            self._t0 = timestamp_us
        data = self.encoder.encode(world, (timestamp_us - self._t0) / 1e6, calibrated, moved)
        try:
            self.sock.sendto(data, self.addr)
            self.sent += 1
        except OSError as exc:  # no receiver yet, a full buffer: the next frame tries again
            self.errors += 1
            if self.errors == 1:
                log.warning("VMC: cannot send to %s:%d (%s); counting and going on", *self.addr, exc)

    def close(self) -> None:
        self.sock.close()


class VmcSink(Sink):
    """The stream's VMC output: one performer's pose (the one followed, else the first) to a receiver.
    The encoder is made anew whenever the layout changes; ``places`` are the humanoid's joint
    positions (:func:`joint_places`) that give the bones' positions."""

    def __init__(self, host: str, port: int, places: Mapping[str, np.ndarray], rest: str = "tpose",
                 follows: list[str] | None = None) -> None:
        self.addr = (host, port)
        self.places = places
        self.rest_pose = rest
        self.follows = follows
        self.sender: VmcSender | None = None
        self.performer = 0
        self.rest = np.zeros(3)

    def on_layout(self, layout) -> None:
        if self.sender is not None:
            self.sender.close()
        self.sender = VmcSender(*self.addr, VmcEncoder(layout.names, layout.parents, self.places, self.rest_pose))
        self.performer = (layout.roster.ids[0] if not self.follows else
                          layout.roster.id_of(self.follows[0]) or 0)  # VMC carries one avatar
        self.rest = np.asarray(layout.rest_root(self.performer), dtype=float)

    def on_frame(self, f) -> None:
        if self.sender is not None and f.performer == self.performer:
            self.sender.send(f.world, f.timestamp_us, f.calibrated, f.root - self.rest)

    async def close(self) -> None:
        if self.sender is not None:
            log.info("VMC: %d bundles sent to %s:%d, %d send errors", self.sender.sent, *self.addr,
                     self.sender.errors)
            self.sender.close()
