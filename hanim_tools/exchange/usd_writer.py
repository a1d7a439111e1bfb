"""USD writer: the humanoid as a UsdSkel character (usd-core's ``pxr``, imported lazily).

Layout of the stage (``upAxis = "Y"``, ``metersPerUnit = 1``, the SkelRoot
as default prim)::

    /<name>                 SkelRoot, bound to the Skeleton (skel:skeleton)
      Skeleton              joints = joint paths in hierarchy order
                            ("HumanoidRoot", "HumanoidRoot/l_hip", ...), jointNames as
                            authored, restTransforms (each joint's frame in its
                            parent's: the nested translations), bindTransforms (the
                            world matrices of the rest pose), skel:animationSource
      Animation             SkelAnimation: the rest pose, a --pose, or a motion
      Geometry/<segment>    one Mesh per segment shape, rigidly skinned: constant
                            primvars:skel:jointIndices [j] and jointWeights [1]
                            (element size 1), geomBindTransform identity (the points
                            are in the skeleton's space at the bind pose)
      Geometry/skin_<k>     the skin of a skinned humanoid: per-vertex jointIndices
                            and jointWeights, element size = the most influences
      Materials/<name>      UsdPreviewSurface from each source Material

UsdSkel joints are rigid frames, so each joint's frame sits at its world
connection point whatever the X3D layout; the skinned result is the same.
"""

from __future__ import annotations

import io
import logging
import os
import re
import shutil
import tempfile
from types import SimpleNamespace
from typing import Any

import numpy as np

from hanim_tools import quat, scene
from hanim_tools.errors import HanimError
from hanim_tools.exchange.appearance import material_values
from hanim_tools.exchange.usd_crate import QUATF, VEC3F, CrateError, splice_samples
from hanim_tools.exchange.usd_geometry import kept_geometry, mesh_normals, polylines, site_meshes, skin_binding
from hanim_tools.humanoid.content import FACE_SETS
from hanim_tools.humanoid.model import Humanoid, Joint, Mesh, transform_matrix
from hanim_tools.humanoid.primitives import kept_mesh

__all__ = ["to_usd", "write_usd", "joint_paths", "validate_stage", "stage_from_humanoid"]

log = logging.getLogger(__name__)
_BAD = re.compile(r"[^A-Za-z0-9_]")


def _ident(name: str) -> str:
    s = _BAD.sub("_", name) or "_"
    return "_" + s if s[0].isdigit() else s


def joint_paths(h: Humanoid) -> list[str]:
    """Skeleton joint paths in hierarchy order (parents before children)."""
    out: list[str] = []
    paths: dict[int, str] = {}
    for j in h.root.walk():
        p = _ident(j.name) if j.parent is None else f"{paths[id(j.parent)]}/{_ident(j.name)}"
        paths[id(j)] = p
        out.append(p)
    return out


