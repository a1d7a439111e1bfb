"""X3D HAnim input: lossless round trips, defaults, skinned humanoids, warnings and errors."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from lxml import etree

from hanim_tools.cli import rebase as rebase_cli
from hanim_tools.errors import HumanoidError, X3DInputError
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.exchange.x3d_reader import read_x3d
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid.rebase import RebaseOptions

from .helpers import ANDYLOW, GOLDEN, ROOT, make_skinned, x3d_schema, x3d_world_points


def write(h, **kw) -> bytes:
    return x3d.to_x3d(h, x3d.X3DOptions(**kw))


def test_golden_round_trip_is_byte_identical():
    data = (GOLDEN / "Andy.x3d").read_bytes()
    h = read_x3d(data.decode(), "Andy.x3d")
    assert h.warnings == []
    assert write(h, title="Andy.x3d") == data


@pytest.mark.parametrize("layout", ["local", "centers"])
@pytest.mark.parametrize("version", ["4.0", "3.3"])
def test_round_trips_of_written_files(nancy_path, layout, version):
    src = extract.from_scene(vrml.parse(nancy_path.read_text(), "nancy.wrl"))
    first = write(rebase.rebase(src, RebaseOptions(layout=layout)), version=version)
    again = write(read_x3d(first.decode(), "n.x3d"), version=version)
    assert again == first


def test_skinned_humanoid_round_trip_and_schema():
    h = make_skinned()
    first = write(h)
    assert x3d_schema("4.0").validate(etree.fromstring(first)), x3d_schema("4.0").error_log
    back = read_x3d(first.decode(), "skinned.x3d")
    assert back.skin is not None and len(back.skin.points) == len(h.skin.points)
    np.testing.assert_array_equal(back.joint("l_shoulder").skin_index, h.joint("l_shoulder").skin_index)
    np.testing.assert_allclose(back.joint("l_elbow").skin_weight, 0.5)
    assert write(back) == first
    doc = etree.fromstring(first)
    assert doc.find(".//HAnimHumanoid/Coordinate[@containerField='skinCoord']").get("DEF") == "andy_skin"
    assert doc.find(".//Shape[@containerField='skin']//Coordinate").get("USE") == "andy_skin"


def test_rebase_from_x3d_to_centers_keeps_every_vertex(tmp_path):
    out = tmp_path / "Andy2.x3d"
    assert rebase_cli.main([str(GOLDEN / "Andy.x3d"), "--layout", "centers", "-o", str(out)]) == 0
    a = x3d_world_points((GOLDEN / "Andy.x3d").read_bytes())
    b = x3d_world_points(out.read_bytes())
    for name in a:
        np.testing.assert_allclose(b[name], a[name], atol=1e-6)
    doc = etree.parse(str(out))
    assert doc.find(".//HAnimJoint[@name='l_elbow']").get("translation") is None
    assert x3d_schema("4.0").validate(doc)
    # ...and on to USD.
    usd = tmp_path / "Andy2.usda"
    assert rebase_cli.main([str(out), "-o", str(usd)]) == 0
    assert b"def SkelRoot" in usd.read_bytes()


HAND = """<?xml version="1.0" encoding="UTF-8"?>
<X3D profile="Immersive" version="3.3">
  <head><component name="H-Anim" level="1"/></head>
  <Scene>
    <HAnimHumanoid DEF="hum" name="hand_made" version="2.0" translation="1 0 0" rotation="0 1 0 1.5707963"
                   scale="2 2 2" info='"authorName=test"'>
      <HAnimJoint DEF="hanim_humanoid_root" name="humanoid_root" center="0 1 0">
        <HAnimSegment DEF="hanim_sacrum" name="sacrum">
          <Transform translation="0 1 0">
            <Shape>
              <Appearance><Material DEF="M" diffuseColor="1 0 0" transparency="0.25"/></Appearance>
              <IndexedFaceSet DEF="G" coordIndex="0 1 2 -1 0 2 3 -1" solid="false">
                <Coordinate point="0 0 0, 1 0 0, 0 1 0, 0 0 1"/>
              </IndexedFaceSet>
            </Shape>
          </Transform>
        </HAnimSegment>
        <HAnimJoint DEF="hanim_l_hip" name="l_hip" center="0.1 0.9 0">
          <HAnimSegment DEF="hanim_l_thigh" name="l_thigh">
            <Shape><Appearance><Material USE="M"/></Appearance><IndexedFaceSet USE="G"/></Shape>
          </HAnimSegment>
        </HAnimJoint>
      </HAnimJoint>
      <HAnimJoint USE="hanim_humanoid_root"/>
      <HAnimJoint USE="hanim_l_hip"/>
      <HAnimSegment USE="hanim_sacrum"/>
    </HAnimHumanoid>
    <ProtoDeclare name="Thing"><ProtoInterface/><ProtoBody><Group/></ProtoBody></ProtoDeclare>
    <Inline url='"other.x3d"'/>
    <Script DEF="Other"><![CDATA[ecmascript: function initialize() {}]]></Script>
    <ROUTE fromNode="Other" fromField="x" toNode="hanim_l_hip" toField="set_rotation"/>
  </Scene>
