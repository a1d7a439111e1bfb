"""The scene graph that both readers produce and the writers and the H-Anim extractor consume.

Nothing here parses or writes text: :class:`Node` (a node with the fields
set in the file), :class:`Proto`, :class:`Route`, :class:`Scene`, and the
field-type table of the built-in nodes (VRML97, ISO/IEC 14772-1 clause 6,
plus the X3D HAnim nodes) that tells a reader what type a field holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "Node",
    "FieldDecl",
    "Proto",
    "Route",
    "Scene",
    "IsLink",
    "field_type",
    "NODE_FIELDS",
    "VALUE_WIDTH",
    "DEFAULT_CONTAINER",
    "walk_nodes",
]

# --------------------------------------------------------------------------
# Built-in node field types (fields and exposedFields only: those are the
# ones that may carry a value inside a node body).

_BBOX = "bboxCenter SFVec3f, bboxSize SFVec3f"
_NODE_SPEC = {
    "Anchor": f"children MFNode, description SFString, parameter MFString, url MFString, {_BBOX}",
    "Appearance": "material SFNode, texture SFNode, textureTransform SFNode",
    "AudioClip": "description SFString, loop SFBool, pitch SFFloat, startTime SFTime, stopTime SFTime, url MFString",
    "Background": "groundAngle MFFloat, groundColor MFColor, backUrl MFString, bottomUrl MFString, frontUrl MFString, leftUrl MFString, rightUrl MFString, topUrl MFString, skyAngle MFFloat, skyColor MFColor",
    "Billboard": f"axisOfRotation SFVec3f, children MFNode, {_BBOX}",
    "Box": "size SFVec3f",
    "Collision": f"children MFNode, collide SFBool, proxy SFNode, {_BBOX}",
    "Color": "color MFColor",
    "ColorInterpolator": "key MFFloat, keyValue MFColor",
    "Cone": "bottomRadius SFFloat, height SFFloat, side SFBool, bottom SFBool",
    "Coordinate": "point MFVec3f",
    "CoordinateInterpolator": "key MFFloat, keyValue MFVec3f",
    "Cylinder": "bottom SFBool, height SFFloat, radius SFFloat, side SFBool, top SFBool",
    "CylinderSensor": "autoOffset SFBool, diskAngle SFFloat, enabled SFBool, maxAngle SFFloat, minAngle SFFloat, offset SFFloat",
    "DirectionalLight": "ambientIntensity SFFloat, color SFColor, direction SFVec3f, intensity SFFloat, on SFBool",
    "ElevationGrid": "color SFNode, normal SFNode, texCoord SFNode, height MFFloat, ccw SFBool, colorPerVertex SFBool, creaseAngle SFFloat, normalPerVertex SFBool, solid SFBool, xDimension SFInt32, xSpacing SFFloat, zDimension SFInt32, zSpacing SFFloat",
    "Extrusion": "beginCap SFBool, ccw SFBool, convex SFBool, creaseAngle SFFloat, crossSection MFVec2f, endCap SFBool, orientation MFRotation, scale MFVec2f, solid SFBool, spine MFVec3f",
    "Fog": "color SFColor, fogType SFString, visibilityRange SFFloat",
    "FontStyle": "family MFString, horizontal SFBool, justify MFString, language SFString, leftToRight SFBool, size SFFloat, spacing SFFloat, style SFString, topToBottom SFBool",
    "Group": f"children MFNode, {_BBOX}",
    "ImageTexture": "url MFString, repeatS SFBool, repeatT SFBool",
    "IndexedFaceSet": "color SFNode, coord SFNode, normal SFNode, texCoord SFNode, ccw SFBool, colorIndex MFInt32, colorPerVertex SFBool, convex SFBool, coordIndex MFInt32, creaseAngle SFFloat, normalIndex MFInt32, normalPerVertex SFBool, solid SFBool, texCoordIndex MFInt32",
    "IndexedLineSet": "color SFNode, coord SFNode, colorIndex MFInt32, colorPerVertex SFBool, coordIndex MFInt32",
    "Inline": f"url MFString, {_BBOX}",
    "LOD": "level MFNode, center SFVec3f, range MFFloat",
    "Material": "ambientIntensity SFFloat, diffuseColor SFColor, emissiveColor SFColor, shininess SFFloat, specularColor SFColor, transparency SFFloat",
    "MovieTexture": "loop SFBool, speed SFFloat, startTime SFTime, stopTime SFTime, url MFString, repeatS SFBool, repeatT SFBool",
    "NavigationInfo": "avatarSize MFFloat, headlight SFBool, speed SFFloat, type MFString, visibilityLimit SFFloat",
    "Normal": "vector MFVec3f",
    "NormalInterpolator": "key MFFloat, keyValue MFVec3f",
    "OrientationInterpolator": "key MFFloat, keyValue MFRotation",
    "PixelTexture": "image SFImage, repeatS SFBool, repeatT SFBool",
    "PlaneSensor": "autoOffset SFBool, enabled SFBool, maxPosition SFVec2f, minPosition SFVec2f, offset SFVec3f",
    "PointLight": "ambientIntensity SFFloat, attenuation SFVec3f, color SFColor, intensity SFFloat, location SFVec3f, on SFBool, radius SFFloat",
    "PointSet": "color SFNode, coord SFNode",
    "PositionInterpolator": "key MFFloat, keyValue MFVec3f",
    "ProximitySensor": "center SFVec3f, size SFVec3f, enabled SFBool",
    "ScalarInterpolator": "key MFFloat, keyValue MFFloat",
    "Script": "url MFString, directOutput SFBool, mustEvaluate SFBool",
    "Shape": "appearance SFNode, geometry SFNode",
    "Sound": "direction SFVec3f, intensity SFFloat, location SFVec3f, maxBack SFFloat, maxFront SFFloat, minBack SFFloat, minFront SFFloat, priority SFFloat, source SFNode, spatialize SFBool",
    "Sphere": "radius SFFloat",
    "SphereSensor": "autoOffset SFBool, enabled SFBool, offset SFRotation",
    "SpotLight": "ambientIntensity SFFloat, attenuation SFVec3f, beamWidth SFFloat, color SFColor, cutOffAngle SFFloat, direction SFVec3f, intensity SFFloat, location SFVec3f, on SFBool, radius SFFloat",
    "Switch": "choice MFNode, whichChoice SFInt32",
    "Text": "string MFString, fontStyle SFNode, length MFFloat, maxExtent SFFloat",
    "TextureCoordinate": "point MFVec2f",
    "TextureTransform": "center SFVec2f, rotation SFFloat, scale SFVec2f, translation SFVec2f",
    "TimeSensor": "cycleInterval SFTime, enabled SFBool, loop SFBool, startTime SFTime, stopTime SFTime",
    "TouchSensor": "enabled SFBool",
    "Transform": f"center SFVec3f, children MFNode, rotation SFRotation, scale SFVec3f, scaleOrientation SFRotation, translation SFVec3f, {_BBOX}",
    "Viewpoint": "fieldOfView SFFloat, jump SFBool, orientation SFRotation, position SFVec3f, description SFString",
    "VisibilitySensor": "center SFVec3f, enabled SFBool, size SFVec3f",
    "WorldInfo": "info MFString, title SFString",
    # X3D HAnim nodes (ISO/IEC 19775-1 clause 26) written in the classic encoding.
    "HAnimHumanoid": f"center SFVec3f, info MFString, joints MFNode, motions MFNode, motionsEnabled MFBool, name SFString, rotation SFRotation, scale SFVec3f, scaleOrientation SFRotation, segments MFNode, sites MFNode, skeleton MFNode, skin MFNode, skinCoord SFNode, skinNormal SFNode, translation SFVec3f, version SFString, viewpoints MFNode, loa SFInt32, skeletalConfiguration SFString, description SFString, {_BBOX}",
    "HAnimJoint": f"center SFVec3f, children MFNode, displacers MFNode, limitOrientation SFRotation, llimit MFFloat, name SFString, rotation SFRotation, scale SFVec3f, scaleOrientation SFRotation, skinCoordIndex MFInt32, skinCoordWeight MFFloat, stiffness MFFloat, translation SFVec3f, ulimit MFFloat, description SFString, {_BBOX}",
    "HAnimSegment": f"centerOfMass SFVec3f, children MFNode, coord SFNode, displacers MFNode, mass SFFloat, momentsOfInertia MFFloat, name SFString, description SFString, {_BBOX}",
    "HAnimSite": f"center SFVec3f, children MFNode, name SFString, rotation SFRotation, scale SFVec3f, scaleOrientation SFRotation, translation SFVec3f, description SFString, {_BBOX}",
    "HAnimDisplacer": "coordIndex MFInt32, displacements MFVec3f, name SFString, weight SFFloat, description SFString",
}

NODE_FIELDS: dict[str, dict[str, str]] = {
    node: dict(item.split() for item in spec.split(", ")) for node, spec in _NODE_SPEC.items()
}

# Number of scalars in one value of each numeric type.
VALUE_WIDTH = {
    "Float": 1, "Time": 1, "Double": 1, "Int32": 1, "Vec2f": 2, "Vec2d": 2,
    "Vec3f": 3, "Vec3d": 3, "Color": 3, "Rotation": 4, "ColorRGBA": 4,
    "Vec4f": 4, "Vec4d": 4, "Matrix3f": 9, "Matrix3d": 9, "Matrix4f": 16, "Matrix4d": 16,
}


def _x3d_table() -> dict[str, dict]:
    """The X3D 4.0 node table (field types of attribute fields, default containerField), derived from
    the official X3D XML Schema by tools/make_x3d_fields.py."""
    path = Path(__file__).resolve().parent / "data" / "x3d_fields.json"
    return json.loads(path.read_text(encoding="utf-8"))["nodes"]


X3D_NODES: dict[str, dict] = _x3d_table()


def field_type(node_type: str, name: str) -> str | None:
    """The type name ("SFVec3f", ...) of a built-in node's field (VRML97 or X3D 4.0), or None."""
    t = NODE_FIELDS.get(node_type, {}).get(name)
    if t is None:
        t = X3D_NODES.get(node_type, {}).get("fields", {}).get(name)
    return t


