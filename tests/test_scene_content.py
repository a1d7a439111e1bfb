"""The scene around and inside the humanoid is written whole: PROTOs (declarations, bodies with IS
and ROUTEs, instances, EXTERNPROTOs), the root node that holds the humanoid, ROUTEs to the humanoid
and its segments, and a PlaneSensor that drags a joint whose place the rebase moved."""

from __future__ import annotations

import numpy as np
from lxml import etree

from hanim_tools import files
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract
from hanim_tools.humanoid.rebase import RebaseOptions, rebase

from .helpers import BODY, H11, PROTOS, element_matrix, floats, x3d_schema


def _convert(text: str, name: str = "a.wrl", **options) -> bytes:
    return x3d.to_x3d(rebase(extract.from_scene(vrml.parse(text, name)), RebaseOptions(**options)),
                      x3d.X3DOptions(title="out.x3d"))


def test_protos_are_declared_instanced_and_routed(tmp_path):
    out = _convert(PROTOS)
    root = etree.fromstring(out)
    x3d_schema("4.0").assertValid(root)
    scene = root.find("Scene")
    decl = scene.find("ProtoDeclare[@name='Blinker']")
    assert list(scene).index(decl) == 0  # declared before any use
    interface = [(f.get("accessType"), f.get("type"), f.get("name"), f.get("value"))
                 for f in decl.find("ProtoInterface")]
    assert interface == [("inputOutput", "SFColor", "color", "1 0 0"), ("initializeOnly", "SFTime", "period", "2"),
                         ("inputOnly", "SFBool", "set_on", None),
                         ("inputOutput", "MFString", "label", '"a b" "c"'),
                         ("initializeOnly", "SFNode", "look", None)]
    assert decl.find("ProtoInterface/field[@name='look']/Material").get("diffuseColor") == "0 1 0"
    body = decl.find("ProtoBody")
    connects = {(c.getparent().getparent().tag, c.get("nodeField"), c.get("protoField")) for c in body.iter("connect")}
    assert connects == {("TimeSensor", "cycleInterval", "period"), ("Material", "diffuseColor", "color"),
                        ("Text", "string", "label")}
    assert [(r.get("fromNode"), r.get("toNode")) for r in body.findall("ROUTE")] == [("T", "CI"), ("CI", "M")]
    ext = scene.find("ExternProtoDeclare[@name='Far']")
    assert ext.get("url") == '"far.wrl#Far" "http://example.org/far.wrl#Far"'
    assert [f.get("name") for f in ext] == ["where", "go"]
    b1 = scene.find("ProtoInstance[@DEF='B1']")
    assert {f.get("name"): f.get("value") for f in b1} == {"color": "0 0 1", "label": '"hello"'}
    # The instance inside the segment stays there (under the Transform that carries the segment's shift).
    b2 = root.find(".//HAnimSegment[@name='sacrum']//ProtoInstance[@DEF='B2']")
    assert b2 is not None and b2.get("name") == "Blinker"
    routes = {(r.get("fromNode"), r.get("fromField"), r.get("toNode"), r.get("toField"))
              for r in scene.findall("ROUTE")}
    assert {("TS", "isActive", "B2", "set_on"), ("TS", "isOver", "F1", "go")} <= routes
    # Read back, the X3D gives the same bytes again.
    p = tmp_path / "out.x3d"
    p.write_bytes(out)
    assert x3d.to_x3d(rebase(files.read_humanoid(p)), x3d.X3DOptions(title="out.x3d")) == out


def test_the_root_that_holds_the_humanoid_is_written_around_it():
    text = H11 + """DEF Stage Transform { translation 0 0 -2 children [
      DirectionalLight { direction 0 -1 0 }
      DEF Mover PositionInterpolator { key [ 0 1 ] keyValue [ 0 0 0, 1 0 0 ] }
    """ + BODY % "" + """
      DEF Sign Shape { geometry Box {} } ] }
    ROUTE Mover.value_changed TO H.set_translation
    ROUTE Mover.value_changed TO SACRUM.set_nothing
    """
    root = etree.fromstring(_convert(text))
    stage = root.find("Scene/Transform[@DEF='Stage']")
    assert [c.tag for c in stage] == ["DirectionalLight", "PositionInterpolator", "HAnimHumanoid", "Shape"]
    assert stage.get("translation") == "0 0 -2"
    hum = stage.find("HAnimHumanoid")
    routes = {(r.get("fromNode"), r.get("toNode"), r.get("toField")) for r in root.find("Scene").findall("ROUTE")}
    # ROUTEs to the humanoid and to a segment name them by their DEFs in the output.
    assert ("Mover", hum.get("DEF"), "set_translation") in routes
    assert ("Mover", "hanim_sacrum", "set_nothing") in routes


