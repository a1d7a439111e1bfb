"""--inline embed: local Inline files (.wrl, .wrl.gz, .x3d) are read in place of their Inline nodes and
their geometry rebased with the segment's; cycles, depth, missing and remote files stay Inlines with
one warning per kind; --inline keep (the default) leaves every Inline as it is."""

from __future__ import annotations

import gzip
import logging
import os
import subprocess
from pathlib import Path

import numpy as np
from lxml import etree

from hanim_tools import files
from hanim_tools.exchange import inline
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid.rebase import RebaseOptions, rebase

from .helpers import H11, element_matrix, floats

BIN = Path(__file__).resolve().parents[1] / ".venv" / "bin"

MAIN = H11 + """DEF H Humanoid { name "h" humanoidBody [
  DEF HR Joint { name "HumanoidRoot" center 0 1 0 children [
    Segment { name "sacrum" children [
      Transform { translation 0 1 0 children Inline { url [ "http://example.org/x.wrl" "parts/hips.wrl" ] } }
    ] }
    DEF LH Joint { name "l_hip" center 0.1 0.9 0 children [
      Segment { name "l_thigh" children [ Inline { url "parts/thigh.x3d" } Inline { url "gone.wrl" } ] } ] }
  ] } ] }
"""
HIPS = """#VRML V2.0 utf8
Shape { geometry IndexedFaceSet { coord Coordinate { point [ -0.1 0 0, 0.1 0 0, 0 0.1 0 ] } coordIndex [ 0 1 2 -1 ] } }
Transform { translation 0 -0.05 0 children Inline { url "deeper/belt.wrl.gz" } }
Inline { url "../main.wrl" }
"""
BELT = """#VRML V2.0 utf8
Shape { geometry IndexedFaceSet { coord Coordinate { point [ -0.15 0 0, 0.15 0 0, 0 0 0.05 ] } coordIndex [ 0 1 2 -1 ] } }
"""
THIGH = """<X3D version="4.0"><Scene>
  <Shape><IndexedFaceSet coordIndex="0 1 2 -1"><Coordinate point="0.05 0.9 0 0.15 0.9 0 0.1 0.5 0"/></IndexedFaceSet></Shape>
</Scene></X3D>"""


def _tree(tmp_path: Path) -> Path:
    (tmp_path / "parts" / "deeper").mkdir(parents=True)
    main = tmp_path / "main.wrl"
    main.write_text(MAIN, encoding="utf-8")
    (tmp_path / "parts" / "hips.wrl").write_text(HIPS, encoding="utf-8")
    (tmp_path / "parts" / "deeper" / "belt.wrl.gz").write_bytes(gzip.compress(BELT.encode()))
    (tmp_path / "parts" / "thigh.x3d").write_text(THIGH, encoding="utf-8")
    return main


def _segment_points(data: bytes) -> dict[str, np.ndarray]:
    """Per segment, the world vertices of its IndexedFaceSets through joints and Transforms (lxml alone)."""
    root = etree.fromstring(data)
    out: dict[str, list] = {}

    def content(el, M, name):
        if el.tag == "Transform":
            M = M @ element_matrix(el)
        if el.tag in ("Transform", "Group"):
            for c in el:
                content(c, M, name)
        elif el.tag == "Shape":
            for g in el:
                c = g.find("Coordinate")
                if c is not None:
                    p = floats(c.get("point"), ()).reshape(-1, 3)
                    out[name].append(p @ M[:3, :3].T + M[:3, 3])

    def joint(el, M):
        M = M @ element_matrix(el)
        for c in el:
            if c.tag == "HAnimSegment":
                out.setdefault(c.get("name"), [])
                for cc in c:
                    content(cc, M, c.get("name"))
            elif c.tag == "HAnimJoint" and not c.get("USE"):
                joint(c, M)

    hum = root.find(".//HAnimHumanoid")
    for j in hum:
        if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton":
            joint(j, np.eye(4))
    return {k: np.concatenate(v) if v else np.zeros((0, 3)) for k, v in out.items()}


