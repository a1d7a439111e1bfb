"""VRML97 parser: grammar coverage, error positions, and robustness."""

from __future__ import annotations

import gzip
import logging

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hanim_tools import scene
from hanim_tools.errors import HanimError, VRMLSyntaxError
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.files import decode

H = "#VRML V2.0 utf8\n"


def parse(body: str, header: str = H) -> scene.Scene:
    return vrml.parse(header + body, "t.wrl")


def test_header_with_trailing_text_and_bom():
    s = vrml.parse("\ufeff#VRML V2.0 utf8 made by hand\nGroup {}", "t.wrl")
    assert s.header == "#VRML V2.0 utf8 made by hand"
    assert [n.type for n in s.nodes] == ["Group"]


@pytest.mark.parametrize("text, message", [
    ("Group {}", "expected the header '#VRML V2.0 utf8'"),
    ("#VRML V1.0 ascii\nSeparator {}", "VRML 1.0 files are not supported"),
    ("", "expected the header"),
])
def test_bad_header(text, message):
    with pytest.raises(VRMLSyntaxError) as e:
        vrml.parse(text, "bad.wrl")
    assert message in str(e.value)
    assert (e.value.line, e.value.column) == (1, 1)
    assert str(e.value).startswith("bad.wrl:1:1: ")


def test_comments_everywhere_crlf_and_commas():
    text = ("#VRML V2.0 utf8\r\n# a comment\r\nTransform { # after brace\r\n"
            "  translation 1, 2, # inside a value\r\n 3\r\n"
            "  children [ # inside an MFNode\r\n Shape { geometry IndexedFaceSet { coord Coordinate {\r\n"
            "   point [ 0 0 0, # first ] still a comment\r\n 1 0 0, 0 1 0 ] } coordIndex [ 0 1 2 -1 ] } } ]\r\n}\r\n")
    s = vrml.parse(text, "c.wrl")
    t = s.nodes[0]
    assert t.fields["translation"] == (1.0, 2.0, 3.0)
    coord = t.fields["children"][0].fields["geometry"].fields["coord"]
    np.testing.assert_array_equal(coord.fields["point"], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_strings_multiline_and_escapes():
    s = parse('WorldInfo { title "say \\"hi\\"\\\\ and\nnext line" info [ "a", "b\\"c" ] }')
    w = s.nodes[0]
    assert w.fields["title"] == 'say "hi"\\ and\nnext line'
    assert w.fields["info"] == ["a", 'b"c']


def test_every_number_form():
    s = parse("Transform { translation .5 -1e-3 1.77E-4 scale +2 0x1F 1. }"
              " Switch { whichChoice 0x1F } Group { bboxSize -1 -1 -1 }")
    assert s.nodes[0].fields["translation"] == (0.5, -0.001, 0.000177)
    assert s.nodes[0].fields["scale"] == (2.0, 31.0, 1.0)
    assert s.nodes[1].fields["whichChoice"] == 31
    assert isinstance(s.nodes[1].fields["whichChoice"], int)


def test_mf_without_brackets_and_empty():
    s = parse("Coordinate { point 1 2 3 } IndexedFaceSet { coordIndex 4 } WorldInfo { info \"x\" }"
              " Group { children Shape {} } Group { children [] }")
    np.testing.assert_array_equal(s.nodes[0].fields["point"], [[1, 2, 3]])
    np.testing.assert_array_equal(s.nodes[1].fields["coordIndex"], [4])
    assert s.nodes[2].fields["info"] == ["x"]
    assert [n.type for n in s.nodes[3].fields["children"]] == ["Shape"]
    assert s.nodes[4].fields["children"] == []


def test_hex_numbers_in_an_mf_array_take_the_slow_path():
    s = parse("IndexedFaceSet { coordIndex [ 0x0 0x1, 0x2 -1 ] }")
    np.testing.assert_array_equal(s.nodes[0].fields["coordIndex"], [0, 1, 2, -1])


def test_bool_null_and_sfnode():
    s = parse("Shape { appearance NULL geometry Box { size 1 2 3 } } DirectionalLight { on FALSE }")
    assert s.nodes[0].fields["appearance"] is None
    assert s.nodes[0].fields["geometry"].fields["size"] == (1.0, 2.0, 3.0)
    assert s.nodes[1].fields["on"] is False


def test_def_use_is_the_same_object():
    s = parse("DEF M Material { diffuseColor 1 0 0 }"
              " Shape { appearance Appearance { material USE M } }"
              " Shape { appearance Appearance { material USE M } }")
    m = s.defs["M"]
    assert s.nodes[1].fields["appearance"].fields["material"] is m
    assert s.nodes[2].fields["appearance"].fields["material"] is m


def test_proto_defaults_and_is():
    s = parse("PROTO Thing [ exposedField SFVec3f where 1 2 3 field MFString tags [ \"a\" ]"
              " eventIn SFBool poke ] { Transform { translation IS where children [] } }"
              " Thing { } Thing { where 4 5 6 }")
    p = s.protos["Thing"]
    assert [d.name for d in p.interface] == ["where", "tags", "poke"]
    body = p.body[0]
    assert body.fields["translation"] == scene.IsLink("where")
    a, b = s.nodes
    assert a.proto is p and a.get("where") == (1.0, 2.0, 3.0) and a.get("tags") == ["a"]
    assert b.get("where") == (4.0, 5.0, 6.0)


def test_proto_field_type_drives_the_value():
    with pytest.raises(VRMLSyntaxError) as e:
        parse("PROTO J [ exposedField SFVec3f center 0 0 0 ] { Group {} }\nJ { center 1 2 }")
    assert e.value.line == 3
    assert "field 'center' of J expects 3 floats, got 2" in str(e.value)


def test_externproto_is_kept_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="hanim_tools.exchange.vrml_reader"):
        s = parse('EXTERNPROTO Joint [ exposedField SFString name exposedField MFNode children ]'
                  ' [ "joint.wrl#Joint", "http://example.org/joint.wrl" ]\nJoint { name "l_hip" }')
    assert s.protos["Joint"].external
    assert s.protos["Joint"].urls == ["joint.wrl#Joint", "http://example.org/joint.wrl"]
    assert s.nodes[0].fields["name"] == "l_hip"
    assert any("EXTERNPROTO Joint is not fetched" in w for w in s.warnings)
    assert "EXTERNPROTO Joint is not fetched" in caplog.text


