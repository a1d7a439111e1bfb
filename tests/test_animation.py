"""Nancy's behaviours play in the output exactly as in the input: for each TimeSensor, at several
fractions of its cycle, the interpolators it drives are evaluated (by this test's own evaluator) and
applied to the joints, and the world vertices of the converted humanoid equal the source's."""

from __future__ import annotations

import numpy as np
import pytest
from lxml import etree

from hanim_tools import quat
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract
from hanim_tools.humanoid.rebase import RebaseOptions, rebase

from .helpers import NANCY, element_matrix, floats


def interpolate(kind: str, key: np.ndarray, values: np.ndarray, f: float) -> np.ndarray:
    """VRML97/X3D interpolator semantics: piecewise linear (slerp for orientations) over ``key``
    (keys and values of different counts use their common count, as browsers do)."""
    n = min(len(key), len(values))
    key, values = key[:n], values[:n]
    if n == 1:
        return values[0]
    i = int(np.clip(np.searchsorted(key, f, side="right") - 1, 0, len(key) - 2))
    t = 0.0 if key[i + 1] == key[i] else float(np.clip((f - key[i]) / (key[i + 1] - key[i]), 0, 1))
    if kind == "OrientationInterpolator":
        a, b = (quat.from_axis_angle(values[k, :3], values[k, 3]) for k in (i, i + 1))
        return quat.to_axis_angle(quat.slerp(a, b, t))
    return values[i] + t * (values[i + 1] - values[i])


