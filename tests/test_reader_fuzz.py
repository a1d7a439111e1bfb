"""Every reader raises only the project's own errors: mutations of AndyLow, Nancy and the golden
Andy.x3d (hypothesis, derandomized so CI runs the same cases every time), through reading,
rebasing and writing. Also the reader findings of the hardening review, one by one."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hanim_tools import extract, vrml, x3d
from hanim_tools.errors import HanimError
from hanim_tools.files import READERS
from hanim_tools.rebase import rebase

from .conftest import ANDYLOW, GOLDEN, NANCY

_TOKENS = ["USE", "DEF A", "DEF A Group { children [ USE A ] }", "[", "]", "{", "}", "1e400", "-1e999",
           "99999999999", "0x7FFFFFFFFFFF", '"', "\\", "\x00", "NULL", "IS x", "PROTO", "ROUTE a.b TO c.d",
           "<", ">", "&", "&#0;", '"/>', "<Group>", "</Group>", 'USE="hanim_l_knee"', 'containerField="ccw"',
           'DEF="hanim_l_hip"', "nan", "inf", "-0", ",,,", "é", "\ufeff"]


def _read(text: str, name: str):
    head = text.lstrip("\ufeff \t\r\n")[:200]
    for _, test, reader in READERS:
        if test(head):
            return reader(text, name)
    raise AssertionError("unreachable")


def mutations(text: str):
    n = len(text)
    pos = st.integers(0, n)
    cut = st.tuples(pos, st.integers(1, 400)).map(lambda a: text[:a[0]] + text[a[0] + a[1]:])
    dup = st.tuples(pos, st.integers(1, 400)).map(lambda a: text[:a[0]] + text[a[0]:a[0] + a[1]] * 2 + text[a[0]:])
    ins = st.tuples(pos, st.sampled_from(_TOKENS)).map(lambda a: text[:a[0]] + " " + a[1] + " " + text[a[0]:])
    rep = st.tuples(pos, st.characters(codec="utf-8")).map(lambda a: text[:a[0]] + a[1] + text[a[0] + 1:])
    one = st.one_of(cut, dup, ins, rep)
    return st.lists(one, min_size=1, max_size=1).map(lambda xs: xs[0]) | st.tuples(ins, st.just(None)).map(
        lambda a: a[0])


def _check(text: str, name: str) -> None:
    try:
        h = _read(text, name)
        x3d.to_x3d(rebase(h))
    except HanimError:
        pass  # a clear error with file and line; anything else is a defect


def _fuzz(path, examples: int):
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    text = path.read_text(encoding="utf-8", errors="replace")

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mutations(text))
    def run(mutated):
        _check(mutated, path.name)

    run()


def test_mutated_andylow_raises_only_our_errors():
    _fuzz(ANDYLOW, 120)


def test_mutated_nancy_raises_only_our_errors():
    _fuzz(NANCY, 60)


def test_mutated_andy_x3d_raises_only_our_errors():
    _fuzz(GOLDEN / "Andy.x3d", 120)


_H11 = ('PROTO Humanoid [ field MFNode humanoidBody [] field SFString name "" ] { Group { children IS humanoidBody } }\n'
        'PROTO Joint [ field SFString name "" field SFVec3f center 0 0 0 field MFNode children [] ] '
        '{ Transform { children IS children } }\n'
        'PROTO Segment [ field SFString name "" field MFNode children [] ] { Group { children IS children } }\n')
_X3D = ('<?xml version="1.0" encoding="UTF-8"?>\n<X3D profile="Immersive" version="4.0"><Scene>\n'
        '<HAnimHumanoid name="h" version="2.0"><HAnimJoint name="humanoid_root" containerField="skeleton">'
        '<HAnimSegment name="pelvis">%s</HAnimSegment></HAnimJoint></HAnimHumanoid>\n</Scene></X3D>\n')
_TRI = '<Shape><IndexedFaceSet coordIndex="0 1 2 -1"><Coordinate point="0 0 0 1 0 0 0 1 0"/></IndexedFaceSet></Shape>'


@pytest.mark.parametrize("text, name, message", [
    ("#VRML V2.0 utf8\n" + _H11 + "DEF A Group { children [ USE A ] }\n", "cycle.wrl",
     r"cycle.wrl:5:\d+: USE A inside the node it names \(a cycle\)"),
    (_X3D % '<Group DEF="G"><Transform><Group USE="G"/></Transform></Group>', "cycle.x3d",
     r"cycle.x3d:3: USE G inside the node it names \(a cycle\)"),
    ("#VRML V2.0 utf8\n" + "Group { children [ " * 150 + "] }" * 150, "deep.wrl",
     rf"deep.wrl:2:\d+: nodes are nested too deeply \(more than {vrml.MAX_DEPTH}\)"),
    (_X3D % ("<Group>" * 150 + "</Group>" * 150), "deep.x3d",
     rf"deep.x3d:3: nodes are nested too deeply \(more than {vrml.MAX_DEPTH}\)"),
    (_X3D % '<Switch whichChoice="99999999999999999999999"/>', "int.x3d", r"int.x3d:3: attribute 'whichChoice'"),
    (_X3D % '<Switch whichChoice="4294967296"/>', "int32.x3d", r"int32.x3d:3: .*outside the 32-bit integer range"),
    (_X3D % _TRI.replace("<Coordinate ", '<Coordinate containerField="ccw" '), "cf.x3d",
     r"cf.x3d:3: containerField 'ccw' of Coordinate names a field of IndexedFaceSet that holds no node \(SFBool\)"),
    ("#VRML V2.0 utf8\n" + _H11 + 'Humanoid { humanoidBody [ Joint { name "HumanoidRoot" children [\n'
     'Joint { name "HumanoidRoot" } ] } ] }\n', "dupe.wrl",
     r"dupe.wrl:6: a second joint named 'HumanoidRoot' \(the first is at line 5\)"),
])
def test_reader_findings_are_one_line_errors_with_file_and_line(text, name, message):
    with pytest.raises(HanimError, match=message):
        _read(text, name)


def test_shared_groups_cannot_expand_without_bound():
    """30 doubly-shared groups: 2^30 shapes if expanded; refused in well under a second instead of
    running for minutes and gigabytes."""
    import time

    lines = ["#VRML V2.0 utf8", _H11,
             "DEF G0 Shape { geometry IndexedFaceSet { coord Coordinate { point [0 0 0, 1 0 0, 0 1 0] } "
             "coordIndex [0 1 2 -1] } }"]
    lines += [f"DEF G{k} Group {{ children [ USE G{k - 1} USE G{k - 1} ] }}" for k in range(1, 31)]
    lines.append('Humanoid { humanoidBody [ Joint { name "HumanoidRoot" children [ Segment { name "pelvis" '
                 'children [ USE G30 ] } ] } ] }')
    t0 = time.perf_counter()
    with pytest.raises(HanimError, match=f"expands the humanoid to more than {extract.MAX_SHAPES} shapes"):
        _read("\n".join(lines), "bomb.wrl")
    assert time.perf_counter() - t0 < 30  # bounded; measured well under a second
    # Sharing within the bound still converts, written back shared.
    small = [*lines[:3], *lines[3:3 + 6], lines[-1].replace("G30", "G6")]
    out = x3d.to_x3d(rebase(_read("\n".join(small), "ok.wrl"))).decode()
    assert out.count("<Coordinate") == 1 and out.count('<IndexedFaceSet USE="') == 63  # one geometry, 63 USEs