def test_embed_reads_local_inlines_and_rebases_their_geometry(tmp_path, caplog):
    main = _tree(tmp_path)
    with caplog.at_level(logging.WARNING):
        h = files.read_humanoid(main, inline="embed")
    for layout in ("local", "centers"):
        out = x3d.to_x3d(rebase(h, RebaseOptions(layout=layout)))
        assert b"<Inline" in out  # gone.wrl and the cycle back to main.wrl stay Inlines
        pts = _segment_points(out)
        # hips.wrl under the Transform (0 1 0), belt.wrl.gz under a further (0 -0.05 0), thigh.x3d as is.
        want_sacrum = np.array([[-0.1, 1, 0], [0.1, 1, 0], [0, 1.1, 0], [-0.15, 0.95, 0], [0.15, 0.95, 0],
                                [0, 0.95, 0.05]])
        np.testing.assert_allclose(np.sort(pts["sacrum"], axis=0), np.sort(want_sacrum, axis=0), atol=1e-9)
        np.testing.assert_allclose(pts["l_thigh"], [[0.05, 0.9, 0], [0.15, 0.9, 0], [0.1, 0.5, 0]], atol=1e-9)
    # The rebase measures the embedded geometry: by the ratio rule the thigh's joint moves to its connection
    # point (the default takes the center the file sets).
    assert not np.allclose(rebase(h, RebaseOptions(pivot="ratio")).joint("l_hip").translation, [0.1, -0.1, 0])
    text = caplog.text
    assert "1 Inline(s) that include themselves (a cycle) kept as Inline" in text and "main.wrl" in text
    assert "1 Inline(s) whose file is missing kept as Inline (the first: main.wrl:14 (gone.wrl))" in text


def test_keep_is_the_default_and_leaves_every_inline(tmp_path):
    main = _tree(tmp_path)
    out = x3d.to_x3d(rebase(files.read_humanoid(main)))
    urls = [el.get("url") for el in etree.fromstring(out).iter("Inline")]
    assert urls == ['"http://example.org/x.wrl" "parts/hips.wrl"', '"parts/thigh.x3d"', '"gone.wrl"']


def test_embed_is_depth_limited(tmp_path, caplog):
    main = tmp_path / "main.wrl"
    main.write_text(MAIN.replace('"parts/hips.wrl"', '"n0.wrl"'), encoding="utf-8")
    for k in range(inline.MAX_DEPTH + 3):
        (tmp_path / f"n{k}.wrl").write_text(f'#VRML V2.0 utf8\nInline {{ url "n{k + 1}.wrl" }}\n', encoding="utf-8")
    with caplog.at_level(logging.WARNING):
        files.read_humanoid(main, inline="embed")
    assert f"Inline(s) nested deeper than {inline.MAX_DEPTH} kept as Inline" in caplog.text


