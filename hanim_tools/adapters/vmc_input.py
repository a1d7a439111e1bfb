"""VMC in: a performer sent by another app (VSeeFace, XR Animator, Warudo, webcam trackers) over the Virtual
Motion Capture protocol (OSC over UDP), taken as a performer like any other.

What is read (the inverse of :mod:`.vmc`'s output): ``/VMC/Ext/Bone/Pos (s)name (f)px py pz (f)qx qy qz qw``,
each bone's local rotation in Unity's frame relative to a VRM-style T-pose rest, named by Unity's
HumanBodyBones, and ``/VMC/Ext/Root/Pos (s)name (f)px py pz (f)qx qy qz qw``, the avatar's root transform
(its place: how far the performer moved; its rotation: the whole avatar's turn). A bundle is one frame (the
senders send a bundle per frame); bare messages make a frame at ``/VMC/Ext/T``.

Each bone's segment orientation in the T-pose frame is its Unity parent's times its local rotation,
``V_k = V_p ⊗ mirror(L_k)`` (the root transform's rotation above the hips); the humanoid's segment world
orientation is ``W_k = V_k ⊗ R_k⁻¹`` with ``R`` the rotation that turns each T-pose arm chain into the
humanoid's default pose (:func:`hanim_tools.skeleton.tpose_rest`, from the humanoid's joint places), and
each joint's local rotation ``inverse(W_parent) ⊗ W_k``. A bone not sent keeps its last rotation (its rest
at first); a joint that is no Unity bone follows its parent.

Everything arrives from the network: packets that do not parse, messages with wrong types or counts,
unknown bones, non-finite or non-unit quaternions are counted (:class:`VmcStats`) and skipped; more than
:data:`MAX_RATE` datagrams a second are dropped and counted. Quaternions are (w, x, y, z), Hamilton, active.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import time
from dataclasses import dataclass
from struct import error as struct_error
from typing import Mapping, Sequence

import numpy as np
from pythonosc.osc_packet import OscPacket, ParseError

from hanim_tools import quat
from hanim_tools.adapters.vmc import to_unity_points, to_unity_quats
from hanim_tools.errors import HanimError
from hanim_tools.motion.body import local_of
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.limits import SourceFilter
from hanim_tools.mutup.udp import drain, udp_socket
from hanim_tools.skeleton import UNITY_BONES, to_hanim11, tpose_rest

__all__ = ["VmcDecoder", "VmcStats", "VmcInput", "VMC_PORT", "MAX_RATE"]

log = logging.getLogger(__name__)

VMC_PORT = 39539
MAX_RATE = 2000  # datagrams a second taken; more are dropped (a flood)
_BONE_OF = {bone: joint for joint, bone in UNITY_BONES.items()}


@dataclass
class VmcStats:
    datagrams: int = 0
    frames: int = 0
    bad_packets: int = 0  # not OSC
    bad_messages: int = 0  # a VMC address with the wrong arguments
    unknown_bones: int = 0  # a bone the skeleton does not have
    flooded: int = 0  # dropped past MAX_RATE a second
    refused: int = 0  # from an address not allowed


class VmcDecoder:
    """VMC datagrams in, the skeleton's pose out (sans-I/O). ``names``/``parents`` the skeleton (parents
    first), ``places`` each joint's place in its default pose (metres, X3D frame) for the T-pose rest."""

    def __init__(self, names: Sequence[str], parents: Sequence[int], places: Mapping[str, np.ndarray]) -> None:
        self.names = [to_hanim11(n) for n in names]
        self.parents = list(parents)
        n = len(self.names)
        known = {to_hanim11(k): np.asarray(v, dtype=float) for k, v in places.items()}
        at = np.array([known.get(name, np.zeros(3)) for name in self.names])
        self.rest = tpose_rest(self.names, self.parents, at)
        self.index = {name: k for k, name in enumerate(self.names)}
        # each joint's nearest ancestor that is a Unity bone (-1: none)
        self.unity_parent = []
        for k in range(n):
            p = self.parents[k]
            while p >= 0 and self.names[p] not in UNITY_BONES:
                p = self.parents[p]
            self.unity_parent.append(p)
        self.local_unity = np.tile(quat.identity(), (n, 1))  # the last rotation received per bone (Unity frame)
        self.root_turn = quat.identity()
        self.moved = np.zeros(3)
        self.stats = VmcStats()
        self._dirty = False

    def feed(self, data: bytes) -> list[tuple[np.ndarray, np.ndarray]]:
        """One datagram; returns the frames it completed: (segment world orientations (J, 4), the root's
        displacement from its rest place (3,), metres), both X3D frame."""
        self.stats.datagrams += 1
        try:
            packet = OscPacket(data)
        except (ParseError, ValueError, IndexError, TypeError, OverflowError, UnicodeDecodeError, struct_error):
            self.stats.bad_packets += 1
            return []
        bundle = len(data) >= 8 and data[:8] == b"#bundle\x00"
        out = []
        for timed in packet.messages:
            m = timed.message
            if m.address == "/VMC/Ext/T" and not bundle and self._dirty:
                out.append(self._frame())
            else:
                self._message(m.address, m.params)
        if bundle and self._dirty:
            out.append(self._frame())
        return out

    def _message(self, address: str, params: list) -> None:
        if address not in ("/VMC/Ext/Bone/Pos", "/VMC/Ext/Root/Pos"):
            return  # other VMC messages (blend shapes, OK, T, cameras): not the body's
        if len(params) != 8 or not isinstance(params[0], str) or not all(
                type(v) in (int, float) and math.isfinite(v) for v in params[1:]):
            self.stats.bad_messages += 1
            return
        px, py, pz, qx, qy, qz, qw = (float(v) for v in params[1:])
        q = np.array([qw, qx, qy, qz])
        norm = float(np.linalg.norm(q))
        if not 0.5 < norm < 1.5 or max(abs(px), abs(py), abs(pz)) > 1e4:
            self.stats.bad_messages += 1
            return
        q /= norm
        if address == "/VMC/Ext/Root/Pos":
            self.moved = to_unity_points(np.array([px, py, pz]))  # the mirror is its own inverse
            self.root_turn = to_unity_quats(q)
            self._dirty = True
            return
        joint = _BONE_OF.get(params[0])
        k = self.index.get(joint) if joint is not None else None
        if k is None:
            self.stats.unknown_bones += 1
            return
        self.local_unity[k] = q
        self._dirty = True

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.names)
        V = np.empty((n, 4))
        for k in range(n):
            p = self.unity_parent[k]
            base = self.root_turn if p < 0 else V[p]
            if self.names[k] in UNITY_BONES:
                V[k] = quat.multiply(base, to_unity_quats(self.local_unity[k]))
            else:  # no bone: it follows its parent, as in the default pose
                V[k] = quat.multiply(V[self.parents[k]], self.rest[self.parents[k]]) if self.parents[k] >= 0 else base
        W = quat.normalize(quat.multiply(V, quat.conjugate(self.rest)))
        self._dirty = False
        self.stats.frames += 1
        return W, self.moved.copy()

    def local(self, W: np.ndarray) -> np.ndarray:
        """Joint-local rotations (J, 4) of segment world orientations."""
        return local_of(W, self.parents)


