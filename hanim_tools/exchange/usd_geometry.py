"""Geometry that is not a face mesh, for the USD writer: lines, points, and what sits under a Site.

USD skins any point-based prim, so an IndexedLineSet becomes a linear ``UsdGeom.BasisCurves``
(one curve per polyline of its coordIndex) and a PointSet a ``UsdGeom.Points``, bound to their
joint like the meshes. A Site's children (markers, coordinate axes), and kept segment content (an LOD's
finest level, a Switch's choice, a group too shared to expand) are flattened through their Transforms and
Groups into meshes placed in the segment's frame. Whatever is left (Text, other
node types) is named by kind, for one warning each.
"""

from __future__ import annotations

import logging

import numpy as np

from hanim_tools import scene
from hanim_tools.humanoid.content import node_matrix
from hanim_tools.humanoid.model import Appearance, Humanoid, Joint, Mesh, Site, transform_matrix
from hanim_tools.humanoid.primitives import PRIMITIVES, tessellate

__all__ = ["polylines", "site_meshes", "kept_geometry", "subtree_meshes", "mesh_normals", "skin_binding"]

log = logging.getLogger("hanim_tools.exchange.usd_writer")  # its warnings are the writer's

_GROUPS = ("Group", "Transform")


def polylines(coord_index, least: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The vertex counts and the point order of a -1 separated coordIndex's runs of ``least`` points or
    more (2: an IndexedLineSet's polylines; 3: an IndexedFaceSet's faces, degenerate ones dropped)."""
    idx = np.asarray(coord_index if coord_index is not None else [], dtype=np.int64)
    if idx.size == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int64)
    if idx[-1] != -1:
        idx = np.append(idx, -1)
    ends = np.flatnonzero(idx == -1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    counts = ends - starts
    keep = counts >= least
    order = idx[idx != -1]
    if not keep.all():
        order = order[np.repeat(keep, counts)]
        counts = counts[keep]
    return counts.astype(np.int32), order


def _shape_mesh(node: scene.Node, M: np.ndarray) -> Mesh | str:
    """A Shape as a Mesh under ``M``, or the kind of what it holds when it cannot be one."""
    geom = node.get("geometry")
    if not isinstance(geom, scene.Node):
        return ""
    if geom.type in PRIMITIVES:
        points, index = tessellate(geom)
        kind = "IndexedFaceSet"
    elif geom.type in ("IndexedFaceSet", "IndexedLineSet", "PointSet", "LineSet"):
        coord = geom.get("coord")
        pts = coord.get("point") if isinstance(coord, scene.Node) else None
        if pts is None:
            return ""
        points = np.asarray(pts, dtype=float).reshape(-1, 3)
        kind = geom.type
        if kind == "LineSet":  # its polylines by vertexCount: as the IndexedLineSet they stand for
            given = geom.get("vertexCount")
            counts = np.asarray(given if given is not None else [], dtype=np.int64).reshape(-1)
            if np.any(counts < 0) or counts.sum() > len(points):  # (a count of 2^31-1 was a list of 2^31 ints)
                return "LineSet"
            runs, at = [], 0
            for c in counts.tolist():
                runs += [*range(at, at + c), -1]
                at += c
            index, kind = np.asarray(runs, dtype=np.int64), "IndexedLineSet"
        else:
            given = geom.get("coordIndex")
            index = np.asarray(given if given is not None else [], dtype=np.int64)
    else:
        return geom.type
    fields = {"solid": bool(geom.get("solid", True)), "ccw": bool(geom.get("ccw", True))}
    app = node.get("appearance")
    return Mesh(kind, points @ M[:3, :3].T + M[:3, 3], index, fields, name=geom.def_name,
                appearance=Appearance(app) if isinstance(app, scene.Node) else None)


def subtree_meshes(nodes, M0: np.ndarray, where: str = "") -> tuple[list[Mesh], list[str]]:
    """The geometry of scene subtrees as meshes under ``M0``, through Transforms and Groups, an LOD's
    finest level (its first) and a Switch's chosen child; and the kinds held that are no geometry USD takes
    (``where`` added to each). At most 100,000 nodes are visited."""
    meshes: list[Mesh] = []
    left: list[str] = []
    stack = [(c, M0) for c in reversed(list(nodes)) if isinstance(c, scene.Node)]  # in the file's order
    seen = 0
    while stack and seen < 100_000:
        node, M = stack.pop()
        seen += 1
        if node.type in _GROUPS:
            if node.type == "Transform":
                M = M @ node_matrix(node)
            stack.extend((c, M) for c in reversed(node.get("children") or []) if isinstance(c, scene.Node))
        elif node.type == "LOD":  # the finest level: a humanoid in LODs (marvin's 36) kept its geometry there
            levels = [c for c in (node.get("level") or node.get("children") or []) if isinstance(c, scene.Node)]
            if levels:
                stack.append((levels[0], M))
        elif node.type == "Switch":
            kids = [c for c in (node.get("choice") or node.get("children") or []) if isinstance(c, scene.Node)]
            which = node.get("whichChoice", -1)
            if isinstance(which, (int, float)) and 0 <= int(which) < len(kids):
                stack.append((kids[int(which)], M))
        elif node.type == "Shape":
            got = _shape_mesh(node, M)
            if isinstance(got, Mesh):
                meshes.append(got)
            elif got:
                left.append(f"{got}{where}")
        else:
            left.append(f"{node.type}{where}")
    return meshes, left


def site_meshes(site: Site) -> tuple[list[Mesh], list[str]]:
    """The geometry under a Site, in its segment's frame; and the kinds it holds that are not geometry
    USD takes (each once per occurrence)."""
    M0 = transform_matrix(site.translation, site.rotation, (1, 1, 1), (0, 0, 1, 0), (0, 0, 0))
    return subtree_meshes(site.children, M0, " under a Site")


def kept_geometry(kept) -> list[Mesh]:
    """The meshes of a kept segment child in its segment's frame: a Shape of line or point geometry (an X3D
    LineSet, which the rebase keeps as it is), or a grouping node's (an LOD's finest level, a Switch's
    choice, a Transform's children); empty when it holds no geometry USD takes."""
    if kept.node.type == "Shape":
        got = _shape_mesh(kept.node, kept.matrix)
        return [got] if isinstance(got, Mesh) else []
    if kept.node.type in (*_GROUPS, "LOD", "Switch", "Billboard", "Collision", "Anchor"):
        node = kept.node
        if node.type in ("Billboard", "Collision", "Anchor"):  # their children, placed as they are
            return subtree_meshes(node.get("children") or [], kept.matrix)[0]
        return subtree_meshes([node], kept.matrix)[0]
    return []


