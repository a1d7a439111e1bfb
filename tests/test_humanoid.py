"""Extraction of the H-Anim model from scene graphs of several styles."""

from __future__ import annotations

import numpy as np
import pytest
from lxml import etree

from hanim_tools import scene
from hanim_tools.errors import HumanoidError
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid import model as humanoid
from hanim_tools.humanoid.rebase import RebaseOptions

from .helpers import x3d_world_points

BOX = "IndexedFaceSet { coord Coordinate { point [ 0 0 0, 1 0 0, 0 1 0, 0 0 1 ] } coordIndex [ 0 1 2 -1 0 2 3 -1 ] }"


def scene(body: str) -> scene.Scene:
    return vrml.parse("#VRML V2.0 utf8\n" + body, "t.wrl")


def test_native_hanim_nodes_in_vrml_syntax_and_transforms_baked():
    h = extract.from_scene(scene(f"""
    HAnimHumanoid {{ name "n" skeleton [
      HAnimJoint {{ name "humanoid_root" children [
        HAnimSegment {{ name "sacrum" children [
          Transform {{ translation 1 2 3 rotation 0 0 1 1.5707963267948966 scale 2 2 2 center 0 1 0
            children Shape {{ geometry {BOX} }} }} ] }} ] }} ] }}"""))
    assert h.root.name == "humanoid_root" and h.root.segment.name == "sacrum"
    pts = h.root.segment.points
    # T * C * R * S * -C on each point: p -> t + c + R(S(p - c)).
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    expected = np.array([1, 2, 3]) + np.array([0, 1, 0]) + (2 * (src - [0, 1, 0])) @ R.T
    np.testing.assert_allclose(pts, expected, atol=1e-12)


def test_joint_translations_of_the_source_are_baked_into_the_humanoid_frame():
    h = extract.from_scene(scene(f"""
    PROTO Joint [ exposedField SFString name "" exposedField SFVec3f translation 0 0 0
                  exposedField SFVec3f center 0 0 0 exposedField MFNode children [] ] {{ Group {{}} }}
    PROTO Segment [ exposedField SFString name "" exposedField MFNode children [] ] {{ Group {{}} }}
    PROTO Humanoid [ exposedField MFNode humanoidBody [] exposedField SFString name "" ] {{ Group {{}} }}
    Humanoid {{ name "h" humanoidBody Joint {{ name "HumanoidRoot" translation 0 1 0
      children [ Joint {{ name "l_hip" translation 0.1 0 0 children Segment {{ name "l_thigh"
        children Shape {{ geometry {BOX} }} }} }} ] }} }}"""))
    # As authored: the geometry is in the joint's frame, the translations are kept...
    np.testing.assert_allclose(h.joint("l_hip").segment.points[0], [0, 0, 0])
    np.testing.assert_allclose(h.joint("l_hip").translation, [0.1, 0, 0])
    # ...and baked into the humanoid frame for the rebase.
    b = humanoid.baked(h)
    np.testing.assert_allclose(b.joint("l_hip").segment.points[0], [0.1, 1, 0])
    np.testing.assert_allclose(b.joint("l_hip").center, [0.1, 1, 0])
    assert not b.joint("l_hip").translation.any()


def test_shared_geometry_stays_shared_where_it_can():
    text = f"""
    HAnimHumanoid {{ name "h" skeleton HAnimJoint {{ name "humanoid_root" children [
      HAnimSegment {{ name "a" children Shape {{ appearance DEF APP Appearance {{ material Material {{}} }}
                                                geometry DEF G {BOX} }} }}
      HAnimJoint {{ name "b_joint" center 0 5 0 children HAnimSegment {{ name "b"
        children Shape {{ appearance USE APP geometry USE G }} }} }} ] }} }}"""
    h = extract.from_scene(scene(text))
    centers = etree.fromstring(x3d.to_x3d(rebase.rebase(h, RebaseOptions(layout="centers"))))
    assert len(centers.findall(".//IndexedFaceSet[@DEF='G']")) == 1
    assert len(centers.findall(".//IndexedFaceSet[@USE='G']")) == 1
    local_bytes = x3d.to_x3d(rebase.rebase(h, RebaseOptions(layout="local", pivot="center")))
    local = etree.fromstring(local_bytes)
    # Shifted by different joints, the two copies differ, so they are written apart...
    assert len(local.findall(".//IndexedFaceSet[@USE]")) == 0
    assert len(local.findall(".//IndexedFaceSet")) == 2
    # ...while the appearance is still one node.
    assert len(local.findall(".//Appearance[@DEF='APP']")) == 1 and len(local.findall(".//Appearance[@USE='APP']")) == 1
    world = x3d_world_points(local_bytes)
    np.testing.assert_allclose(world["a"], world["b"])