class VmcInput:
    """A VMC performer as the source of a server's one performer: OSC on UDP ``port`` from the allowed
    sources, each frame handed to the server with the pose solved (as a replay's or an edge's)."""

    decides_resets = True  # the pose is solved by the sending app: a client's reset is not the server's to take

    def __init__(self, *, bind: str = "0.0.0.0", port: int = VMC_PORT, places: Mapping[str, np.ndarray]) -> None:
        self.bind, self.port = bind, port
        self.places = places
        self.ports: list[int] = []
        self.decoder: VmcDecoder | None = None
        self.sock: socket.socket | None = None
        self._feed = None
        self._sources: SourceFilter | None = None
        self._rest_root = np.zeros(3)
        self._second = (0.0, 0)
        self.seq = 0

    async def start(self, feed) -> None:
        cfg = feed.config
        self._feed = feed
        self._sources = SourceFilter(cfg.sensor_sources)
        self.decoder = VmcDecoder(cfg.names, cfg.parents, self.places)
        spec = feed.performer_specs()[0]
        shape = getattr(spec, "shape", None)
        if shape is not None and shape.offsets is not None:
            self._rest_root = np.asarray(shape.offsets[0], dtype=float)
        try:
            self.sock = udp_socket(self.bind, self.port)
        except OSError as exc:
            raise HanimError(f"cannot listen for VMC on {self.bind}:{self.port}: {exc.strerror or exc}") from exc
        self.port = self.sock.getsockname()[1]
        self.ports = [self.port]
        asyncio.get_running_loop().add_reader(self.sock.fileno(), self._readable)
        log.info("VMC on UDP %s:%d, from %s", self.bind, self.port, ", ".join(self._sources))

    def reset(self, pid: int, kind: str, by: str) -> None:
        log.info("%s reset by %s not taken: the VMC sender solves the pose", kind, by)

    def _readable(self) -> None:
        drain(self.sock, self._datagram)

    def _datagram(self, data: bytes, addr) -> None:
        dec = self.decoder
        if addr[0] not in self._sources:
            dec.stats.refused += 1
            return
        now = time.monotonic()
        start, n = self._second
        if now - start >= 1.0:
            self._second = (now, 1)
        elif n >= MAX_RATE:
            dec.stats.flooded += 1
            return
        else:
            self._second = (start, n + 1)
        for W, moved in dec.feed(data):
            self.seq += 1
            status = np.zeros(len(W), dtype=np.uint8)
            frame = D.encode_frame(self.seq, self.seq, time.time_ns() // 1000, None, status, local=dec.local(W),
                                   root=self._rest_root + moved, calibrated=True)
            self._feed.frames(0, [frame], renumber=True)

    async def close(self) -> None:
        if self.sock is not None:
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None
            s = self.decoder.stats
            log.info("VMC: %d frames from %d datagrams; %d not OSC, %d bad messages, %d unknown bones, %d flooded, "
                     "%d refused", s.frames, s.datagrams, s.bad_packets, s.bad_messages, s.unknown_bones, s.flooded,
                     s.refused)