def mesh_normals(mesh, m: Mesh, counts: np.ndarray, UsdGeom, Vt) -> None:
    """The X3D normals of ``m`` on the USD mesh, with the interpolation their index and normalPerVertex give."""
    normals = np.asarray(m.normals, dtype=np.float32)
    per_vertex = bool(m.fields.get("normalPerVertex", True))
    nidx = m.fields.get("normalIndex")
    if per_vertex:
        if nidx is not None and len(nidx):
            idx = np.asarray(nidx, dtype=np.int64)
            idx = idx[idx != -1]
            if len(idx) != counts.sum():
                log.warning("normalIndex does not match the faces; normals not written")
                return
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals[idx]))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
        elif len(normals) == len(m.points):
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    else:
        idx = np.asarray(nidx, dtype=np.int64) if nidx is not None and len(nidx) else np.arange(len(counts))
        idx = idx[idx != -1]
        if len(idx) == len(counts):
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals[idx]))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.uniform)


def skin_binding(h: Humanoid, joints: list[Joint], index: dict[int, int], define_mesh, UsdSkel, Gf, Vt) -> None:
    """Per-vertex joint influences of the skin, padded to the largest influence count."""
    n = len(h.skin.points)
    influences: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for j in joints:
        if j.skin_index is None:
            continue
        for v, w in zip(j.skin_index.tolist(), j.skin_weight.tolist()):
            if 0 <= v < n and w > 0:
                influences[v].append((index[id(j)], w))
    size = max(1, max((len(i) for i in influences), default=1))
    ji = np.zeros((n, size), dtype=np.int32)
    jw = np.zeros((n, size), dtype=np.float32)
    for v, inf in enumerate(influences):
        if not inf:
            jw[v, 0] = 1.0  # an unweighted vertex follows the root
            continue
        total = sum(w for _, w in inf)
        for k, (jj, w) in enumerate(sorted(inf, key=lambda p: -p[1])):
            ji[v, k] = jj
            jw[v, k] = w / total
    for k, m in enumerate(h.skin.meshes):
        mesh, order = define_mesh(f"skin_{k}", m, h.skin.points)
        if mesh is None:
            continue
        mi, mw = (ji, jw) if order is None else (ji[order], jw[order])  # curves list their points in order
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateJointIndicesPrimvar(False, size).Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(mi).reshape(-1)))
        binding.CreateJointWeightsPrimvar(False, size).Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(mw).reshape(-1)))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