def test_primitives_and_other_content_are_kept_as_they_are():
    """A primitive stays a primitive (measured by its tessellation, not replaced by it), and so do
    Text, ElevationGrid, sensors and Switch; each keeps the placement the Transforms above gave it."""
    h = extract.from_scene(scene(
        'HAnimHumanoid { skeleton HAnimJoint { name "humanoid_root" children HAnimSegment { name "s"'
        ' children [ Transform { translation 0 1 0 children Shape { geometry Sphere { radius 0.5 } } }'
        ' Shape { geometry Text { string "hi" } } Shape { geometry ElevationGrid { xDimension 2 zDimension 2 } }'
        ' TouchSensor { } Switch { whichChoice 0 choice Shape { geometry Box { } } } ] } } }'))
    seg = h.root.segment
    assert seg.meshes == [] and [k.node.type for k in seg.kept] == ["Shape", "Shape", "Shape", "TouchSensor", "Switch"]
    sphere = seg.kept[0]
    np.testing.assert_allclose(sphere.matrix[:3, 3], [0, 1, 0])
    assert sphere.node.fields["geometry"].type == "Sphere"
    np.testing.assert_allclose(np.linalg.norm(sphere.points - [0, 1, 0], axis=1), 0.5, atol=1e-9)
    assert len(seg.kept[1].points) == 0  # Text has no vertices to measure
    np.testing.assert_allclose(np.abs(seg.kept[4].points).max(axis=0), [1, 1, 1])  # the Box of the chosen child
    out = x3d.to_x3d(rebase.rebase(h)).decode()
    assert "<Sphere" in out and '<Text string="&quot;hi&quot;"/>' in out and "<TouchSensor" in out and "IndexedFaceSet" not in out


def test_sites_and_viewpoints():
    h = extract.from_scene(scene(
        'HAnimHumanoid { skeleton HAnimJoint { name "humanoid_root" children HAnimSegment { name "s"'
        f' children [ Shape {{ geometry {BOX} }} HAnimSite {{ name "s_tip_pt" translation 0 2 0 }} ] }} }}'
        ' viewpoints [ DEF Front Viewpoint { position 0 1 3 } ] }'))
    (site,) = h.root.segment.sites
    assert site.name == "s_tip_pt"
    np.testing.assert_allclose(site.translation, [0, 2, 0])
    assert [s.name for s in h.view_sites] == ["Front_view"]
    r = rebase.rebase(h)
    joint_pos = r.root.translation
    np.testing.assert_allclose(r.root.segment.sites[0].translation + joint_pos, [0, 2, 0])
    doc = etree.fromstring(x3d.to_x3d(r))
    assert doc.find(".//HAnimSite[@containerField='viewpoints']/Viewpoint[@DEF='Front']") is not None
    assert doc.find(".//HAnimSite[@USE='hanim_s_tip_pt'][@containerField='sites']") is not None


@pytest.mark.parametrize("body, message", [
    ("Group {}", "no H-Anim Humanoid found"),
    ('HAnimHumanoid { skeleton [ HAnimJoint { name "a" } HAnimJoint { name "b" } ] }', "2 root joints (a, b)"),
    ('HAnimHumanoid { skeleton HAnimJoint { children HAnimSegment {} } }', "Joint without a name"),
    ('HAnimHumanoid { skeleton HAnimJoint { name "r" children HAnimSegment { name "s" children Shape {'
     ' geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0 ] } coordIndex [ 0 5 -1 ] } } } } }',
     "refers to vertex 5 but Coordinate has 1 points"),
])
def test_unusable_humanoids_are_clear_errors(body, message):
    with pytest.raises(HumanoidError) as e:
        extract.from_scene(scene(body))
    assert message in str(e.value) and str(e.value).startswith("t.wrl")