def _faces(m: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """faceVertexCounts and faceVertexIndices from a -1 separated coordIndex (faces of fewer than 3
    vertices dropped)."""
    counts, order = polylines(m.coord_index, 3)
    return counts, order.astype(np.int32)


QUIET = ("WorldInfo", "NavigationInfo")  # nodes outside the humanoid that draw nothing
_BLOCK = 4096  # frames of a motion made into USD values at a time


def scene_losses(h: Humanoid) -> dict[str, list[int]]:
    """What of the scene around the humanoid USD does not carry: kind -> source lines."""
    left: dict[str, list[int]] = {}
    for n in h.scene_before + h.scene_after:
        left.setdefault(f"{n.type} outside the humanoid", []).append(n.line)
    if h.scene_holder is not None:  # the humanoid is written at the root; the rest of its holder is not
        left.setdefault(f"{h.scene_holder.type} around the humanoid (its transform and other content)",
                        []).append(h.scene_holder.line)
    return left


def _rest_matrices(h: Humanoid) -> dict:
    """Each joint's world matrix in the rest pose (no joint turned)."""
    return h.world_matrices(rotations={j.name: (0.0, 0.0, 1.0, 0.0) for j in h.root.walk()})


def _joint_places(h: Humanoid, mats: dict) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's place in the rest pose (J, 3), in skeleton order: in the world, and in its parent's
    frame (the translation UsdSkel gives it); ``mats`` from :func:`_rest_matrices`."""
    joints = list(h.root.walk())
    index = {id(j): i for i, j in enumerate(joints)}
    # Rounded like the X3D writer's numbers, so the file shows 0.92 rather than 0.9199999999999999.
    world_pos = np.round(np.array([(mats[j.name] @ np.append(j.center, 1.0))[:3] for j in joints]), 12)
    parent_pos = np.array([world_pos[index[id(j.parent)]] if j.parent is not None else np.zeros(3) for j in joints])
    return world_pos, np.round(world_pos - parent_pos, 12) + 0.0


def stage_from_humanoid(h: Humanoid, *, pose: dict[str, Any] | None = None,
                        motion: tuple | None = None, fps: float = 100.0, samples: bool = True):
    """Build the in-memory ``Usd.Stage`` of a (rebased) humanoid.

    ``pose`` maps joint names to SFRotation (x, y, z, angle) for a posed
    SkelAnimation; ``motion`` is (times in s (T,), joint-local quaternions
    (T, J, 4) w, x, y, z in skeleton order[, the root joint's translation (T, 3) or None]) for a
    recorded one. Without ``samples`` the motion's attributes get two placeholder samples each, for
    :mod:`.usd_crate` to replace in the saved file.
    """
    b = _StageBuilder(h)
    trans_attr, rot_attr = b.skeleton()
    if motion is not None:
        b.motion(trans_attr, rot_attr, motion, fps, samples)
    else:
        b.pose(rot_attr, pose or {})
    b.bind()
    b.segments()
    if h.skin is not None:
        px = b.px
        skin_binding(h, b.joints, b.index, b.define_mesh, px.UsdSkel, px.Gf, px.Vt)
    b.report()
    return b.stage


class _StageBuilder:
    """One humanoid's USD stage as it is built: the SkelRoot, its skeleton and animation, the geometry
    bound to the joints, the materials, and what USD could not carry (said once at the end)."""

    def __init__(self, h: Humanoid) -> None:
        # usd-core (pxr) takes 0.13 s to import (AMD EPYC, warm cache): only what writes USD pays for it.
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

        self.px = SimpleNamespace(Gf=Gf, Sdf=Sdf, Usd=Usd, UsdGeom=UsdGeom, UsdShade=UsdShade, UsdSkel=UsdSkel,
                                  Vt=Vt)
        self.h = h
        self.stage = stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        self.root_path = Sdf.Path("/" + _ident(h.name))
        self.root = UsdSkel.Root.Define(stage, self.root_path)
        stage.SetDefaultPrim(self.root.GetPrim())
        if h.translation.any() or h.rotation[3] != 0 or tuple(h.scale) != (1.0, 1.0, 1.0):
            M = transform_matrix(h.translation, h.rotation, h.scale, h.scale_orientation, h.center)
            self.root.AddTransformOp().Set(Gf.Matrix4d(M.T.tolist()))
        self.joints = list(h.root.walk())
        self.paths = joint_paths(h)
        self.index = {id(j): i for i, j in enumerate(self.joints)}
        self.mats = _rest_matrices(h)
        self.world_pos, self.local = _joint_places(h, self.mats)
        self.materials: dict[int, Any] = {}
        self.used_names: set[str] = set()
        self.textures: dict[str, list[str]] = {}  # texture kind and url -> the appearances that use it
        self.left_out = scene_losses(h)  # what USD cannot carry, by kind, with source lines
        self._width: float | None = None
        self.geom_scope = None

    def _translate(self, v):
        m = self.px.Gf.Matrix4d(1.0)
        m.SetTranslateOnly(self.px.Gf.Vec3d(*map(float, v)))
        return m

    def skeleton(self):
        """The Skeleton (rest and bind transforms) and the Animation's prim; its translations and rotations
        attributes."""
        px, joints = self.px, self.joints
        Vt = px.Vt
        self.skel = skel = px.UsdSkel.Skeleton.Define(self.stage, self.root_path.AppendChild("Skeleton"))
        skel.CreateJointsAttr(Vt.TokenArray(self.paths))
        skel.CreateJointNamesAttr(Vt.TokenArray([j.name for j in joints]))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([self._translate(v) for v in self.local]))
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([self._translate(v) for v in self.world_pos]))
        self.anim = anim = px.UsdSkel.Animation.Define(self.stage, self.root_path.AppendChild("Animation"))
        anim.CreateJointsAttr(Vt.TokenArray(self.paths))
        trans_attr = anim.CreateTranslationsAttr(Vt.Vec3fArray.FromNumpy(self.local.astype(np.float32)))
        anim.CreateScalesAttr(Vt.Vec3hArray([px.Gf.Vec3h(1, 1, 1)] * len(joints)))
        return trans_attr, anim.CreateRotationsAttr()

    def motion(self, trans_attr, rot_attr, motion: tuple, fps: float, samples: bool) -> None:
        """A recorded motion's samples (or, without ``samples``, two placeholders of each attribute)."""
        Vt, stage, joints, local = self.px.Vt, self.stage, self.joints, self.local
        times, qs = motion[:2]
        place = motion[2] if len(motion) > 2 else None
        qs = np.asarray(qs)
        if qs.shape[1:] != (len(joints), 4):
            raise HanimError(f"a motion must have {len(joints)} joints per frame, got {qs.shape[1:]}")
        stage.SetTimeCodesPerSecond(fps)
        stage.SetStartTimeCode(float(times[0] * fps))
        stage.SetEndTimeCode(float(times[-1] * fps))
        if not samples:  # placeholders, of the attributes' types, at the first two time codes
            for code in (float(times[0] * fps), float(times[0] * fps) + 1.0):
                rot_attr.Set(Vt.QuatfArray([self.px.Gf.Quatf(1.0)] * len(joints)), code)
                if place is not None:
                    trans_attr.Set(Vt.Vec3fArray.FromNumpy(local.astype(np.float32)), code)
            return
        # Vt takes the (x, y, z, w) rows of a block straight from numpy (usd-core's own copy of each sample
        # is what stays).
        codes = iter(np.asarray(times, dtype=float) * fps)
        for rot in rotation_blocks(qs):
            for q in rot:
                rot_attr.Set(Vt.QuatfArray.FromNumpy(q), float(next(codes)))
        if place is not None:
            codes = iter(np.asarray(times, dtype=float) * fps)
            for moved in translation_blocks(np.asarray(place), local):
                for v in moved:
                    trans_attr.Set(Vt.Vec3fArray.FromNumpy(v), float(next(codes)))

    def pose(self, rot_attr, pose: dict) -> None:
        """The rest pose, or ``pose`` (joint name -> SFRotation), as the animation's one sample."""
        unknown = set(pose) - {j.name for j in self.joints}
        if unknown:
            raise HanimError(f"the pose names joints the humanoid does not have: {', '.join(sorted(unknown))}")
        rots = []
        for j in self.joints:
            r = pose.get(j.name, j.rotation)
            q = quat.from_axis_angle(np.asarray(r[:3], dtype=float), float(r[3]))
            rots.append(self.px.Gf.Quatf(*map(float, q)))
        rot_attr.Set(self.px.Vt.QuatfArray(rots))

    def bind(self) -> None:
        UsdSkel = self.px.UsdSkel
        UsdSkel.BindingAPI.Apply(self.skel.GetPrim()).CreateAnimationSourceRel().SetTargets([self.anim.GetPath()])
        UsdSkel.BindingAPI.Apply(self.root.GetPrim()).CreateSkeletonRel().SetTargets([self.skel.GetPath()])
        self.geom_scope = self.px.UsdGeom.Scope.Define(self.stage, self.root_path.AppendChild("Geometry"))
        self.mat_scope_path = self.root_path.AppendChild("Materials")

    @staticmethod
    def _name_of(node) -> str:
        return node.def_name or f"line {node.line}"

    def _unique(self, name: str) -> str:
        base, k, n = _ident(name), 2, _ident(name)
        while n in self.used_names:
            n = f"{base}_{k}"
            k += 1
        self.used_names.add(n)
        return n

    def material_for(self, m: Mesh, hint: str):
        """The UsdPreviewSurface material of a mesh's appearance (one per appearance), or None."""
        if m.appearance is None:
            return None
        key = id(m.appearance.node)
        if key in self.materials:
            return self.materials[key]
        px = self.px
        values = material_values(m.appearance.node)
        tex = m.appearance.node.get("texture")
        if isinstance(tex, scene.Node):
            url = tex.get("url")
            url = url[0] if isinstance(url, list) and url else url if isinstance(url, str) else ""
            self.textures.setdefault(f"{tex.type}{f' {url}' if url else ''}", []).append(
                self._name_of(m.appearance.node))
        if not self.materials:
            px.UsdGeom.Scope.Define(self.stage, self.mat_scope_path)
        material = m.appearance.node.get("material")
        name = self._unique(m.appearance.node.def_name or (material.def_name if isinstance(material, scene.Node)
                                                           and material.def_name else f"{hint}_material"))
        mat = px.UsdShade.Material.Define(self.stage, self.mat_scope_path.AppendChild(name))
        shader = px.UsdShade.Shader.Define(self.stage, mat.GetPath().AppendChild("PreviewSurface"))
        shader.CreateIdAttr("UsdPreviewSurface")
        for key_, value in values.items():
            if key_ == "useSpecularWorkflow":
                shader.CreateInput(key_, px.Sdf.ValueTypeNames.Int).Set(int(value))
            elif isinstance(value, tuple):
                shader.CreateInput(key_, px.Sdf.ValueTypeNames.Color3f).Set(px.Gf.Vec3f(*map(float, value)))
            else:
                shader.CreateInput(key_, px.Sdf.ValueTypeNames.Float).Set(float(value))
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        self.materials[key] = mat
        return mat

    def width(self) -> float:
        """A line's or a point's width: a two-hundredth of the humanoid's size."""
        if self._width is None:
            pts = [m.points for j in self.joints if j.segment is not None for m in j.segment.meshes]
            pts = np.concatenate(pts) if pts else np.zeros((1, 3))
            self._width = max(float(np.ptp(pts, axis=0).max()) / 200.0, 1e-4)
        return self._width

    def define_mesh(self, name: str, m: Mesh, points: np.ndarray):
        """The prim of a mesh (IndexedFaceSet), curves (IndexedLineSet) or points (PointSet), or None;
        and the source points' order in it (None: as they are)."""
        px, stage = self.px, self.stage
        UsdGeom, Vt = px.UsdGeom, px.Vt
        path = self.geom_scope.GetPath().AppendChild(self._unique(name))
        order = None
        if m.kind == "IndexedLineSet":
            counts, order = polylines(m.coord_index)
            if not len(counts):
                return None, None
            prim = UsdGeom.BasisCurves.Define(stage, path)
            prim.CreateTypeAttr(UsdGeom.Tokens.linear)
            prim.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
            points = points[order]
        elif m.kind == "PointSet":
            prim = UsdGeom.Points.Define(stage, path)
        elif m.kind == "IndexedFaceSet" or m.kind in FACE_SETS:  # triangle and quad sets: their faces
            prim = UsdGeom.Mesh.Define(stage, path)
            counts, verts = _faces(m)
            prim.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
            prim.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(verts))
            prim.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            prim.CreateOrientationAttr(UsdGeom.Tokens.rightHanded if m.fields.get("ccw", True)
                                       else UsdGeom.Tokens.leftHanded)
            prim.CreateDoubleSidedAttr(not bool(m.fields.get("solid", True)))
            if m.normals is not None and len(m.normals):
                mesh_normals(prim, m, counts, UsdGeom, Vt)
        else:
            self.left_out.setdefault(f"{m.kind} geometry", []).append(0)
            return None, None
        if not len(points):
            stage.RemovePrim(path)
            return None, None
        prim.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32)))
        if m.kind in ("IndexedLineSet", "PointSet"):
            prim.CreateWidthsAttr(Vt.FloatArray([self.width()]))
            prim.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        lo, hi = points.min(axis=0), points.max(axis=0)
        prim.CreateExtentAttr(Vt.Vec3fArray([px.Gf.Vec3f(*map(float, lo)), px.Gf.Vec3f(*map(float, hi))]))
        mat = self.material_for(m, name)
        if mat is not None:
            px.UsdShade.MaterialBindingAPI.Apply(prim.GetPrim()).Bind(mat)
        return prim, order

    def _segment_meshes(self, j: Joint) -> list[Mesh]:
        """A segment's meshes: its own, its kept content's, its sites'; what is none noted as left out."""
        meshes = list(j.segment.meshes)
        for kept in j.segment.kept:
            m = kept_mesh(kept)
            got = [m] if m is not None else kept_geometry(kept)
            if not got:
                geom = kept.node.fields.get("geometry") if kept.node.type == "Shape" else None
                what = geom.type if isinstance(geom, scene.Node) else kept.node.type
                self.left_out.setdefault(what, []).append(kept.node.line)
            meshes += got
        for site in j.segment.sites:  # markers under sites, placed in the segment's frame
            got, left = site_meshes(site)
            meshes += got
            for what in left:
                self.left_out.setdefault(what, []).append(0)
        return meshes

    def segments(self) -> None:
        """Every segment's geometry, rigidly bound to its joint."""
        px = self.px
        for j in self.joints:
            if j.segment is None:
                continue
            if j.segment.displacers:
                log.warning("segment %s: its displacers are not written to USD (they would be blend shapes)",
                            j.segment.name)
            M = self.mats[j.name]
            for k, m in enumerate(self._segment_meshes(j)):
                pts = m.points @ M[:3, :3].T + M[:3, 3]
                mesh, _ = self.define_mesh(j.segment.name if k == 0 else f"{j.segment.name}_{k}", m, pts)
                if mesh is None:
                    continue
                binding = px.UsdSkel.BindingAPI.Apply(mesh.GetPrim())
                binding.CreateJointIndicesPrimvar(True, 1).Set(px.Vt.IntArray([self.index[id(j)]]))
                binding.CreateJointWeightsPrimvar(True, 1).Set(px.Vt.FloatArray([1.0]))
                binding.CreateGeomBindTransformAttr(px.Gf.Matrix4d(1.0))

    def report(self) -> None:
        """One line per kind of what USD did not take."""
        h = self.h
        for what, lines in sorted(self.left_out.items()):
            shown = [str(x) for x in lines if x][:5]
            # Nodes that draw nothing (WorldInfo, NavigationInfo) are told with -v and in --report, not each time.
            (log.info if what.split()[0] in QUIET else log.warning)(
                "%s: %d %s not written to USD, which cannot bind it to a joint%s", h.source, len(lines), what,
                f" (lines {', '.join(shown)}{', ...' if len(lines) > 5 else ''})" if shown else "")
        for what, users in sorted(self.textures.items()):
            log.warning("%s: textures are not written to USD: %s on %d appearance(s) (%s%s)", h.source, what,
                        len(users), ", ".join(users[:3]), ", ..." if len(users) > 3 else "")