# --------------------------------------------------------------------------
# Scene-graph data.


# The H-Anim 1.1 PROTOs, whose instances are H-Anim nodes (written as the X3D HAnim nodes).
HANIM_PROTOS = ("Site", "Joint", "Segment", "Displacer", "Humanoid")


@dataclass(frozen=True)
class IsLink:
    """A field inside a PROTO body bound to the PROTO's interface field ``name``."""

    name: str


@dataclass
class FieldDecl:
    """One interface declaration of a PROTO, EXTERNPROTO or Script."""

    access: str  # field | exposedField | eventIn | eventOut
    type: str
    name: str
    default: Any = None
    is_link: str | None = None  # Script declarations may say "IS name"


class Node:
    """One node: its type name, the fields set in the file, and where it was.

    ``fields`` holds only what the file wrote; :meth:`get` falls back to the
    PROTO's declared default, then to ``default``. ``interface`` is the
    Script's declarations (in order). ``proto`` is the PROTO or EXTERNPROTO
    this node instantiates, if any.
    """

    __slots__ = ("type", "fields", "def_name", "line", "column", "interface", "proto")

    def __init__(self, type_: str, *, def_name: str | None = None, line: int = 0, column: int = 0,
                 proto: Proto | None = None) -> None:
        self.type = type_
        self.fields: dict[str, Any] = {}
        self.def_name = def_name
        self.line = line
        self.column = column
        self.interface: list[FieldDecl] = []
        self.proto = proto

    def get(self, name: str, default: Any = None) -> Any:
        if name in self.fields:
            return self.fields[name]
        if self.proto is not None:
            decl = self.proto.decl(name)
            if decl is not None and decl.default is not None:
                return decl.default
        return default

    def __repr__(self) -> str:
        d = f"DEF {self.def_name} " if self.def_name else ""
        return f"<{d}{self.type} at line {self.line}>"