def test_hanim_rebase_inline_embed_on_the_command_line(tmp_path):
    main = _tree(tmp_path)
    out = tmp_path / "out.x3d"
    r = subprocess.run([str(BIN / "hanim-rebase"), str(main), "-o", str(out), "--inline", "embed"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "cycle" in r.stderr and "Traceback" not in r.stderr
    assert len(_segment_points(out.read_bytes())["sacrum"]) == 6


def _one_segment(tmp_path: Path, children: str) -> Path:
    main = tmp_path / "main.wrl"
    main.write_text(H11 + 'Humanoid { name "h" humanoidBody [ Joint { name "HumanoidRoot" center 0 1 0 children [\n'
                    f'  Segment {{ name "sacrum" children [ {children} ] }} ] }} ] }}\n', encoding="utf-8")
    return main


_TRI = "Shape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0, 0.1 0 0, 0 0.1 0 ] } coordIndex [ 0 1 2 -1 ] } }"


def _rebase_cli(main: Path, out: Path, *args, timeout: float = 60, env=None):
    return subprocess.run([str(BIN / "hanim-rebase"), str(main), "-o", str(out), *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


def test_an_inline_naming_a_fifo_is_kept_not_waited_for(tmp_path):
    """Issue 21, item 15: an Inline naming a FIFO hung for ever."""
    os.mkfifo(tmp_path / "pipe.wrl")
    main = _one_segment(tmp_path, 'Inline { url "pipe.wrl" }')
    r = _rebase_cli(main, tmp_path / "out.x3d", "--inline", "embed", timeout=30)
    assert r.returncode == 0 and "not a regular file kept as Inline" in r.stderr, r.stderr


def test_inlines_of_inlines_are_read_once_each_and_bounded_as_a_whole(tmp_path):
    """Six files of ten Inlines each of the next gave 93 s, 612 MB and 100 MB of output with 334,303 shapes
    (the shape limit was per file): each file is read once, and the ten Inlines share its nodes."""
    for k in range(1, 7):
        body = _TRI + (" ".join(f'Transform {{ translation {j} 0 0 children Inline {{ url "l{k + 1}.wrl" }} }}'
                                for j in range(10)) if k < 6 else "")
        (tmp_path / f"l{k}.wrl").write_text("#VRML V2.0 utf8\n" + body + "\n", encoding="utf-8")
    main = _one_segment(tmp_path, 'Inline { url "l1.wrl" }')
    reads: list[Path] = []

    def counting(path, **kw):
        reads.append(Path(path).name)
        return files.read_scene(path, **kw)

    graph = files.read_scene(main)[1]
    assert inline.embed(graph, main, counting, max_decompressed=1 << 20) == 51  # 1 + 5 x 10 Inline nodes
    assert sorted(reads) == [f"l{k}.wrl" for k in range(1, 7)]
    shapes = {id(n) for n in graph.walk() if n.type == "Shape"}
    assert len(shapes) == 6  # one per file: shared, as USE shares
    r = _rebase_cli(main, tmp_path / "out.x3d", "--inline", "embed", timeout=60)
    # 111,111 placements of 6 shapes: one clear error, or a file that keeps the sharing; never 100 MB
    assert "Traceback" not in r.stderr
    assert r.returncode == 2 or (tmp_path / "out.x3d").stat().st_size < 5_000_000, r.stderr


def test_the_decompression_limit_holds_across_every_inlined_file(tmp_path):
    """Eight small .gz Inlines of 400 MB each cost 30 s and 836 MB: the limit was per file."""
    filler = "#" + "x" * 1023 + "\n"
    for k in range(8):
        text = "#VRML V2.0 utf8\n" + filler * 3000 + _TRI + "\n"  # 3 MB each
        (tmp_path / f"part{k}.wrl.gz").write_bytes(gzip.compress(text.encode(), 9))
    main = _one_segment(tmp_path, " ".join(f'Inline {{ url "part{k}.wrl.gz" }}' for k in range(8)))
    r = _rebase_cli(main, tmp_path / "out.x3d", "--inline", "embed", "--max-decompressed", str(8 << 20))
    assert r.returncode == 0, r.stderr
    assert "decompression limit" in r.stderr or "not within the embedding's limits" in r.stderr
    kept = etree.parse(str(tmp_path / "out.x3d")).getroot().findall(".//Inline")
    assert len(kept) == 6  # two of 3 MB fit in 8 MiB with the main file; the other six stay Inlines


def test_embed_stays_inside_the_models_folder_unless_told(tmp_path):
    model, outside = tmp_path / "model", tmp_path / "elsewhere"
    model.mkdir()
    outside.mkdir()
    (outside / "secret.wrl").write_text("#VRML V2.0 utf8\n" + _TRI + "\n", encoding="utf-8")
    (model / "link.wrl").symlink_to(outside / "secret.wrl")
    (model / "inside.wrl").write_text("#VRML V2.0 utf8\n" + _TRI + "\n", encoding="utf-8")
    urls = ['"../elsewhere/secret.wrl"', f'"{(outside / "secret.wrl").as_uri()}"', '"link.wrl"', '"inside.wrl"']
    main = _one_segment(model, " ".join(f"Inline {{ url {u} }}" for u in urls))
    r = _rebase_cli(main, tmp_path / "out.x3d", "--inline", "embed")
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("reaches outside the model's folder") == 3  # a warning for each url refused
    assert len(etree.parse(str(tmp_path / "out.x3d")).getroot().findall(".//Inline")) == 3
    r = _rebase_cli(main, tmp_path / "any.x3d", "--inline", "embed-anywhere")
    assert r.returncode == 0 and not etree.parse(str(tmp_path / "any.x3d")).getroot().findall(".//Inline")