def test_routes():
    s = parse("DEF T TimeSensor {} DEF I OrientationInterpolator {}\n"
              "ROUTE T.fraction_changed TO I.set_fraction")
    assert s.routes == [scene.Route("T", "fraction_changed", "I", "set_fraction", 3)]


def test_script_with_declarations():
    s = parse('DEF T TimeSensor {}\nDEF S Script { field SFNode timer USE T field SFInt32 n 3'
              ' eventIn SFTime start eventOut SFRotation out_changed url "javascript: function start(){}" }')
    sc = s.defs["S"]
    assert [(d.access, d.type, d.name) for d in sc.interface] == [
        ("field", "SFNode", "timer"), ("field", "SFInt32", "n"),
        ("eventIn", "SFTime", "start"), ("eventOut", "SFRotation", "out_changed")]
    assert sc.interface[0].default is s.defs["T"]
    assert sc.interface[1].default == 3
    assert sc.fields["url"] == ["javascript: function start(){}"]


def test_unknown_node_types_are_generic_with_inferred_values():
    s = parse('Gizmo { size 1 2 3 label "x" on TRUE list [ 1 2 3 4 ] kids [ Group {} ] child NULL n 5 }')
    g = s.nodes[0]
    assert g.type == "Gizmo"
    assert g.fields["size"] == (1.0, 2.0, 3.0)
    assert g.fields["label"] == "x" and g.fields["on"] is True
    np.testing.assert_array_equal(g.fields["list"], [1, 2, 3, 4])
    assert g.fields["kids"][0].type == "Group"
    assert g.fields["child"] is None and g.fields["n"] == 5.0


def test_x3d_classic_header_and_statements():
    s = vrml.parse("#X3D V3.3 utf8\nPROFILE Immersive\nCOMPONENT H-Anim:1\nMETA \"title\" \"x\"\n"
                   "HAnimHumanoid { name \"h\" skeleton [ HAnimJoint { name \"humanoid_root\" } ] }", "h.x3dv")
    assert s.nodes[0].type == "HAnimHumanoid"
    assert s.nodes[0].fields["skeleton"][0].fields["name"] == "humanoid_root"


