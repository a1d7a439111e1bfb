"""glTF 2.0 out: the humanoid as a skinned mesh with its skeleton, and the clip as one animation.

Nodes: one per joint (its ``translation`` the rebased offset in metres: the humanoid's own scale
and translation applied, :func:`~.skeleton.rig_of`; children as the skeleton nests), then the
mesh's node. The rest is the humanoid's default pose or, with ``rest="tpose"``, the T-pose the
retargeting tools expect (the mesh bound in it); ``names="unity"`` names the joint nodes as Unity's
HumanBodyBones. The mesh has one primitive per segment shape (IndexedFaceSets fanned into
triangles, primitives tessellated), its vertices in the bind pose (the rest pose, humanoid
frame), each rigidly skinned to its joint (``JOINTS_0`` one joint, ``WEIGHTS_0`` 1);
``inverseBindMatrices`` undo each joint's rest place. The animation has one ``rotation``
channel per animated joint (LINEAR, which glTF defines as slerp for rotations), keys reduced to
the ``tolerance``, and a ``translation`` channel for the root when the clip moves it. Materials
are metallic-roughness from each shape's Material (diffuse colour, transparency). X3D and glTF
are both Y-up and right-handed, so only the units are. ``.glb``: one binary file;
``.gltf``: JSON with the buffer as a base64 data URI.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import struct
from collections import Counter

import numpy as np

from hanim_tools import quat
from hanim_tools.exchange.appearance import material_values
from hanim_tools.exchange.usd_geometry import kept_geometry
from hanim_tools.humanoid.content import FACE_SETS
from hanim_tools.humanoid.model import Humanoid, Mesh
from hanim_tools.humanoid.primitives import kept_mesh
from hanim_tools.motion.clip import Clip, keyframes
from hanim_tools.export.skeleton import rig_of, root_track

__all__ = ["to_gltf", "write_gltf"]

log = logging.getLogger(__name__)

_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


class _Buffer:
    """The binary buffer as a list of pieces (each 4-byte aligned), never copied whole while it grows."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, ctype: int, kind: str, target: int | None = None,
            minmax: bool = False) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.parts.append(raw + b"\0" * (-len(raw) % 4))
        self.length += len(self.parts[-1])
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(len(array)), "type": kind}
        if minmax:
            flat = np.asarray(array).reshape(len(array), -1)
            acc["min"] = [float(v) for v in flat.min(axis=0)]
            acc["max"] = [float(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _triangles(m: Mesh) -> np.ndarray:
    """Fan triangulation of an IndexedFaceSet's faces (indices into its points), (F, 3)."""
    out = []
    face: list[int] = []
    ccw = bool(m.fields.get("ccw", True))
    for i in list(np.asarray(m.coord_index).reshape(-1)) + [-1]:
        if i < 0:
            for k in range(1, len(face) - 1):
                out.append((face[0], face[k], face[k + 1]) if ccw else (face[0], face[k + 1], face[k]))
            face = []
        else:
            face.append(int(i))
    return np.array(out, dtype=np.uint32).reshape(-1, 3)


def _material(m: Mesh, cache: dict, materials: list) -> int:
    key = id(m.appearance.node) if m.appearance is not None else None
    if key not in cache:
        values = material_values(m.appearance.node if m.appearance is not None else None)
        r, g, b = values.get("diffuseColor", (0.8, 0.8, 0.8))
        mat = {"pbrMetallicRoughness": {"baseColorFactor": [float(r), float(g), float(b),
                                                             float(values.get("opacity", 1.0))],
                                        "metallicFactor": 0.0,
                                        "roughnessFactor": float(values.get("roughness", 0.8))},
               "doubleSided": not bool(m.fields.get("solid", True))}
        if values.get("opacity", 1.0) < 1.0:
            mat["alphaMode"] = "BLEND"
        materials.append(mat)
        cache[key] = len(materials) - 1
    return cache[key]


def to_gltf(clip: Clip, h: Humanoid, *, binary: bool = True, tolerance: float = 0.0, rest: str = "model",
            names: str = "hanim") -> bytes:
    out = io.BytesIO()
    write_gltf(clip, h, out, binary=binary, tolerance=tolerance, rest=rest, names=names)
    return out.getvalue()


def write_gltf(clip: Clip, h: Humanoid, out, *, binary: bool = True, tolerance: float = 0.0, rest: str = "model",
               names: str = "hanim") -> None:
    """The glTF into a binary stream: the JSON, then the buffer's pieces as they are (a .glb), or the JSON
    with the buffer as a base64 data URI encoded a piece at a time (a .gltf)."""
    rig = rig_of(h, rest=rest, names=names)
    buf = _Buffer()
    nodes = _joint_nodes(rig)
    primitives, materials = _primitives(h, rig, buf)
    J = len(rig.names)
    world = rig.places()
    inverse_bind = np.tile(np.eye(4), (J, 1, 1))  # each joint's rest: at its place, turned as the root is
    r_inv = quat.to_matrix(quat.conjugate(rig.rotation))
    inverse_bind[:, :3, :3] = r_inv
    inverse_bind[:, :3, 3] = -(world @ r_inv.T)
    inverse_bind = inverse_bind.astype(np.float32)
    ibm = buf.add(inverse_bind.transpose(0, 2, 1).reshape(J, 16), _FLOAT, "MAT4")  # column-major
    doc: dict = {"asset": {"version": "2.0", "generator": "hanim-tools"}, "scene": 0}
    scene_nodes = [0]
    if primitives:
        nodes.append({"name": f"{h.name}_mesh", "mesh": 0, "skin": 0})
        scene_nodes.append(len(nodes) - 1)
        doc["meshes"] = [{"name": h.name, "primitives": primitives}]
        doc["materials"] = materials
    doc["skins"] = [{"name": h.name, "joints": list(range(J)), "inverseBindMatrices": ibm, "skeleton": 0}]
    samplers, channels = _animation(clip, h, rig, buf, tolerance)
    if channels:
        doc["animations"] = [{"name": "motion", "samplers": samplers, "channels": channels}]
    doc["nodes"] = nodes
    doc["scenes"] = [{"name": h.name, "nodes": scene_nodes}]
    doc["accessors"] = buf.accessors
    doc["bufferViews"] = buf.views
    _write(doc, buf, out, binary)


def _joint_nodes(rig) -> list[dict]:
    """A node per joint: its name, its offset from its parent, the root's turn, its children."""
    nodes: list[dict] = []
    for k, n in enumerate(rig.names):
        node: dict = {"name": n}
        if np.any(rig.offsets[k]):
            node["translation"] = [float(v) for v in rig.offsets[k]]
        if k == 0 and rig.rotation[0] < 1.0 - 1e-12:
            node["rotation"] = [float(v) for v in rig.rotation[[1, 2, 3, 0]]]
        kids = [c for c, p in enumerate(rig.parents) if p == k]
        if kids:
            node["children"] = kids
        nodes.append(node)
    return nodes


def _primitives(h: Humanoid, rig, buf: _Buffer) -> tuple[list[dict], list[dict]]:
    """Each segment's faces as primitives rigidly weighted to their joint, in the bind pose (metres), and
    their materials; what glTF leaves out is said in one warning."""
    world = rig.places()
    primitives, materials, cache = [], [], {}
    dropped: list[str] = []
    for k, j in enumerate(h.root.walk()):
        if j.segment is None:
            continue
        meshes = [m for m in j.segment.meshes if m.kind == "IndexedFaceSet" or m.kind in FACE_SETS]
        for kept in j.segment.kept:  # primitives tessellated; an LOD's finest level, a Switch's choice
            pm = kept_mesh(kept)
            got = [pm] if pm is not None else [m for m in kept_geometry(kept)
                                               if m.kind == "IndexedFaceSet" or m.kind in FACE_SETS]
            if not got:
                dropped.append(kept.node.type)
            meshes += got
        turn = quat.multiply(rig.rotation, quat.conjugate(rig.rest[k]))  # the segment in the written rest pose
        for m in meshes:
            tris = _triangles(m)
            if not len(tris):
                continue
            used = np.unique(tris)
            remap = np.full(len(m.points), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            pos = (quat.rotate(turn, m.points[used] * rig.scale) + world[k]).astype(np.float32)  # bind pose, metres
            attrs = {"POSITION": buf.add(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
                     "JOINTS_0": buf.add(np.tile(np.array([k, 0, 0, 0], np.uint16), (len(used), 1)), _USHORT,
                                         "VEC4", _ARRAY_BUFFER),
                     "WEIGHTS_0": buf.add(np.tile(np.array([1, 0, 0, 0], np.float32), (len(used), 1)), _FLOAT,
                                          "VEC4", _ARRAY_BUFFER)}
            idx = buf.add(remap[tris].astype(np.uint32).reshape(-1), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
            primitives.append({"attributes": attrs, "indices": idx, "material": _material(m, cache, materials)})
    if dropped:  # told plainly: the humanoid's glTF leaves them out (marvin's glb had no mesh and no word)
        log.warning("glTF: %s left out (no faces glTF takes)%s", ", ".join(f"{n} {k}" for k, n in
                                                                         Counter(dropped).most_common()),
                    "; the file has no mesh" if not primitives else "")
    elif not primitives:
        log.warning("glTF: the humanoid has no faces to write; the file holds its skeleton and motion only")
    return primitives, materials


def _animation(clip: Clip, h: Humanoid, rig, buf: _Buffer, tolerance: float) -> tuple[list[dict], list[dict]]:
    """The samplers and channels of the clip: each turning joint's rotations (keyframes within
    ``tolerance``), and the root's walk."""
    J = len(rig.names)
    samplers, channels = [], []
    every = None  # one time accessor for every channel that keeps every sample (the default, no tolerance)
    for k in sorted(set(clip.turning()) | {k for k in range(J) if np.any(rig.rest[k, 0] < 1.0 - 1e-12)}):
        q = rig.joint_motion(clip, k)
        keep = keyframes(q, clip.times, tolerance)
        if len(keep) == clip.frames:
            if every is None:
                every = buf.add(clip.times.astype(np.float32), _FLOAT, "SCALAR", minmax=True)
            t = every
        else:
            t = buf.add(clip.times[keep].astype(np.float32), _FLOAT, "SCALAR", minmax=True)
        v = buf.add(q[keep][:, [1, 2, 3, 0]].astype(np.float32), _FLOAT, "VEC4")  # glTF: x, y, z, w
        samplers.append({"input": t, "output": v, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": k, "path": "rotation"}})
    track = root_track(clip, h)
    if track is not None:
        if every is None:
            every = buf.add(clip.times.astype(np.float32), _FLOAT, "SCALAR", minmax=True)
        v = buf.add((track + rig.offsets[0]).astype(np.float32), _FLOAT, "VEC3")
        samplers.append({"input": every, "output": v, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "translation"}})
    return samplers, channels


def _write(doc: dict, buf: _Buffer, out, binary: bool) -> None:
    """The document and its buffer: a .glb's chunks, or a .gltf with the buffer as a data URI."""
    if not binary:
        doc["buffers"] = [{"byteLength": buf.length, "uri": "@@hanim-buffer@@"}]
        head, tail = (json.dumps(doc, indent=1) + "\n").encode("utf-8").split(b"@@hanim-buffer@@")
        out.write(head + b"data:application/octet-stream;base64,")
        carry = b""
        for part in buf.parts:  # base64 in pieces of a multiple of 3 bytes
            data = carry + part
            cut = len(data) - len(data) % 3
            out.write(base64.b64encode(data[:cut]))
            carry = data[cut:]
        out.write(base64.b64encode(carry) + tail)
        return
    doc["buffers"] = [{"byteLength": buf.length}]
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    out.write(struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + buf.length))
    out.write(struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", buf.length, 0x004E4942))
    for part in buf.parts:
        out.write(part)