def validate_stage(stage) -> list[str]:
    """Messages of every validator usd-core registers, run on the stage (empty: valid)."""
    from pxr import UsdValidation  # deferred as above

    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    return [f"{e.GetName()}: {e.GetMessage()}" for e in ctx.Validate(stage)]


def rotation_blocks(qs: np.ndarray):
    """A motion's rotations a block of frames at a time: (n, J, 4) x, y, z, w float32, as USD orders them."""
    for b in range(0, len(qs), _BLOCK):
        yield np.ascontiguousarray(quat.normalize(qs[b:b + _BLOCK])[..., [1, 2, 3, 0]], dtype=np.float32)


def translation_blocks(place: np.ndarray, rest: np.ndarray):
    """Every joint's translation (n, J, 3) float32 a block of frames at a time: each at rest, the root's
    at ``place`` (T, 3)."""
    rest = np.asarray(rest, dtype=np.float32)
    for b in range(0, len(place), _BLOCK):
        moved = np.repeat(rest[None], len(place[b:b + _BLOCK]), axis=0)
        moved[:, 0] = place[b:b + _BLOCK]
        yield moved


def write_usd(h: Humanoid, out, fmt: str = "usda", **kw) -> None:
    """The humanoid as a USD layer into the binary stream ``out``: ``fmt`` 'usda' (text) or 'usdc'
    (crate). Keywords go to :func:`stage_from_humanoid`.

    Usd's own writer needs a file for the crate format, so that one goes through a temporary file.
    A motion in a crate file is streamed into it (:mod:`.usd_crate`; ``out`` must be seekable), so
    usd-core never holds its samples: an hour of motion is 260 MB in usd-core's maps."""
    motion = kw.get("motion")
    stream = fmt != "usda" and motion is not None
    try:
        stage = stage_from_humanoid(h, **kw, samples=not stream)
    except ImportError as exc:  # pragma: no cover - usd-core is a dependency
        raise HanimError(f"USD output needs usd-core (pip install usd-core): {exc}") from exc
    if fmt == "usda":
        out.write(stage.GetRootLayer().ExportToString().encode("utf-8"))
        return
    # A .usd file may hold either encoding; the crate (binary) one is what .usd means by default.
    fd, tmp = tempfile.mkstemp(suffix=".usdc")
    os.close(fd)
    try:
        if not stage.GetRootLayer().Export(tmp):
            raise HanimError(f"usd-core could not write {fmt}")
        if stream:
            times, qs = motion[:2]
            place = motion[2] if len(motion) > 2 else None
            tracks = {QUATF: rotation_blocks(np.asarray(qs))}
            if place is not None:
                tracks[VEC3F] = translation_blocks(np.asarray(place), _joint_places(h, _rest_matrices(h))[1])
            try:
                splice_samples(tmp, out, np.asarray(times, dtype=float) * kw.get("fps", 100.0), tracks)
                return
            except CrateError as exc:  # a crate version this module does not know: usd-core holds them
                log.debug("the motion goes through usd-core's samples: %s", exc)
                stage = stage_from_humanoid(h, **kw)  # held: a layer lives only as long as its stage
                if not stage.GetRootLayer().Export(tmp):
                    raise HanimError(f"usd-core could not write {fmt}") from None
        with open(tmp, "rb") as f:
            shutil.copyfileobj(f, out, 1 << 20)
    finally:
        os.unlink(tmp)


def to_usd(h: Humanoid, fmt: str = "usda", **kw) -> bytes:
    """The humanoid as a USD layer's bytes (:func:`write_usd`)."""
    buf = io.BytesIO()
    write_usd(h, buf, fmt, **kw)
    return buf.getvalue()
