"""X3D's triangle and quad sets are point geometry (issue 22, item 3): read in segments and as the skin
(a seamless skin exported from a BVH skeleton is an IndexedTriangleSet, and was refused), rebased,
written back as the node they were, and as faces in USD."""

from __future__ import annotations

import numpy as np
import pytest
from lxml import etree

from hanim_tools import files
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid.content import face_index
from hanim_tools.humanoid.rebase import RebaseOptions, rebase
from hanim_tools.scene import Node

from .helpers import x3d_schema

SETS = """<X3D profile="Immersive" version="4.0"><Scene>
<HAnimHumanoid name="tri" version="2.0">
 <HAnimJoint DEF="root" name="humanoid_root" center="0 1 0" containerField="skeleton">
  <HAnimSegment name="sacrum">
   <Shape><IndexedTriangleStripSet index="0 1 2 3 -1"><Coordinate point="0 1 0 0.1 1 0 0 1.1 0 0.1 1.1 0"/></IndexedTriangleStripSet></Shape>
   <Shape><TriangleFanSet fanCount="4"><Coordinate point="0 1 0.1 0.1 1 0.1 0.1 1.1 0.1 0 1.1 0.1"/></TriangleFanSet></Shape>
   <Shape><IndexedQuadSet index="0 1 2 3"><Coordinate point="0 1 0.2 0.1 1 0.2 0.1 1.1 0.2 0 1.1 0.2"/></IndexedQuadSet></Shape>
  </HAnimSegment>
  <HAnimJoint DEF="hip" name="l_hip" center="0.1 0.9 0"/>
 </HAnimJoint>
 <HAnimJoint USE="root" containerField="joints"/>
 <HAnimJoint USE="hip" containerField="joints"/>
 <Coordinate DEF="skinpts" containerField="skinCoord" point="0 0.5 0 0.2 0.5 0 0.2 0.9 0 0 0.9 0"/>
 <Shape containerField="skin"><IndexedTriangleSet index="0 1 2 0 2 3"><Coordinate USE="skinpts"/></IndexedTriangleSet></Shape>
</HAnimHumanoid></Scene></X3D>"""


def test_face_index_of_each_kind():
    def node(kind, **fields):
        n = Node(kind)
        n.fields.update(fields)
        return n

    assert face_index("TriangleSet", node("TriangleSet"), 6).tolist() == [0, 1, 2, -1, 3, 4, 5, -1]
    assert face_index("IndexedQuadSet", node("IndexedQuadSet", index=[3, 2, 1, 0]), 4).tolist() == [3, 2, 1, 0, -1]
    # strips keep one winding: the second triangle of 0 1 2 3 is 2 1 3
    assert face_index("IndexedTriangleStripSet", node("IndexedTriangleStripSet", index=[0, 1, 2, 3, -1, 4, 5, 6]),
                      7).tolist() == [0, 1, 2, -1, 2, 1, 3, -1, 4, 5, 6, -1]
    assert face_index("TriangleFanSet", node("TriangleFanSet", fanCount=[4, 3]), 7).tolist() == \
        [0, 1, 2, -1, 0, 2, 3, -1, 4, 5, 6, -1]


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_triangle_and_quad_sets_are_read_rebased_written_back_and_faced_in_usd(layout, tmp_path):
    src = tmp_path / "tri.x3d"
    src.write_text(SETS, encoding="utf-8")
    h = rebase(files.read_humanoid(src), RebaseOptions(layout=layout))
    assert h.skin is not None and [m.kind for m in h.skin.meshes] == ["IndexedTriangleSet"]
    seg = h.root.segment
    assert [m.kind for m in seg.meshes] == ["IndexedTriangleStripSet", "TriangleFanSet", "IndexedQuadSet"]
    out = x3d.to_x3d(h)
    root = etree.fromstring(out)
    x3d_schema("4.0").assertValid(root)
    strip = root.find(".//IndexedTriangleStripSet")
    assert strip.get("index") == "0 1 2 3 -1" and strip.get("coordIndex") is None
    assert root.find(".//TriangleFanSet").get("fanCount") == "4"
    assert root.find(".//IndexedTriangleSet").get("index") == "0 1 2 0 2 3"
    usd = tmp_path / "tri.usda"
    files.write_humanoid(h, str(usd))
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd))
    faces = {p.GetName(): list(UsdGeom.Mesh(p).GetFaceVertexCountsAttr().Get()) for p in stage.Traverse()
             if p.IsA(UsdGeom.Mesh)}
    assert faces == {"sacrum": [3, 3], "sacrum_1": [3, 3], "sacrum_2": [4], "skin_0": [3, 3]}


@pytest.mark.parametrize("ext", [".x3d", ".usda"])
def test_huge_counts_cost_no_more_than_the_points(tmp_path, ext):
    """Issue 31, item 9: fanCount="2147483647" (and a LineSet's vertexCount of 2^31-1, to USD) built a list
    of 2^31 Python ints: a MemoryError traceback after a minute. A count is of the points there are."""
    import subprocess
    import time

    from .helpers import BIN

    text = SETS.replace('fanCount="4"', 'fanCount="2147483647 5"').replace(
        '<Shape><IndexedQuadSet', '<Shape><LineSet vertexCount="2147483647"><Coordinate point="0 1 0 0 1.1 0"/>'
        '</LineSet></Shape><Shape><IndexedQuadSet')
    src = tmp_path / "huge.x3d"
    src.write_text(text)
    t0 = time.monotonic()
    r = subprocess.run([str(BIN / "hanim-rebase"), str(src), "-o", str(tmp_path / f"out{ext}")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert time.monotonic() - t0 < 60
    fan = Node("TriangleFanSet")
    fan.fields["fanCount"] = [2147483647]
    assert face_index("TriangleFanSet", fan, 4).tolist() == [0, 1, 2, -1, 0, 2, 3, -1]


def test_a_joint_far_beyond_any_humanoid_is_refused_in_one_line(tmp_path):
    """Issue 31, item 13: centers at +-3.4e38 with --pivot auto wrote -6.8e+38 to X3D and inf to USD, exit 0."""
    import subprocess

    from .helpers import BIN

    src = tmp_path / "far.x3d"
    src.write_text(SETS.replace('center="0 1 0"', 'center="3.4e38 -3.4e38 0"').replace(
        'center="0.1 0.9 0"', 'center="-3.4e38 0.9 0"'))
    for ext in (".x3d", ".usda"):
        out = tmp_path / f"out{ext}"
        r = subprocess.run([str(BIN / "hanim-rebase"), str(src), "-o", str(out)], capture_output=True, text=True)
        assert r.returncode == 2 and "beyond 1e+15 units" in r.stderr and len(r.stderr.splitlines()) == 1
        assert not out.exists()