def test_a_plane_sensor_drags_a_moved_joint_to_the_same_place():
    """The rebase moves the root joint's place into its translation; a PlaneSensor ROUTEd to that
    translation gets its offset (and its clamped limits) moved with it."""
    sensor = "DEF Drag PlaneSensor { minPosition -1 0 maxPosition 1 -1 }"
    text = H11 + BODY % sensor + "ROUTE Drag.translation_changed TO HR.set_translation\n"
    root = etree.fromstring(_convert(text, pivot="center"))
    el = root.find(".//PlaneSensor[@DEF='Drag']")
    joint = root.find(".//HAnimJoint[@name='HumanoidRoot']")
    offset = floats(el.get("offset"), (0, 0, 0))
    lo, hi = floats(el.get("minPosition"), (0, 0)), floats(el.get("maxPosition"), (-1, -1))
    for drag in (np.zeros(3), np.array([0.4, 0.2, 0.0]), np.array([-3.0, 0.5, 0.0])):
        # PlaneSensor: translation = offset + drag, x and y clamped where min <= max (ISO/IEC 14772-1 6.34).
        src = np.array([np.clip(drag[0], -1, 1), drag[1], drag[2]])
        got = offset + drag
        for k in (0, 1):
            if lo[k] <= hi[k]:
                got[k] = np.clip(got[k], lo[k], hi[k])
        moved = etree.Element("HAnimJoint", dict(joint.attrib))
        moved.set("translation", " ".join(map(str, got)))
        # The source joint: center 0 1 0, translation = the sensor's value; a point of the segment.
        p = np.array([1.0, 1.0, 0.0])
        want = p + src
        M = element_matrix(moved)
        seg_pts = floats(joint.find(".//Coordinate").get("point"), ()).reshape(-1, 3)
        np.testing.assert_allclose(seg_pts[1] @ M[:3, :3].T + M[:3, 3], want, atol=1e-9)


MIRRORED = H11 + """Humanoid { name "robot" humanoidBody [
  Joint { name "HumanoidRoot" center 0 1 0 children [
    Segment { name "sacrum" children [ Shape { geometry Box { size 0.3 0.2 0.2 } } ] }
    Joint { name "l_shoulder" center 0.2 1.4 0 children [
      Segment { name "l_upperarm" children [
        DEF ARM Transform { translation 0.2 1.25 0 children [
          Shape { geometry Cylinder { radius 0.04 height 0.3 } }
          Transform { translation 0 -0.15 0 children Shape { geometry Sphere { radius 0.05 } } } ] } ] } ] }
    Joint { name "r_shoulder" center -0.2 1.4 0 children [
      Segment { name "r_upperarm" children [ USE ARM ] } ] }
  ] } ] }
"""


def test_a_limb_that_uses_another_limbs_shapes_keeps_them(tmp_path):
    """Issue 22, item 1: a segment whose content is a USE of a group in another segment was written empty
    (13 of 50 primitives of a real robot, every right-side link, with no warning)."""
    h = vrml.parse(MIRRORED, "mirror.wrl")
    out = x3d.to_x3d(rebase(extract.from_scene(h)))
    root = etree.fromstring(out)
    segs = {s.get("name"): s for s in root.iter("HAnimSegment") if s.get("name")}
    for name in ("l_upperarm", "r_upperarm"):
        kinds = sorted(e.tag for e in segs[name].iter() if e.tag in ("Cylinder", "Sphere"))
        assert kinds == ["Cylinder", "Sphere"], name
    x3d_schema("4.0").assertValid(etree.fromstring(out))
    # and in USD, where primitives are tessellated: both arms have their meshes
    usd = tmp_path / "mirror.usda"
    files.write_humanoid(rebase(extract.from_scene(h)), str(usd))
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd))
    meshes = [p.GetName() for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert sorted(m for m in meshes if "upperarm" in m) == ["l_upperarm", "l_upperarm_1", "r_upperarm", "r_upperarm_1"]
