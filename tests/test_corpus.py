"""Real third-party humanoids (../shared/data/hanim/corpus, its README names each source): each
converts in both layouts, validates against the X3D 4.0 schema, puts every vertex and every
primitive where the source has it, and converts again to the same bytes."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from lxml import etree

from hanim_tools import files
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid.model import baked, transform_matrix
from hanim_tools.humanoid.primitives import PRIMITIVES
from hanim_tools.humanoid.rebase import RebaseOptions, rebase
from hanim_tools.skeleton import ANDY15

from .helpers import CORPUS, FILES, element_matrix, floats, x3d_schema


def _path(name):
    path = CORPUS / name
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    return path


def placed(data: bytes) -> tuple[dict[str, set], dict[str, list]]:
    """An X3D humanoid through lxml alone: per segment, the distinct world positions of its point
    geometry, and the world matrices of its primitives (joints, Transforms, Groups, Sites, USE)."""
    root = etree.fromstring(data)
    defs = {el.get("DEF"): el for el in root.iter() if el.get("DEF")}
    points: dict[str, set] = {}
    prims: dict[str, list] = {}

    def res(el):
        return defs[el.get("USE")] if el.get("USE") else el

    def content(el, M, name, seen):
        el = res(el)
        key = (id(el), M.tobytes())
        if key in seen:
            return
        seen.add(key)
        if el.tag in ("Transform", "HAnimSite"):
            M = M @ element_matrix(el)
        if el.tag in ("Transform", "Group", "HAnimSite", "Billboard", "Collision", "Anchor"):
            for c in el:
                content(c, M, name, seen)
        elif el.tag == "Shape":
            for g in map(res, el):
                if g.tag in PRIMITIVES:
                    prims[name].append((g.tag, M.round(6)))
                coord = g.find("Coordinate")
                if g.tag in ("IndexedFaceSet", "IndexedLineSet", "PointSet") and coord is not None:
                    p = floats(res(coord).get("point"), ()).reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
                    points[name].update(map(tuple, p.round(6)))

    def joint(el, M):
        M = M @ element_matrix(el)
        for c in el:
            if c.tag == "HAnimSegment" and not c.get("USE"):
                name = c.get("name")
                points.setdefault(name, set())
                prims.setdefault(name, [])
                seen: set = set()
                for cc in c:
                    content(cc, M, name, seen)
            elif c.tag == "HAnimJoint" and not c.get("USE"):
                joint(c, M)

    hum = root.find(".//HAnimHumanoid")
    for j in hum:
        if j.tag == "HAnimJoint" and j.get("containerField", "skeleton") == "skeleton" and not j.get("USE"):
            joint(j, element_matrix(hum))
    return points, prims


def model_placed(h) -> tuple[dict[str, set], dict[str, list]]:
    """The same from the model the readers made (for VRML97 sources), in the humanoid frame."""
    b = baked(h)
    points, prims = {}, {}
    for j in b.root.walk():
        if j.segment is None:
            continue
        s = j.segment
        points[s.name] = set(map(tuple, np.concatenate([m.points for m in s.meshes] or [np.zeros((0, 3))]).round(6)))
        prims[s.name] = []
        for node, M in [(k.node, k.matrix) for k in s.kept] + [
                (c, transform_matrix(t.translation, t.rotation)) for t in s.sites for c in t.children]:
            sub = placed_kept(node, M)
            points[s.name] |= sub[0]
            prims[s.name] += sub[1]
    return points, prims


def placed_kept(node, M):
    """Points and primitives of a kept scene subtree, by walking the scene graph (not the writer)."""
    from hanim_tools import scene
    from hanim_tools.humanoid.extract import _node_matrix

    pts, prims, seen = set(), [], set()
    stack = [(node, M)]
    while stack:
        n, m = stack.pop()
        if (id(n), m.tobytes()) in seen:
            continue
        seen.add((id(n), m.tobytes()))
        if n.type == "Transform":
            m = m @ _node_matrix(n)
        if n.type in ("Transform", "Group", "Billboard", "Collision", "Anchor"):
            stack.extend((c, m) for c in n.get("children") or [] if isinstance(c, scene.Node))
        elif n.type == "Shape":
            g = n.get("geometry")
            if isinstance(g, scene.Node) and g.type in PRIMITIVES:
                prims.append((g.type, m.round(6)))
    return pts, prims


def _same_primitives(a: list, b: list) -> bool:
    key = lambda p: (p[0], tuple(p[1].reshape(-1)))  # noqa: E731
    return len(a) == len(b) and all(x[0] == y[0] and np.allclose(x[1], y[1], atol=2e-6)
                                    for x, y in zip(sorted(a, key=key), sorted(b, key=key)))


@pytest.mark.parametrize("name", FILES)
def test_corpus_file_converts_valid_and_in_place(name, tmp_path):
    path = _path(name)
    logging.disable(logging.WARNING)
    try:
        h = files.read_humanoid(path)
        if path.suffix == ".x3d":
            src_points, src_prims = placed(path.read_bytes())
        else:
            src_points, src_prims = model_placed(h)
        schema = x3d_schema("4.0")
        for layout in ("local", "centers"):
            out = x3d.to_x3d(rebase(h, RebaseOptions(layout=layout)), x3d.X3DOptions(title="out.x3d"))
            doc = etree.fromstring(out)
            errors = [] if schema.validate(doc) else [e.message for e in schema.error_log]
            # The official 4.0 XSD does not yet allow HAnimSegment's Coordinate (a TODO in it), nor
            # HAnimJoint's displacers (ISO/IEC 19775-1 26.3.2 has them; JoeKick's own source uses them).
            assert all(_schema_gap(e) for e in errors), errors[:3]
            got_points, got_prims = placed(out)
            for seg, pts in src_points.items():
                assert seg in got_points
                a = np.array(sorted(pts)).reshape(-1, 3)
                b = np.array(sorted(got_points[seg])).reshape(-1, 3)
                assert a.shape == b.shape, (seg, a.shape, b.shape)
                np.testing.assert_allclose(a, b, atol=2e-6)
                assert _same_primitives(src_prims.get(seg, []), got_prims[seg]), seg
            # Converting the output again gives the same bytes.
            again = x3d.to_x3d(rebase(files.read_humanoid(_write(tmp_path, out)), RebaseOptions(layout=layout)),
                               x3d.X3DOptions(title="out.x3d"))
            assert again == out
    finally:
        logging.disable(logging.NOTSET)


def _schema_gap(message: str) -> bool:
    return ("Coordinate" in message and "HAnimSegment" in message) or (
        message.startswith("Element 'HAnimDisplacer'") and "HAnimJoint, HAnimSegment" in message)


def _write(tmp_path, data: bytes):
    p = tmp_path / "out.x3d"
    p.write_bytes(data)
    return p


def test_marvin_names_two_joints_alike_and_the_second_is_renamed(caplog):
    h = files.read_humanoid(_path("marvin_005.wrl"))
    names = [j.name for j in h.root.walk()]
    assert names.count("l_thumb1") == 1 and names.count("l_thumb1_2") == 1
    assert "marvin_005.wrl:935: a second joint named 'l_thumb1' (the first is at line 635) is renamed " \
           "'l_thumb1_2'" in caplog.text


@pytest.mark.parametrize("name", FILES)
def test_no_node_of_the_source_is_lost_without_its_reason(name):
    """Nodes counted by type in the source and the output (bench/bench_corpus.py counts them the
    same way for docs/benchmarks.md): a type with fewer out than in is one the rebase folds, and
    by no more than the source holds of it inside segments."""
    from bench.bench_corpus import REASONS, _in_segments, _xml_counts, source_counts

    path = _path(name)
    logging.disable(logging.WARNING)
    try:
        out = x3d.to_x3d(rebase(files.read_humanoid(path)), x3d.X3DOptions(script=False))
    finally:
        logging.disable(logging.NOTSET)
    cin, rin, pin = source_counts(path)
    cout, rout, pout = _xml_counts(etree.fromstring(out, etree.XMLParser(huge_tree=True)))
    assert (rout, pout) == (rin, pin)
    inside = _in_segments(path)
    lost = {k: cin[k] - cout[k] for k in cin if cout[k] < cin[k]}
    assert all(k in REASONS and n <= inside[k] for k, n in lost.items()), lost


@pytest.mark.parametrize("name", FILES)
def test_every_corpus_file_reduces_to_andy15(name, caplog):
    """Issue 22, item 5: 3 of the 13 were refused ("l_shoulder lies under HumanoidRoot, but l_shoulder
    belongs under vl5"; "no joint for HumanoidRoot"): the reduction follows the skeleton as it is, takes
    the file's root, and says once what differs from the thesis's hierarchy."""
    path = CORPUS / name
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    with caplog.at_level(logging.WARNING):
        r = rebase(files.read_humanoid(path), RebaseOptions(joints="andy15"))
    names = [j.name for j in r.root.walk()]
    assert names[0] == "HumanoidRoot" and sorted(names) == sorted(s.joint for s in ANDY15)
    schema = x3d_schema("4.0")
    errors = [] if schema.validate(etree.fromstring(x3d.to_x3d(r))) else [e.message for e in schema.error_log]
    assert all(_schema_gap(e) for e in errors), errors[:3]  # the official schema's known gaps only
    said = [m for m in caplog.messages if "differs from the thesis's" in m]
    assert len(said) <= 1


def test_a_humanoid_in_lods_reaches_usd_and_gltf(tmp_path):
    """Issue 32, item 4: marvin_005.wrl keeps its geometry in 36 LODs; USD got no mesh (one warning that -q
    hid) and glTF no mesh and no warning. The finest level of each now reaches both."""
    import json
    import struct
    import subprocess

    from pxr import Usd, UsdGeom

    from .helpers import BIN

    src = CORPUS / "marvin_005.wrl"
    if not src.exists():
        pytest.skip(f"{src} is absent (it comes with ../shared, beside the checkout)")
    usd = tmp_path / "m.usda"
    r = subprocess.run([str(BIN / "hanim-rebase"), str(src), "-o", str(usd), "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    stage = Usd.Stage.Open(str(usd))
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) >= 30 and sum(len(UsdGeom.Mesh(p).GetPointsAttr().Get()) for p in meshes) > 1000
    truth = tmp_path / "t.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--duration", "1", "--no-send", "--out", str(truth), "-q"]).returncode == 0
    glb = tmp_path / "m.glb"
    r = subprocess.run([str(BIN / "hanim-export"), str(truth), "--humanoid", str(src), "-o", str(glb)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    data = glb.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    assert doc.get("meshes") and len(doc["meshes"][0]["primitives"]) >= 30