@dataclass
class Proto:
    """A PROTO (with body) or EXTERNPROTO (with URLs, never fetched)."""

    name: str
    interface: list[FieldDecl]
    body: list[Node] = field(default_factory=list)
    external: bool = False
    urls: list[str] = field(default_factory=list)
    line: int = 0
    routes: list[Route] = field(default_factory=list)  # the ROUTEs inside its body

    def decl(self, name: str) -> FieldDecl | None:
        for d in self.interface:
            if d.name == name:
                return d
        return None


@dataclass(frozen=True)
class Route:
    from_node: str
    from_field: str
    to_node: str
    to_field: str
    line: int = 0


@dataclass
class Scene:
    """A parsed VRML97 file: root nodes, PROTOs, ROUTEs and DEF names."""

    header: str
    nodes: list[Node]
    protos: dict[str, Proto]
    routes: list[Route]
    defs: dict[str, Node]
    filename: str = "<string>"
    warnings: list[str] = field(default_factory=list)
    meta: list[tuple[str, str]] = field(default_factory=list)  # X3D META/meta (name, content) pairs

    def walk(self):
        """Every node reachable from the root nodes, each once, depth first."""
        return walk_nodes(self.nodes)


def walk_nodes(roots):
    """Every node reachable from ``roots`` (themselves included), each once, depth first in field order."""
    seen: set[int] = set()
    stack = list(reversed(roots))
    while stack:
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        yield node
        for value in reversed(list(node.fields.values())):
            if isinstance(value, Node):
                stack.append(value)
            elif isinstance(value, list):
                stack.extend(v for v in reversed(value) if isinstance(v, Node))


