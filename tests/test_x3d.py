"""The X3D writer: golden file, schema validity, the Script/ROUTE mechanism, sharing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from lxml import etree

from hanim_tools.cli import rebase as rebase_cli
from hanim_tools.exchange import numfmt
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid.rebase import RebaseOptions
from hanim_tools.skeleton import ANDY15, LOA1_JOINTS, to_hanim20

from .helpers import ANDYLOW, GOLDEN, x3d_schema


def andy(**opts) -> bytes:
    h = extract.from_scene(vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl"))
    return x3d.to_x3d(rebase.rebase(h, RebaseOptions(**opts)))


def test_golden_andy_x3d_byte_for_byte(tmp_path):
    """Regenerate with `make golden` after a deliberate change to the output."""
    out = tmp_path / "Andy.x3d"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(out)]) == 0
    assert out.read_bytes() == (GOLDEN / "Andy.x3d").read_bytes()


def test_output_is_deterministic():
    assert andy() == andy()


@pytest.mark.parametrize("version", ["4.0", "3.3"])
@pytest.mark.parametrize("layout", ["local", "centers"])
def test_schema_valid(version, layout):
    h = extract.from_scene(vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl"))
    data = x3d.to_x3d(rebase.rebase(h, RebaseOptions(layout=layout)), x3d.X3DOptions(version=version))
    schema = x3d_schema(version)
    doc = etree.fromstring(data)
    assert schema.validate(doc), schema.error_log
    assert doc.get("version") == version
    comp = doc.find("head/component")
    assert comp.get("name") == ("HAnim" if version == "4.0" else "H-Anim")


@pytest.mark.parametrize("joints", ["all", "andy15"])
def test_nancy_schema_valid(nancy_path, joints):
    h = extract.from_scene(vrml.parse(nancy_path.read_text(), "nancy.wrl"))
    data = x3d.to_x3d(rebase.rebase(h, RebaseOptions(joints=joints)))
    schema = x3d_schema("4.0")
    assert schema.validate(etree.fromstring(data)), schema.error_log


def test_nancy_keeps_shared_materials_shared(nancy_path):
    h = extract.from_scene(vrml.parse(nancy_path.read_text(), "nancy.wrl"))
    doc = etree.fromstring(x3d.to_x3d(rebase.rebase(h)))
    defs = doc.findall(".//Material[@DEF='Pants_Color']")
    uses = doc.findall(".//Material[@USE='Pants_Color']")
    # One definition (the pelvis) and a USE wherever the source USEd it (thighs and calves).
    assert len(defs) == 1
    assert len(uses) == nancy_path.read_text().count("USE Pants_Color") == 4
    ids = [el.get("DEF") for el in doc.iter() if el.get("DEF")]
    assert len(ids) == len(set(ids))


def test_humanoid_lists_are_complete_and_script_routes_every_joint():
    doc = etree.fromstring(andy())
    hum = doc.find(".//HAnimHumanoid")
    skeleton = [j for j in hum if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton"]
    assert len(skeleton) == 1 and skeleton[0].get("name") == "HumanoidRoot"
    joint_defs = [j.get("DEF") for j in hum.iter("HAnimJoint") if j.get("DEF")]
    listed = [j.get("USE") for j in hum if j.tag == "HAnimJoint" and j.get("containerField") == "joints"]
    assert listed == joint_defs == [f"hanim_{s.joint}" for s in ANDY15]
    segs = [s.get("USE") for s in hum if s.tag == "HAnimSegment" and s.get("containerField") == "segments"]
    assert segs == [f"hanim_{s.segment}" for s in ANDY15]
    sites = [s.get("USE") for s in hum if s.tag == "HAnimSite" and s.get("containerField") == "sites"]
    assert sites == ["hanim_skull_vertex_pt"]
    assert hum.get("loa") is None  # 15 joints are not a complete LOA-1 set
    assert not {to_hanim20(s.joint) for s in ANDY15} >= LOA1_JOINTS

    script = doc.find(".//Script[@DEF='MotionUpdater']")
    fields = script.findall("field")
    assert (fields[0].get("name"), fields[0].get("accessType"), fields[0].get("type")) == (
        "set_pose", "inputOnly", "MFRotation")
    outs = [(f.get("name"), f.get("accessType"), f.get("type")) for f in fields[1:]]
    assert outs == [(f"{s.joint}_rotation_changed", "outputOnly", "SFRotation") for s in ANDY15]
    source = script.text
    assert source.lstrip().startswith("ecmascript:")
    for i, s in enumerate(ANDY15):
        assert f"{s.joint}_rotation_changed = value[{i}];" in source
    routes = [(r.get("fromNode"), r.get("fromField"), r.get("toNode"), r.get("toField"))
              for r in doc.iter("ROUTE")]
    assert routes == [("MotionUpdater", f"{s.joint}_rotation_changed", f"hanim_{s.joint}", "set_rotation")
                      for s in ANDY15]
    # ROUTEs come after both of the nodes they name.
    order = [el for el in doc.find("Scene")]
    assert order.index(script) < order.index(next(doc.iter("ROUTE")))


def test_info_records_origin_and_pose_order(tmp_path):
    out = tmp_path / "Andy.x3d"
    rebase_cli.main([str(ANDYLOW), "-o", str(out), "--joints", "andy15"])
    hum = etree.parse(str(out)).find(".//HAnimHumanoid")
    info = hum.get("info")
    assert "humanoidVersion=AndyLow stand-in 1.0" in info
    assert "conversion=hanim-rebase" in info and "layout=local pivot=ratio joints=andy15" in info
    assert "MotionUpdater.set_pose order: HumanoidRoot l_hip" in info


def test_no_script_option():
    h = extract.from_scene(vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl"))
    doc = etree.fromstring(x3d.to_x3d(rebase.rebase(h), x3d.X3DOptions(script=False)))
    assert doc.find(".//Script") is None and doc.find(".//ROUTE") is None


def test_rotation_attributes_are_normalised():
    assert x3d._rot_attr((0, 0, 2, 0.5)) == "0 0 1 0.5"
    assert x3d._rot_attr((0, 1, 0, -0.5)) == "0 -1 0 0.5"
    assert x3d._rot_attr((1, 0, 0, 3 * np.pi / 2)) == numfmt.format_floats([-1, 0, 0, np.pi / 2])
    assert x3d._rot_attr((0, 0, 1, 0)) is None


@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=50))
def test_float_format_round_trips_within_half_a_nanounit(values):
    text = numfmt.format_floats(values)
    back = np.array(text.split(), dtype=float)
    np.testing.assert_allclose(back, values, atol=5.0001e-10, rtol=1e-15)
    assert "e" not in text and "-0 " not in text + " " and "inf" not in text
    assert numfmt.format_floats(values) == text
    for token in text.split():
        whole, _, frac = token.partition(".")
        assert len(frac) <= 9 and not frac.endswith("0")
        digits = whole.lstrip("-")
        assert digits.isdigit() and (digits == "0" or not digits.startswith("0"))


@given(st.lists(st.integers(-(2**31), 2**31 - 1), min_size=1, max_size=50))
def test_int_format_round_trips(values):
    assert numfmt.format_ints(values) == " ".join(str(v) for v in values)


def test_grouped_floats():
    assert numfmt.format_floats(np.array([[1, 2, 3], [4.5, -0.0, 6]]), group=3) == "1 2 3, 4.5 0 6"
    with pytest.raises(ValueError, match="non-finite"):
        numfmt.format_floats([1.0, float("nan")])


def test_a_script_of_the_scene_is_written_with_its_interface_and_code():
    from hanim_tools.exchange import vrml_reader as vrml
    from hanim_tools.humanoid import extract
    from hanim_tools.humanoid.rebase import rebase as rebase_h

    text = (ANDYLOW.read_text(encoding="utf-8") + '\nDEF Counter Script {\n  field SFInt32 n 3\n  eventIn SFTime tick\n'
            '  eventOut SFBool done\n  url "javascript: function tick(t) { done = true; }"\n}\n')
    out = etree.fromstring(x3d.to_x3d(rebase_h(extract.from_scene(vrml.parse(text, "a.wrl")))))
    script = out.find(".//Script[@DEF='Counter']")
    fields = [(f.get("accessType"), f.get("type"), f.get("name"), f.get("value")) for f in script.findall("field")]
    assert fields == [("initializeOnly", "SFInt32", "n", "3"), ("inputOnly", "SFTime", "tick", None),
                      ("outputOnly", "SFBool", "done", None)]
    assert script.text.strip() == "ecmascript: function tick(t) { done = true; }"
    x3d_schema("4.0").assertValid(out)