</X3D>
"""


def test_hand_written_x3d_defaults_sharing_and_transforms(caplog):
    with caplog.at_level(logging.WARNING):
        h = read_x3d(HAND, "hand.x3d")
    assert h.name == "hand_made" and h.info == ["authorName=test"]
    assert [j.name for j in h.joints()] == ["humanoid_root", "l_hip"]  # root found without containerField
    np.testing.assert_allclose(h.translation, [1, 0, 0])
    np.testing.assert_allclose(h.scale, [2, 2, 2])
    assert h.rotation[3] == pytest.approx(1.5707963)
    sacrum = h.root.segment.meshes[0]
    np.testing.assert_allclose(sacrum.points[1], [1, 1, 0])  # the Transform is applied
    thigh = h.joint("l_hip").segment.meshes[0]
    # USE gives the very same Material node, so it is written once and USEd again.
    assert thigh.appearance.node.fields["material"] is sacrum.appearance.node.fields["material"]
    out = etree.fromstring(write(rebase.rebase(h)))
    hum = out.find(".//HAnimHumanoid")
    assert hum.get("translation") == "1 0 0" and hum.get("scale") == "2 2 2"
    assert len(out.findall(".//Material[@DEF='M']")) == 1 and len(out.findall(".//Material[@USE='M']")) == 1
    text = "\n".join(h.warnings)
    # The PROTO is declared again in the output, before anything else.
    assert out.find("Scene")[0].tag == "ProtoDeclare" and out.find("Scene/ProtoDeclare").get("name") == "Thing"
    assert out.find("Scene/ProtoDeclare/ProtoBody/Group") is not None
    # The Script and its ROUTE into the joint are carried; the ROUTE is re-pointed at the HAnimJoint.
    assert out.find("Scene/Script[@DEF='Other']").text.strip() == "ecmascript: function initialize() {}"
    route = out.find("Scene/ROUTE[@fromNode='Other']")
    assert (route.get("toNode"), route.get("toField")) == ("hanim_l_hip", "set_rotation")
    assert "Inline" not in text and out.find("Scene/Inline").get("url") == '"other.x3d"'  # carried, as it is
    assert not [r for r in caplog.records if r.levelname == "WARNING" and "ProtoDeclare" in r.getMessage()]


@pytest.mark.parametrize("text, error, message", [
    ("<X3D><Scene><Group>", X3DInputError, "not well-formed XML"),
    ("<svg/>", X3DInputError, "expected an <X3D> document, found <svg>"),
    ("<X3D version='4.0'/>", X3DInputError, "has no <Scene>"),
    ("<X3D version='4.0'><Scene><Group/></Scene></X3D>", HumanoidError, "no H-Anim Humanoid found"),
    ("<X3D version='4.0'><Scene><HAnimHumanoid><HAnimJoint name='r' center='1 2'/></HAnimHumanoid></Scene></X3D>",
     X3DInputError, "x.x3d:1: attribute 'center' of HAnimJoint expects 3 numbers, got 2"),
    ("<X3D version='4.0'><Scene><HAnimHumanoid><HAnimJoint USE='nope'/></HAnimHumanoid></Scene></X3D>",
     X3DInputError, "USE of undefined node name 'nope'"),
])
def test_bad_x3d_is_a_clear_error(text, error, message):
    with pytest.raises(error, match=message):
        read_x3d(text, "x.x3d")


def test_bad_x3d_from_the_command_line(tmp_path):
    bad = tmp_path / "bad.x3d"
    bad.write_text("<X3D><Scene><HAnimHumanoid><HAnimJoint name='r' rotation='0 1 x 0'/></HAnimHumanoid></Scene></X3D>")
    assert rebase_cli.main([str(bad), "-o", str(tmp_path / "o.x3d")]) == 2


def test_external_entities_are_not_resolved(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    text = (f'<?xml version="1.0"?><!DOCTYPE X3D [<!ENTITY e SYSTEM "file://{secret}">]>'
            "<X3D version='4.0'><Scene><HAnimHumanoid name='h' info='&e;'><HAnimJoint name='r'/>"
            "</HAnimHumanoid></Scene></X3D>")
    try:
        h = read_x3d(text, "xxe.x3d")
    except X3DInputError:
        return
    assert all("TOPSECRET" not in i for i in h.info)


def test_the_bundled_model_converted_by_the_readme_commands(tmp_path):
    a = tmp_path / "Andy.x3d"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(a)]) == 0
    b = tmp_path / "Andy2.x3d"
    assert rebase_cli.main([str(a), "--layout", "centers", "-o", str(b)]) == 0
    assert (ROOT / "README.md").read_text().count("--layout centers") >= 1


DISPLACED = """<X3D profile="Immersive" version="4.0"><head><component name="HAnim" level="1"/></head><Scene>
  <HAnimHumanoid name="face" version="2.0">
    <HAnimJoint DEF="hanim_humanoid_root" name="humanoid_root" containerField="skeleton">
      <HAnimJoint DEF="hanim_skullbase" name="skullbase" center="0 1.5 0">
        <HAnimSegment DEF="hanim_skull" name="skull">
          <Coordinate DEF="skull_coord" containerField="coord" point="0 1.5 0, 0.1 1.5 0, 0 1.6 0"/>
          <Shape><IndexedFaceSet coordIndex="0 1 2 -1"><Coordinate USE="skull_coord"/></IndexedFaceSet></Shape>
          <HAnimDisplacer name="l_eyebrow_raiser_action" coordIndex="1 2" displacements="0 0.01 0, 0 0.02 0" weight="0.5"/>
        </HAnimSegment>
      </HAnimJoint>
    </HAnimJoint>
  </HAnimHumanoid>
