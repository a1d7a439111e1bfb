"""The bundled AndyLow stand-in: regenerable, and built with the thesis's defect."""

from __future__ import annotations

import importlib.util

import numpy as np
import trimesh

from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.humanoid import extract
from hanim_tools.skeleton import ANDY15

from .helpers import ANDYLOW, ROOT


def test_committed_model_is_what_the_generator_writes(tmp_path):
    spec = importlib.util.spec_from_file_location("make_andylow", ROOT / "models" / "make_andylow.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "AndyLow.wrl"
    assert mod.main([str(out)]) == 0
    assert out.read_bytes() == ANDYLOW.read_bytes(), "run `make model` and commit models/AndyLow.wrl"


def test_structure_and_defect():
    scene = vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl")
    assert scene.header.startswith("#VRML V2.0 utf8")
    assert {"Joint", "Segment", "Humanoid", "Site"} <= set(scene.protos)
    joints = [n for n in scene.walk() if n.type == "Joint"]
    segments = [n for n in scene.walk() if n.type == "Segment"]
    assert sorted(j.fields["name"] for j in joints) == sorted(s.joint for s in ANDY15)
    assert sorted(s.fields["name"] for s in segments) == sorted(s.segment for s in ANDY15)
    for j in joints:  # the defect: every center left at the origin
        assert j.fields["center"] == (0.0, 0.0, 0.0)
    materials = [n for n in scene.walk() if n.type == "Material"]
    assert len(materials) == 15  # each segment its own material


def test_segments_are_closed_outward_meshes_in_the_default_pose():
    h = extract.from_scene(vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl"))
    allpts = []
    for j in h.root.walk():
        (mesh,) = j.segment.meshes
        assert mesh.kind == "IndexedFaceSet"
        faces = mesh.coord_index.reshape(-1, 4)
        assert np.all(faces[:, 3] == -1)
        tm = trimesh.Trimesh(mesh.points, faces[:, :3], process=False)
        assert tm.is_watertight and tm.is_winding_consistent, j.segment.name
        assert tm.volume > 0, f"{j.segment.name} faces point inward"
        allpts.append(mesh.points)
        if j.segment.name.startswith("l_"):
            assert mesh.points[:, 0].min() > 0  # left side is +x
        if j.segment.name.startswith("r_"):
            assert mesh.points[:, 0].max() < 0
    pts = np.concatenate(allpts)
    height = pts[:, 1].max() - pts[:, 1].min()
    assert 1.70 <= height <= 1.80 and pts[:, 1].min() == 0.0
    foot = h.joint("l_ankle").segment.points
    assert foot[:, 2].max() > 0.1 > -foot[:, 2].min()  # feet point forward: facing +z
    hand = h.joint("l_wrist").segment.points
    shoulder_y = h.joint("l_shoulder").segment.points[:, 1].max()
    assert hand[:, 1].max() < shoulder_y - 0.4 and hand[:, 0].max() < 0.3  # arms at the sides