def _rows(values: np.ndarray, width: int) -> np.ndarray:
    """keyValue as rows of ``width``; a trailing incomplete value is ignored, as browsers do."""
    values = values.reshape(-1)
    return values[: len(values) // width * width].reshape(-1, width)


def source_pose(scene, timer: str, f: float):
    """{joint DEF: {field: value}} that ``timer``'s interpolators give at fraction ``f`` (VRML scene)."""
    interps = {r.to_node for r in scene.routes if r.from_node == timer and r.from_field == "fraction_changed"}
    pose: dict[str, dict] = {}
    for r in scene.routes:
        if r.from_node in interps and r.from_field == "value_changed":
            n = scene.defs[r.from_node]
            width = 4 if n.type == "OrientationInterpolator" else 3
            v = interpolate(n.type, np.asarray(n.get("key"), float), _rows(np.asarray(n.get("keyValue"), float),
                                                                           width), f)
            pose.setdefault(r.to_node, {})[r.to_field.removeprefix("set_")] = v
    return pose


def output_pose(root, timer: str, f: float):
    """The same from the written X3D, read with lxml alone."""
    defs = {el.get("DEF"): el for el in root.iter() if el.get("DEF")}
    routes = root.findall(".//ROUTE")
    interps = {r.get("toNode") for r in routes if r.get("fromNode") == timer and r.get("fromField") == "fraction_changed"}
    pose: dict[str, dict] = {}
    for r in routes:
        if r.get("fromNode") in interps and r.get("fromField") == "value_changed":
            el = defs[r.get("fromNode")]
            width = 4 if el.tag == "OrientationInterpolator" else 3
            v = interpolate(el.tag, floats(el.get("key"), ()), _rows(floats(el.get("keyValue"), ()), width), f)
            pose.setdefault(r.get("toNode"), {})[r.get("toField").removeprefix("set_")] = v
    return pose


def model_points(h, pose: dict) -> dict[str, np.ndarray]:
    """The source humanoid with the pose applied (joints by their source DEF): each segment's world
    vertices, and each joint's rigid motion shown on probe points fixed to it (``rigid:<name>``)."""
    by_def = {j.source_def: j for j in h.joints()}
    rest = h.world_matrices()
    rotations = {}
    saved = {}
    for d, fields in pose.items():
        j = by_def.get(d)
        if j is None:
            continue  # a ROUTE into something else (a displacer's weight)
        if "rotation" in fields:
            rotations[j.name] = tuple(fields["rotation"])
        if "translation" in fields:
            saved[j.name] = j.translation
            j.translation = np.asarray(fields["translation"], float)
    try:
        out = {h.joint(k).segment.name: v for k, v in h.world_points(rotations).items()}
        for name, M in h.world_matrices(rotations).items():
            W = M @ np.linalg.inv(rest[name])
            out["rigid:" + name] = _probes(h, rest[name], name) @ W[:3, :3].T + W[:3, 3]
        return out
    finally:
        for name, t in saved.items():
            h.joint(name).translation = t


def _probes(h, M_rest: np.ndarray, name: str) -> np.ndarray:
    """Four points fixed to a joint: its position and 0.1 m along each axis, in the humanoid frame at rest."""
    c = M_rest[:3, :3] @ h.joint(name).center + M_rest[:3, 3]
    return c + np.vstack([np.zeros(3), 0.1 * np.eye(3)])


def x3d_points(root, pose: dict) -> dict[str, np.ndarray]:
    """An X3D humanoid with the pose applied to its HAnimJoints by DEF (lxml alone): each segment's world
    vertices, and each joint's rigid motion (posed against rest) on probe points about its position."""
    hum = root.find(".//HAnimHumanoid")
    defs = {el.get("DEF"): el for el in root.iter() if el.get("DEF")}

    def matrices(p):
        mats, pts = {}, {}

        def walk(joint, M):
            fields = p.get(joint.get("DEF"), {})
            el = etree.Element("HAnimJoint", {k: v for k, v in joint.attrib.items()})
            if "rotation" in fields:
                el.set("rotation", " ".join(map(str, fields["rotation"])))
            if "translation" in fields:
                el.set("translation", " ".join(map(str, fields["translation"])))
            M = M @ element_matrix(el)
            mats[joint.get("name")] = (M, floats(joint.get("center"), (0, 0, 0)))
            for c in joint:
                if c.tag == "HAnimSegment":
                    found = []
                    for shape in c.iter("Shape"):
                        for g in shape:
                            g = defs[g.get("USE")] if g.get("USE") else g
                            coord = g.find("Coordinate")
                            if coord is not None and shape.getparent() is c:
                                found.append(floats(coord.get("point"), ()).reshape(-1, 3))
                    p_ = np.concatenate(found) if found else np.zeros((0, 3))
                    pts[c.get("name")] = p_ @ M[:3, :3].T + M[:3, 3]
                elif c.tag == "HAnimJoint" and not c.get("USE"):
                    walk(c, M)

        for j in hum:
            if j.tag == "HAnimJoint" and j.get("containerField") == "skeleton":
                walk(j, np.eye(4))  # in the humanoid frame: its own transform is copied as it is
        return mats, pts

    rest, _ = matrices({})
    posed, out = matrices(pose)
    for name, (M, center) in posed.items():
        R, c = rest[name]
        W = M @ np.linalg.inv(R)
        probe = R[:3, :3] @ c + R[:3, 3] + np.vstack([np.zeros(3), 0.1 * np.eye(3)])
        out["rigid:" + name] = probe @ W[:3, :3].T + W[:3, 3]
    return out


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_nancys_behaviours_play_as_in_the_source(layout):
    if not NANCY.exists():
        pytest.skip(f"{NANCY} is absent (it comes with ../shared)")
    scene = vrml.parse(NANCY.read_text(encoding="utf-8", errors="replace"), NANCY.name)
    h = extract.from_scene(scene)
    # The joints must turn about the source's own pivots for its rotations to mean the same: the default
    # (--pivot auto) takes the centers a source sets (issue 22, item 4: with the ratio rule none played).
    out = x3d.to_x3d(rebase(h, RebaseOptions(layout=layout)))
    root = etree.fromstring(out)
    timers = [n.def_name for n in scene.defs.values() if n.type == "TimeSensor"]
    assert sorted(timers) == ["Jump_Time", "Run_Time", "Stand_Time", "Walk_Time"]
    checked = 0
    for timer in timers:
        for f in (0.0, 0.13, 0.5, 0.77, 1.0):
            src_pose, out_pose = source_pose(scene, timer, f), output_pose(root, timer, f)
            assert len(out_pose) == len(src_pose) > 10
            want, got = model_points(h, src_pose), x3d_points(root, out_pose)
            for seg, pts in want.items():
                np.testing.assert_allclose(got[seg], pts, atol=1e-6, err_msg=f"{timer} at {f}: {seg}")
                checked += 1
    assert checked > 4 * 5 * 10


ANIMATED = ["JoeKick.x3d", "KoreanCharacterMotionAnnexB01Jin.x3d", "gunner.wrl", "sarge.wrl", "nancy_h-anim.wrl"]


@pytest.mark.parametrize("name", ANIMATED)
def test_the_animated_corpus_plays_as_in_the_source(name):
    """Each animated corpus file: every TimeSensor's interpolators, at five fractions, place every
    segment vertex and every joint of the output where they place the source's (1e-6 m)."""
    import logging

    from hanim_tools import files

    from .helpers import CORPUS

    path = CORPUS / name
    if not path.exists():
        pytest.skip(f"{path} is absent (it comes with ../shared)")
    logging.disable(logging.WARNING)
    try:
        h = files.read_humanoid(path)
        if path.suffix == ".x3d":
            src = etree.fromstring(path.read_bytes())
            timers = [el.get("DEF") for el in src.iter("TimeSensor") if el.get("DEF")]
            pose_of = lambda t, f: output_pose(src, t, f)  # noqa: E731 - the same reading of the XML
        else:
            scene = vrml.parse(files.read_text(path), name)
            timers = [n.def_name for n in scene.defs.values() if n.type == "TimeSensor"]
            pose_of = lambda t, f: source_pose(scene, t, f)  # noqa: E731
        for layout in ("local", "centers"):
            root = etree.fromstring(x3d.to_x3d(rebase(h, RebaseOptions(layout=layout))))  # the default options
            moved = 0
            for timer in timers:
                for f in (0.0, 0.13, 0.5, 0.77, 1.0):
                    src_pose, out_pose = pose_of(timer, f), output_pose(root, timer, f)
                    joints = {j.source_def for j in h.joints()}
                    assert len(out_pose) == len(src_pose)
                    want, got = model_points(h, src_pose), x3d_points(root, out_pose)
                    for key, pts in want.items():
                        if key.startswith("rigid:") or len(got[key]):  # kept content moves with its joint
                            np.testing.assert_allclose(got[key], pts, atol=1e-6, err_msg=f"{timer} at {f}: {key}")
                    moved += sum(1 for d in src_pose if d in joints)
            assert moved > 0, f"{name}: no TimeSensor drives a joint"
    finally:
        logging.disable(logging.NOTSET)


ANIMATED_SMALL = """#VRML V2.0 utf8
PROTO Joint [ exposedField SFString name "" exposedField SFVec3f center 0 0 0
  exposedField SFVec3f translation 0 0 0 exposedField SFRotation rotation 0 0 1 0 exposedField MFNode children [] ]
  { Transform { center IS center translation IS translation rotation IS rotation children IS children } }
PROTO Segment [ exposedField SFString name "" exposedField MFNode children [] ] { Group { children IS children } }
PROTO Humanoid [ exposedField SFString name "" exposedField MFNode humanoidBody [] ]
  { Group { children IS humanoidBody } }
Humanoid { name "waver" humanoidBody [
  Joint { name "HumanoidRoot" center 0 1 0 children [
    Segment { name "sacrum" children [ Shape { geometry IndexedFaceSet {
      coord Coordinate { point [ -0.1 0.9 0, 0.1 0.9 0, 0 1.1 0 ] } coordIndex [ 0 1 2 -1 ] } } ] }
    DEF LS Joint { name "l_shoulder" center 0.2 1.4 0 children [
      Segment { name "l_upperarm" children [ Shape { geometry IndexedFaceSet {
        coord Coordinate { point [ 0.2 1.4 0, 0.25 1.1 0, 0.15 1.1 0 ] } coordIndex [ 0 1 2 -1 ] } } ] } ] } ] } ] }
DEF T TimeSensor { cycleInterval 2 loop TRUE }
DEF I OrientationInterpolator { key [ 0 1 ] keyValue [ 1 0 0 0, 1 0 0 1.57 ] }
ROUTE T.fraction_changed TO I.set_fraction
ROUTE I.value_changed TO LS.set_rotation
"""


def test_a_small_animated_humanoid_turns_about_its_own_center_with_the_default_options():
    """Issue 22, item 4: with the default options a joint animated about the center its file sets must turn
    about that center; the ratio rule puts it elsewhere (and --pivot ratio says so)."""
    scene = vrml.parse(ANIMATED_SMALL, "waver.wrl")
    h = extract.from_scene(scene)
    for layout in ("local", "centers"):
        root = etree.fromstring(x3d.to_x3d(rebase(h, RebaseOptions(layout=layout))))
        for f in (0.0, 0.5, 1.0):
            want = model_points(h, source_pose(scene, "T", f))
            got = x3d_points(root, output_pose(root, "T", f))
            np.testing.assert_allclose(got["l_upperarm"], want["l_upperarm"], atol=1e-6)
    ratio = etree.fromstring(x3d.to_x3d(rebase(h, RebaseOptions(pivot="ratio"))))
    assert not np.allclose(x3d_points(ratio, output_pose(ratio, "T", 1.0))["l_upperarm"],
                           model_points(h, source_pose(scene, "T", 1.0))["l_upperarm"], atol=1e-3)