</Scene></X3D>"""


def test_displacers_are_read_rebased_and_written():
    h = read_x3d(DISPLACED, "face.x3d")
    seg = h.joint("skullbase").segment
    assert seg.coord is not None and len(seg.displacers) == 1
    assert not [w for w in h.warnings if "displacer" in w]
    r = rebase.rebase(h, RebaseOptions(layout="local", pivot="center"))
    data = write(r)
    # ISO/IEC 19775-1 gives HAnimSegment a coord field, but the official 4.0 schema does not
    # allow it yet (a TODO in x3d-4.0.xsd): that is the one complaint it may have.
    schema = x3d_schema("4.0")
    if not schema.validate(etree.fromstring(data)):
        errors = [e.message for e in schema.error_log]
        assert len(errors) == 1 and "Element 'Coordinate': This element is not expected" in errors[0], errors
    doc = etree.fromstring(data)
    skull = doc.find(".//HAnimSegment[@name='skull']")
    coord = skull.find("Coordinate[@containerField='coord']")
    # In the local layout the displacers' coord moves with the segment's vertices (to its joint).
    np.testing.assert_allclose(np.array(coord.get("point").replace(",", " ").split(), float).reshape(-1, 3)[0],
                               [0, 0, 0], atol=1e-12)
    # The shape still draws the coord the displacers move.
    assert skull.find(".//IndexedFaceSet/Coordinate").get("USE") == coord.get("DEF") == "skull_coord"
    d = skull.find("HAnimDisplacer")
    assert d.get("name") == "l_eyebrow_raiser_action" and d.get("coordIndex") == "1 2" and d.get("weight") == "0.5"
    assert write(read_x3d(data.decode(), "again.x3d")) == data  # and the round trip stays lossless


def test_a_proto_whose_script_has_an_is_converts_to_schema_valid_x3d(tmp_path):
    """Issue 31: an X3D 3.1 humanoid with a PROTO whose Script has an IS converted to X3D whose Script had
    its field elements after its IS, which the X3D 4.0 XML Schema refuses."""
    import subprocess

    from lxml import etree

    from .helpers import BIN, x3d_schema

    src = tmp_path / "proto.x3d"
    src.write_text("""<?xml version="1.0" encoding="UTF-8"?>
<X3D profile="Immersive" version="3.1"><head><component name="H-Anim" level="1"/></head><Scene>
<ProtoDeclare name="Blinker"><ProtoInterface>
  <field name="rate" type="SFFloat" accessType="initializeOnly" value="1"/>
</ProtoInterface><ProtoBody>
  <Script DEF="S"><field name="rate" type="SFFloat" accessType="initializeOnly"/>
    <field name="out" type="SFBool" accessType="outputOnly"/>
    <IS><connect nodeField="rate" protoField="rate"/></IS><![CDATA[ecmascript: function initialize() {}]]></Script>
</ProtoBody></ProtoDeclare>
<ProtoInstance name="Blinker"><fieldValue name="rate" value="2"/></ProtoInstance>
<HAnimHumanoid name="h" version="2.0">
 <HAnimJoint DEF="root" name="humanoid_root" center="0 1 0" containerField="skeleton">
  <HAnimSegment name="sacrum"><Shape><IndexedFaceSet coordIndex="0 1 2 -1"><Coordinate point="0 1 0 0.1 1 0 0 1.1 0"/></IndexedFaceSet></Shape></HAnimSegment>
 </HAnimJoint>
 <HAnimJoint USE="root" containerField="joints"/>
</HAnimHumanoid></Scene></X3D>""")
    schema = x3d_schema("4.0")
    out = tmp_path / "out.x3d"
    r = subprocess.run([str(BIN / "hanim-rebase"), str(src), "-o", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = etree.parse(str(out))
    assert schema.validate(doc), schema.error_log.last_error
    script = doc.find(".//ProtoBody//Script")
    assert [c.tag for c in script if isinstance(c.tag, str)] == ["field", "field", "IS"]