# The containerField each node type takes by default (X3D XML encoding);
# a child whose field differs gets an explicit containerField.
DEFAULT_CONTAINER = {
    **{name: spec["container"] for name, spec in X3D_NODES.items() if spec["container"] != "children"},
    "Material": "material", "TwoSidedMaterial": "material", "PhysicalMaterial": "material",
    "UnlitMaterial": "material", "ImageTexture": "texture", "PixelTexture": "texture",
    "MovieTexture": "texture", "MultiTexture": "texture", "TextureTransform": "textureTransform",
    "Appearance": "appearance", "Coordinate": "coord", "CoordinateDouble": "coord",
    "Normal": "normal", "TextureCoordinate": "texCoord", "Color": "color", "ColorRGBA": "color",
    "FontStyle": "fontStyle", "Box": "geometry", "Sphere": "geometry", "Cone": "geometry",
    "Cylinder": "geometry", "IndexedFaceSet": "geometry", "IndexedLineSet": "geometry",
    "PointSet": "geometry", "Text": "geometry", "ElevationGrid": "geometry", "Extrusion": "geometry",
    "AudioClip": "source", "HAnimDisplacer": "displacers",
    **{g: "geometry" for g in (
        "LineSet", "TriangleSet", "TriangleFanSet", "TriangleStripSet", "QuadSet", "IndexedTriangleSet",
        "IndexedTriangleFanSet", "IndexedTriangleStripSet", "IndexedQuadSet", "Arc2D", "ArcClose2D", "Circle2D",
        "Disk2D", "Polyline2D", "Polypoint2D", "Rectangle2D", "TriangleSet2D", "GeoElevationGrid",
        "NurbsCurve", "NurbsPatchSurface", "NurbsTrimmedSurface", "NurbsSweptSurface", "NurbsSwungSurface")},
    "ScreenFontStyle": "fontStyle", "TextureCoordinateGenerator": "texCoord", "MultiTextureCoordinate": "texCoord",
    "FogCoordinate": "fogCoord", "TextureTransform3D": "textureTransform", "MultiTextureTransform": "textureTransform",
}


def default_container(child: str, parent: str, use: bool) -> str:
    """The field a child element goes to when it names none (X3D XML encoding rules; in an
    HAnimHumanoid a USEd joint, segment or site goes to its list, a new one to the skeleton)."""
    if parent == "HAnimHumanoid":
        return {
            "HAnimJoint": "joints" if use else "skeleton", "HAnimSegment": "segments" if use else "skeleton",
            "HAnimSite": "sites" if use else "skeleton", "Coordinate": "skinCoord", "CoordinateDouble": "skinCoord",
            "Normal": "skinNormal", "HAnimMotion": "motions",
        }.get(child, "skin")
    return DEFAULT_CONTAINER.get(child, "children")


# Node fields that hold one node, for nodes whose node fields the tables do not give (X3D's table
# has the fields written as attributes only).
SFNODE_FIELDS = {"appearance", "geometry", "material", "texture", "textureTransform", "coord", "normal", "color",
                 "texCoord", "fontStyle", "source", "skinCoord", "skinNormal", "metadata", "fogCoord", "proxy",
                 "backMaterial", "emissiveTexture", "normalTexture", "pointProperties", "lineProperties",
                 "fillProperties", "tangent", "baseTexture", "metallicRoughnessTexture", "occlusionTexture",
                 "diffuseTexture", "specularTexture", "shininessTexture", "ambientTexture"}


def single_node_field(node_type: str, name: str) -> bool:
    """Whether a node field holds one node (SFNode) rather than a list (MFNode)."""
    t = field_type(node_type, name)
    if t is not None:
        return t == "SFNode"
    return name in SFNODE_FIELDS