def test_gzip_files_are_decoded(andylow_text):
    data = gzip.compress(andylow_text.encode())
    assert decode(data, "AndyLow.wrl.gz") == andylow_text
    with pytest.raises(HanimError, match="damaged gzip"):
        decode(data[: len(data) // 2], "cut.wrl.gz")


def test_large_arrays_parse_fast_path_and_exactly():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-2, 2, (20000, 3)).round(6)
    body = ", ".join(" ".join(repr(v) for v in p) for p in pts.tolist())
    s = parse(f"Coordinate {{ point [ {body} ] }}")
    np.testing.assert_array_equal(s.nodes[0].fields["point"], pts)


@pytest.mark.parametrize("body, line, column, message", [
    ("Transform { translation 1 2 }", 2, 25, "field 'translation' of Transform expects 3 floats, got 2"),
    ("Transform {\n  translation 1 2 x\n}", 3, 15, "expects 3 floats, got 2"),
    ("Transform { children [ Shape { } ", 2, 34, "expected a node or ']'"),
    ("Group { foo 1 }", 2, 9, "Group has no field 'foo'"),
    ("Shape { appearance USE Nope }", 2, 24, "USE of undefined node name 'Nope'"),
    ('WorldInfo { title "open', 2, 19, "unterminated string"),
    ("Coordinate { point [ 1 2 3 4 ] }", 2, 20, "expects a multiple of 3 floats, got 4"),
    ("IndexedFaceSet { coordIndex [ 0 1 2.5 ] }", 2, 35, "expects an integer, got '2.5'"),
    ("Transform { rotation 0 1 0 }", 2, 22, "expects 4 floats, got 3"),
    ("ROUTE A.b B.c", 2, 11, "expected 'TO' in ROUTE"),
    ("Group { } }", 2, 11, "expected a node type, found '}'"),
    ("Group { children [ 1 ] }", 2, 20, "expected a node or ']' in field 'children' of Group"),
    ("Transform { translation 1 2 3 ' }", 2, 31, "unexpected character \"'\""),
])
def test_syntax_errors_name_file_line_column(body, line, column, message):
    with pytest.raises(VRMLSyntaxError) as e:
        parse(body)
    err = e.value
    assert message in str(err)
    assert (err.line, err.column) == (line, column), str(err)
    assert str(err).startswith(f"t.wrl:{line}:{column}: ")
    assert err.filename == "t.wrl"


def test_error_reports_found_and_expected():
    with pytest.raises(VRMLSyntaxError) as e:
        parse("Shape { geometry 5 }")
    assert e.value.found == "'5'"
    assert "a node or NULL" in e.value.expected


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_andylow_raises_only_the_parsers_error(andylow_text, data):
    """Random edits of a real file never escape as anything but VRMLSyntaxError."""
    text = andylow_text
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(text)))
        op = data.draw(st.sampled_from(["delete", "insert", "replace", "cut"]))
        junk = data.draw(st.text(alphabet=st.sampled_from(list('{}[]"#.,-+0x9eE\\ \nDEFUSEIS TO') + ["\x00", "é"]),
                                 min_size=1, max_size=4))
        if op == "delete":
            text = text[:pos] + text[pos + 1:]
        elif op == "insert":
            text = text[:pos] + junk + text[pos:]
        elif op == "replace":
            text = text[:pos] + junk + text[pos + len(junk):]
        else:
            text = text[:pos]
    try:
        vrml.parse(text, "m.wrl")
    except VRMLSyntaxError as err:
        assert err.line >= 1 and err.column >= 1


@pytest.mark.parametrize("body, message", [
    ("Switch { whichChoice 0xFFFFFFFFFFFF }", "outside the 32-bit integer range"),
    ("IndexedFaceSet { coordIndex [ 0 1 99999999999 ] }", "outside the 32-bit integer range"),
    ("Sphere { radius 1e999 }", "too large for a float"),
    ("Coordinate { point [ 0 0 1e999 ] }", "too large for a float"),
    ("Sphere { radius 0x" + "F" * 400 + " }", "too large for a float"),
])
def test_out_of_range_numbers_are_syntax_errors(body, message):
    with pytest.raises(VRMLSyntaxError, match=message):
        parse(body)


def test_hostile_nesting_depth_is_a_syntax_error():
    with pytest.raises(VRMLSyntaxError, match="nested too deeply"):
        parse("Group { children [ " * 5000)
