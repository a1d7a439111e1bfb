"""Every reader raises only the project's own errors: mutations of AndyLow, Nancy and the golden
Andy.x3d (hypothesis, derandomized so CI runs the same cases every time), through reading,
rebasing and writing. Also the reader findings of the hardening review, one by one."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.files import SCENES
from hanim_tools.humanoid import extract
from hanim_tools.humanoid.rebase import RebaseOptions, rebase

from .helpers import ANDYLOW, BIN, GOLDEN, NANCY

_TOKENS = ["USE", "DEF A", "DEF A Group { children [ USE A ] }", "[", "]", "{", "}", "1e400", "-1e999",
           "99999999999", "0x7FFFFFFFFFFF", '"', "\\", "\x00", "NULL", "IS x", "PROTO", "ROUTE a.b TO c.d",
           "<", ">", "&", "&#0;", '"/>', "<Group>", "</Group>", 'USE="hanim_l_knee"', 'containerField="ccw"',
           'DEF="hanim_l_hip"', "nan", "inf", "-0", ",,,", "é", "\ufeff"]


def _read(text: str, name: str):
    reader = SCENES.reader(name, text.lstrip("\ufeff \t\r\n")[:200])
    return reader.finish(reader.read(text, name))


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
])
def test_reader_findings_are_one_line_errors_with_file_and_line(text, name, message):
    with pytest.raises(HanimError, match=message):
        _read(text, name)


def test_a_second_joint_of_one_name_is_renamed_with_a_warning(caplog):
    text = ("#VRML V2.0 utf8\n" + _H11 + 'Humanoid { humanoidBody [ Joint { name "HumanoidRoot" children [\n'
            'Joint { name "HumanoidRoot" children [ Joint { name "HumanoidRoot" } ] } ] } ] }\n')
    h = _read(text, "dupe.wrl")
    assert [j.name for j in h.root.walk()] == ["HumanoidRoot", "HumanoidRoot_2", "HumanoidRoot_3"]
    assert "dupe.wrl:6: a second joint named 'HumanoidRoot' (the first is at line 5) is renamed " \
           "'HumanoidRoot_2'" in caplog.text


def _placed_points(data: bytes) -> dict[str, np.ndarray]:
    """Segment name -> the distinct world positions of its vertices in an X3D humanoid, through
    joints, Transforms, Groups and USE (an oracle on lxml alone, each placement once)."""
    from lxml import etree

    from .helpers import element_matrix, floats

    root = etree.fromstring(data)
    defs = {el.get("DEF"): el for el in root.iter() if el.get("DEF")}
    out: dict[str, set] = {}

    def content(el, M, name, seen):
        el = defs[el.get("USE")] if el.get("USE") else el
        key = (id(el), M.tobytes())
        if key in seen:
            return
        seen.add(key)
        if el.tag in ("Transform", "Group"):
            M = M @ element_matrix(el) if el.tag == "Transform" else M
            for c in el:
                content(c, M, name, seen)
        elif el.tag == "Shape":
            for g in el:
                g = defs[g.get("USE")] if g.get("USE") else g
                coord = g.find("Coordinate")
                if coord is not None:
                    coord = defs[coord.get("USE")] if coord.get("USE") else coord
                    p = floats(coord.get("point"), ()).reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
                    out[name].update(map(tuple, p.round(9)))

    def joint(el, M):
        M = M @ element_matrix(el)
        for c in el:
            if c.tag == "HAnimSegment":
                out.setdefault(c.get("name"), set())
                seen: set = set()
                for cc in c:
                    content(cc, M, c.get("name"), seen)
            elif c.tag == "HAnimJoint" and not c.get("USE"):
                joint(c, M)

    hum = root.find(".//HAnimHumanoid")
    for j in hum:
        if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton":
            joint(j, element_matrix(hum))
    return {k: np.array(sorted(v)) for k, v in out.items()}


def _bomb(levels: int, transforms: bool = False) -> str:
    lines = ["#VRML V2.0 utf8", _H11,
             "DEF G0 Shape { geometry IndexedFaceSet { coord Coordinate { point [0 0 0, 1 0 0, 0 1 0] } "
             "coordIndex [0 1 2 -1] } }"]
    for k in range(1, levels + 1):
        # Offsets of 2^k mm: every subset sums to its own placement.
        second = (f"Transform {{ translation 0 0 {0.001 * 2**k:.6f} children [ USE G{k - 1} ] }}" if transforms
                  else f"USE G{k - 1}")
        lines.append(f"DEF G{k} Group {{ children [ USE G{k - 1} {second} ] }}")
    lines.append('Humanoid { humanoidBody [ Joint { name "HumanoidRoot" center 0 1 0 children [ Segment { '
                 f'name "pelvis" children [ Transform {{ translation 0 1 0 children [ USE G{levels} ] }} ] }} ] }} ] }}')
    return "\n".join(lines)


def test_shared_groups_stay_shared():
    """The finding: 30 doubly-shared groups (2^30 shapes if expanded) ran for minutes and gigabytes.
    Now the shared content is kept as the scene has it: linear in the file, written back as DEF
    and USE, and its vertices stand where they stood, in both layouts and through a round trip."""
    import time

    t0 = time.perf_counter()
    h = _read(_bomb(30), "bomb.wrl")
    for layout in ("local", "centers"):
        out = x3d.to_x3d(rebase(h, RebaseOptions(layout=layout)))
        assert len(out) < 20_000 and out.count(b"<Shape") - out.count(b"<Shape USE=") == 1  # one shape, USEd
        got = _placed_points(out)["pelvis"]
        np.testing.assert_allclose(got, [[0, 1, 0], [0, 2, 0], [1, 1, 0]], atol=1e-9)
        again = x3d.to_x3d(rebase(_read(out.decode(), "bomb.x3d"), RebaseOptions(layout=layout)))
        assert again == out
    assert time.perf_counter() - t0 < 10  # measured: well under a second


def test_many_distinct_placements_of_a_shared_group():
    """A shared group under 2^k distinct Transforms: kept, measured by its distinct placements, and
    the rest pose reproduced placement for placement."""
    h = _read(_bomb(12, transforms=True), "placed.wrl")
    assert sum(len(j.segment.kept) for j in h.joints() if j.segment) >= 1
    want = np.unique(h.joint("HumanoidRoot").segment.points.round(9), axis=0)
    for layout in ("local", "centers"):
        got = _placed_points(x3d.to_x3d(rebase(h, RebaseOptions(layout=layout))))["pelvis"]
        np.testing.assert_allclose(got, want, atol=1e-9)
    assert len(want) == 3 * 2**12  # every placement of the triangle


def test_distinct_placements_past_the_bound_are_refused():
    with pytest.raises(HanimError, match=f"more than {extract.MAX_SHAPES} distinct placements"):
        _read(_bomb(19, transforms=True), "huge.wrl")


def _x3dj(scene) -> str:
    return json.dumps({"X3D": {"@profile": "Immersive", "@version": "4.0", "Scene": scene}})


def _x3dj_node(body) -> str:
    return _x3dj({"-children": [{"HAnimHumanoid": body}]})


_DEEP = '{"Transform": {"-children": [' * 300 + '{"Group": {}}' + "]}}" * 300
_HOSTILE_JSON = {  # issue 21, item 13: each ended in a traceback (TypeError, AttributeError, RecursionError, ...)
    "scene-a-list": (_x3dj([1, 2]), "Scene must be a JSON object"),
    "children-not-a-list": (_x3dj({"-children": 5}), "must be a JSON list"),
    "node-a-list": (_x3dj_node([1]), "HAnimHumanoid must be a JSON object"),
    "is-a-string": (_x3dj_node({"IS": "x"}), "IS must be a JSON object"),
    "field-not-a-list": (_x3dj_node({"field": 3}), "field must be a JSON list"),
    "field-entries-not-objects": (_x3dj_node({"field": [1]}), "field must be a JSON object"),
    "source-code-numbers": (_x3dj({"-children": [{"Script": {"#sourceCode": [1, 2]}}]}), "#sourceCode must be"),
    "value-an-object": (_x3dj_node({"@translation": {"a": 1}}), "translation: a field value must be"),
    "value-null": (_x3dj_node({"@name": None}), "not null"),
    "bad-node-name": (_x3dj({"-children": [{"Bad Tag<": {}}]}), "not a valid node name"),
    "bad-field-name": (_x3dj_node({"@na me": "x"}), "not a valid field name"),
    "nul-in-a-value": (_x3dj_node({"@name": "a\u0000b"}), "a character XML cannot carry"),
    "head-item-a-string": (json.dumps({"X3D": {"head": {"meta": ["x"]}, "Scene": {}}}), "head.meta must be"),
    "deep-nodes": (_x3dj({"-children": ["D"]}).replace('"D"', _DEEP), "nest more than 100 deep"),
    "deep-json": ('{"X3D": ' + "[" * 100000 + "]" * 100000 + "}", "nested too deep"),
    "digit-limit": ('{"X3D": {"@version": ' + "9" * 5000 + "}}", "digits"),
    "lists-too-deep": (_x3dj_node({"@translation": [[[1]]]}), "nested that deep"),
    "cdata-end": (_x3dj({"-children": [{"Script": {"#sourceCode": "a ]]> b"}}]}), "cannot carry"),
}


@pytest.mark.parametrize("case", sorted(_HOSTILE_JSON))
def test_hostile_x3d_json_is_one_clear_error(case, tmp_path):
    text, message = _HOSTILE_JSON[case]
    path = tmp_path / f"{case}.x3dj"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(HanimError, match=message):
        files.read_humanoid(str(path))


def test_hostile_x3d_json_gets_one_line_and_exit_2_from_hanim_rebase(tmp_path):
    for case in ("deep-json", "node-a-list", "bad-node-name"):
        path = tmp_path / f"{case}.x3dj"
        path.write_text(_HOSTILE_JSON[case][0], encoding="utf-8")
        done = subprocess.run([str(BIN / "hanim-rebase"), str(path), "-o", str(tmp_path / "out.x3d")],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert done.stderr.startswith(f"hanim-rebase: error: {path.name}") and not (tmp_path / "out.x3d").exists()


# A small process runs the command and reports its peak: on Linux a process's peak resident size
# starts from that of the process it was forked from, so measured from pytest's own child it would
# include pytest's hundreds of megabytes.
_RUNNER = ("import os, subprocess, sys\n"
           "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
           "_, status, usage = os.wait4(p.pid, 0)\n"
           "print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)\n")


def _peak_rss_mb(args, **kw) -> tuple[int, float, str]:
    """Run a command; its exit status, its peak resident memory (MB) and its stderr."""
    done = subprocess.run([sys.executable, "-c", _RUNNER, *args], capture_output=True, text=True, timeout=300, **kw)
    rc, kib = done.stdout.split()
    return int(rc), int(kib) / 1024, done.stderr


@pytest.mark.parametrize("kind", ["string-wrl", "string-x3dv", "points"])
def test_big_literals_take_memory_in_proportion_to_the_input(kind, tmp_path):
    """Issue 21, item 14: a 10 MB string literal needed 1.7 GB (VRML and ClassicVRML alike: the string
    pattern's alternation kept a backtracking mark per character); 3 million points in an 18 MB file
    needed 1.07 GB (the writer formatted every number at once)."""
    andy = ANDYLOW.read_text(encoding="utf-8")
    if kind == "points":
        pts = " ".join(f"{i % 10} {i % 7} {i % 3}," for i in range(3_000_000))
        text, bound = andy.replace("point [", "point [ " + pts, 1), 600  # float64 arrays alone are 72 MB
    elif kind == "string-wrl":
        text, bound = andy.replace("#VRML V2.0 utf8\n", '#VRML V2.0 utf8\nWorldInfo { info "' + "a" * 10_000_000
                                   + '" }\n', 1), 250
    else:
        text, bound = '#X3D V3.3 utf8\nPROFILE Immersive\nWorldInfo { info "' + "a" * 10_000_000 + '" }\n', 250
    path = tmp_path / ("big.x3dv" if kind == "string-x3dv" else "big.wrl")
    path.write_text(text, encoding="utf-8")
    rc, peak, err = _peak_rss_mb([str(BIN / "hanim-rebase"), str(path), "-o", str(tmp_path / "out.x3d")])
    assert rc == (2 if kind == "string-x3dv" else 0), err  # the ClassicVRML file holds no humanoid
    assert peak < bound, f"{peak:.0f} MB for a {len(text) / 1e6:.0f} MB input"


def test_an_input_that_is_not_a_regular_file_is_read_up_to_the_limit(tmp_path):
    """/dev/zero as the input ended in MemoryError at 3.7 GB."""
    rc, peak, err = _peak_rss_mb([str(BIN / "hanim-rebase"), "/dev/zero", "-o", str(tmp_path / "out.x3d")],
                                 env={**os.environ, "HANIM_MAX_DECOMPRESSED": str(8 << 20)})
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not a regular file" in err and peak < 200
