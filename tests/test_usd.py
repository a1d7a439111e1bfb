"""USD output: UsdSkel structure, validation, and the same pose giving the same vertices as X3D."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hanim_tools.cli import rebase as rebase_cli
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid.rebase import RebaseOptions

from .helpers import ANDYLOW, GOLDEN, andy, make_skinned, x3d_world_points

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdSkel, UsdValidation  # noqa: E402

from hanim_tools.exchange.usd_writer import stage_from_humanoid, validate_stage  # noqa: E402

POSE = {  # several joints, nested ones included (shoulder -> elbow -> wrist, hip -> knee)
    "l_shoulder": (-1.0, 0.0, 0.0, np.pi / 2),
    "l_elbow": (0.0, 0.0, 1.0, 0.6),
    "l_wrist": (0.0, 1.0, 0.0, 0.4),
    "r_hip": (1.0, 0.2, 0.0, 0.5),
    "r_knee": (1.0, 0.0, 0.0, 0.8),
    "vl5": (0.0, 1.0, 0.0, 0.3),
    "HumanoidRoot": (0.0, 1.0, 0.0, -0.25),
}




def skinned_points(stage) -> dict[str, np.ndarray]:
    """Mesh name -> points skinned by usd-core at the stage's default time."""
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache.Populate(root, Usd.TraverseInstanceProxies())
    out = {}
    for binding in cache.ComputeSkelBindings(root, Usd.TraverseInstanceProxies()):
        skel_query = cache.GetSkelQuery(binding.GetSkeleton())
        xforms = skel_query.ComputeSkinningTransforms(Usd.TimeCode.Default())
        for target in binding.GetSkinningTargets():
            prim = target.GetPrim()
            points = UsdGeom.PointBased(prim).GetPointsAttr().Get()
            assert target.ComputeSkinnedPoints(xforms, points, Usd.TimeCode.Default())
            out[prim.GetName()] = np.array(points, dtype=float)
    return out


def test_stage_structure():
    stage = stage_from_humanoid(andy())
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    root = stage.GetDefaultPrim()
    assert root.GetPath() == Sdf.Path("/Andy") and root.IsA(UsdSkel.Root)
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Andy/Skeleton"))
    joints = list(skel.GetJointsAttr().Get())
    assert joints[:4] == ["HumanoidRoot", "HumanoidRoot/l_hip", "HumanoidRoot/l_hip/l_knee",
                          "HumanoidRoot/l_hip/l_knee/l_ankle"]
    assert list(skel.GetJointNamesAttr().Get())[10] == "l_elbow"
    rest = skel.GetRestTransformsAttr().Get()
    bind = skel.GetBindTransformsAttr().Get()
    np.testing.assert_allclose(rest[0].ExtractTranslation(), [0, 0.92, 0], atol=1e-12)
    np.testing.assert_allclose(rest[1].ExtractTranslation(), [0.095, -0.046, 0.005], atol=1e-12)
    np.testing.assert_allclose(bind[1].ExtractTranslation(), [0.095, 0.874, 0.005], atol=1e-12)
    mesh = stage.GetPrimAtPath("/Andy/Geometry/l_forearm")
    b = UsdSkel.BindingAPI(mesh)
    idx, w = b.GetJointIndicesPrimvar(), b.GetJointWeightsPrimvar()
    assert list(idx.Get()) == [10] and list(w.Get()) == [1.0]
    assert idx.GetElementSize() == 1 and w.GetElementSize() == 1
    mat = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()[0]
    shader = UsdShade.Shader(stage.GetPrimAtPath(mat.GetPath().AppendChild("PreviewSurface")))
    np.testing.assert_allclose(shader.GetInput("diffuseColor").Get(), [0.85, 0.25, 0.15], atol=1e-6)
    assert shader.GetInput("opacity").Get() == 1.0


def test_passes_every_usd_validator():
    stage = stage_from_humanoid(andy(), pose=POSE)
    assert len(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()) > 10
    assert validate_stage(stage) == []


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_rest_pose_skinning_equals_the_x3d_world_vertices(layout):
    h = andy(layout)
    usd = skinned_points(stage_from_humanoid(h))
    world = x3d_world_points(x3d.to_x3d(h))
    assert set(usd) == set(world)
    for name, pts in world.items():
        np.testing.assert_allclose(usd[name], pts, atol=1e-6, rtol=0)


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_a_pose_gives_the_same_vertices_in_usd_and_x3d(layout):
    h = andy(layout)
    usd = skinned_points(stage_from_humanoid(h, pose=POSE))
    world = x3d_world_points(x3d.to_x3d(h), POSE)
    rest = x3d_world_points(x3d.to_x3d(h))
    for name, pts in world.items():
        np.testing.assert_allclose(usd[name], pts, atol=1e-6, rtol=0)
    assert np.abs(world["l_hand"] - rest["l_hand"]).max() > 0.3  # the pose really moves things


def test_golden_andy_usda(tmp_path):
    """Regenerate with `make golden` after a deliberate change."""
    out = tmp_path / "Andy.usda"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(out)]) == 0
    assert out.read_bytes() == (GOLDEN / "Andy.usda").read_bytes()


def test_usdc_and_usd_outputs_open(tmp_path):
    for ext in ("usdc", "usd"):
        out = tmp_path / f"Andy.{ext}"
        assert rebase_cli.main([str(ANDYLOW), "-o", str(out)]) == 0
        assert out.read_bytes()[:8] == b"PXR-USDC"
        stage = Usd.Stage.Open(str(out))
        assert stage.GetDefaultPrim().GetName() == "Andy"


def test_pose_file_from_the_command_line(tmp_path, capsys):
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({k: list(v) for k, v in POSE.items()}))
    out = tmp_path / "posed.usda"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(out), "--pose", str(pose)]) == 0
    usd = skinned_points(Usd.Stage.Open(str(out)))
    world = x3d_world_points(x3d.to_x3d(andy()), POSE)
    np.testing.assert_allclose(usd["l_hand"], world["l_hand"], atol=1e-6)
    pose.write_text('{"l_tail": [0, 0, 1, 1]}')
    assert rebase_cli.main([str(ANDYLOW), "-o", str(out), "--pose", str(pose)]) == 2
    assert "does not have: l_tail" in capsys.readouterr().err


def test_motion_as_time_samples():
    h = andy()
    n = len(list(h.root.walk()))
    t = np.array([0.0, 0.5, 1.0])
    q = np.zeros((3, n, 4))
    q[..., 0] = 1.0
    q[2, 10] = (np.cos(0.5), np.sin(0.5), 0, 0)
    stage = stage_from_humanoid(h, motion=(t, q), fps=100.0)
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Andy/Animation"))
    assert anim.GetRotationsAttr().GetTimeSamples() == [0.0, 50.0, 100.0]
    assert stage.GetEndTimeCode() == 100.0
    assert validate_stage(stage) == []




def test_skinned_humanoid_to_usd_keeps_its_weights():
    h = make_skinned()
    stage = stage_from_humanoid(h, pose={"l_shoulder": (1.0, 0.0, 0.0, 0.5), "l_elbow": (1.0, 0.0, 0.0, 0.5)})
    assert validate_stage(stage) == []
    b = UsdSkel.BindingAPI(stage.GetPrimAtPath("/Andy/Geometry/skin_0"))
    assert b.GetJointIndicesPrimvar().GetElementSize() == 2
    assert b.GetJointIndicesPrimvar().GetInterpolation() == "vertex"
    skinned = skinned_points(stage)["skin_0"]
    # Linear blend skinning by hand: forearm vertices half shoulder, half elbow (both at rest + pose).
    mats_rest = h.world_matrices()
    mats_pose = h.world_matrices({"l_shoulder": (1.0, 0.0, 0.0, 0.5), "l_elbow": (1.0, 0.0, 0.0, 0.5)})
    fi = h.joint("l_elbow").skin_index
    p = h.skin.points[fi]
    ph = np.c_[p, np.ones(len(p))]
    expect = np.zeros((len(p), 3))
    for name in ("l_shoulder", "l_elbow"):
        K = mats_pose[name] @ np.linalg.inv(mats_rest[name])
        expect += 0.5 * (ph @ K.T)[:, :3]
    np.testing.assert_allclose(skinned[fi], expect, atol=1e-6)
    ri = h.joint("r_wrist").skin_index
    np.testing.assert_allclose(skinned[ri], h.skin.points[ri], atol=1e-6)  # unposed joints: unchanged


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_kept_primitives_are_tessellated_for_usd_with_their_flags(layout, caplog):
    """X3D keeps the Cylinder a Cylinder; USD, which binds meshes to joints, gets it tessellated,
    without the top it switched off, where it stood; Text, which USD cannot carry, is named."""
    from hanim_tools.exchange import vrml_reader as vrml

    body = ('#VRML V2.0 utf8\nHAnimHumanoid { skeleton HAnimJoint { name "humanoid_root" center 0 1 0 children '
            'HAnimSegment { name "pelvis" children [ Transform { translation 0.2 1 0 children Shape { geometry '
            'Cylinder { radius 0.1 height 0.4 top FALSE } } } Shape { geometry Text { string "x" } } ] } } }\n')
    h = rebase.rebase(extract.from_scene(vrml.parse(body, "cyl.wrl")), RebaseOptions(layout=layout))
    stage = stage_from_humanoid(h)
    (pts,) = skinned_points(stage).values()
    assert len(pts) == 34  # two rings of 16 and the two cap centres
    mesh = next(p for p in stage.Traverse() if p.GetTypeName() == "Mesh")
    from pxr import UsdGeom

    assert len(UsdGeom.Mesh(mesh).GetFaceVertexCountsAttr().Get()) == 48  # side and bottom, no top
    radial = np.hypot(pts[:32, 0] - 0.2, pts[:32, 2])
    np.testing.assert_allclose(radial, 0.1, atol=1e-6)
    np.testing.assert_allclose(sorted(set(np.round(pts[:, 1], 6))), [0.8, 1.2], atol=1e-6)
    assert any("1 Text not written to USD" in r.getMessage() for r in caplog.records)


LINES = """#VRML V2.0 utf8
HAnimHumanoid { name "sticks" skeleton HAnimJoint { name "humanoid_root" center 0 1 0 children [
  HAnimSegment { name "pelvis" children [
    Shape { geometry IndexedLineSet { coord Coordinate { point [ -0.1 1 0, 0.1 1 0, 0 1.2 0 ] }
                                      coordIndex [ 0 1 -1 1 2 0 -1 ] } }
    HAnimSite { name "pelvis_marker" translation 0 1.1 0.1 children [
      Transform { rotation 0 0 1 1.5708 children Shape { geometry IndexedLineSet {
        coord Coordinate { point [ 0 0 0, 0.05 0 0 ] } coordIndex [ 0 1 ] } } }
      Shape { geometry PointSet { coord Coordinate { point [ 0 0 0, 0 0.01 0 ] } } }
      Shape { geometry Text { string "tag" } } ] } ] }
  HAnimJoint { name "l_hip" center 0.1 0.9 0 children HAnimSegment { name "l_thigh" children
    Shape { geometry IndexedLineSet { coord Coordinate { point [ 0.1 0.9 0, 0.1 0.5 0 ] } coordIndex [ 0 1 ] } } } }
] } }
"""


def test_lines_points_and_site_markers_reach_usd_bound_to_their_joints(caplog):
    """Issue 22, item 2: a humanoid of line sets (a skeleton figure, axis markers under sites) got none of
    them in USD, with nothing said (73 pieces of point geometry missing in one real file)."""
    from hanim_tools.exchange import vrml_reader as vrml

    h = rebase.rebase(extract.from_scene(vrml.parse(LINES, "sticks.wrl")), RebaseOptions())
    stage = stage_from_humanoid(h)
    assert validate_stage(stage) == []
    curves = {p.GetName(): UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)}
    points = [UsdGeom.Points(p) for p in stage.Traverse() if p.IsA(UsdGeom.Points)]
    assert set(curves) == {"pelvis", "pelvis_1", "l_thigh"} and len(points) == 1
    assert list(curves["pelvis"].GetCurveVertexCountsAttr().Get()) == [2, 3]
    assert curves["pelvis"].GetTypeAttr().Get() == UsdGeom.Tokens.linear
    skinned = skinned_points(stage)  # at rest: where the X3D has them, in world space
    np.testing.assert_allclose(skinned["pelvis"], [[-0.1, 1, 0], [0.1, 1, 0], [0.1, 1, 0], [0, 1.2, 0], [-0.1, 1, 0]],
                               atol=1e-6)  # the two polylines, their points in order
    np.testing.assert_allclose(skinned["pelvis_1"], [[0, 1.1, 0.1], [0, 1.15, 0.1]], atol=1e-5)  # turned 90 degrees
    np.testing.assert_allclose(skinned["l_thigh"], [[0.1, 0.9, 0], [0.1, 0.5, 0]], atol=1e-6)
    assert any("1 Text under a Site not written to USD" in r.getMessage() for r in caplog.records)


def test_the_bundled_model_converts_to_usd_quietly_and_the_report_names_the_loss(tmp_path):
    """Issue 22, item 6: AndyLow to USD warned of its NavigationInfo and WorldInfo every time."""
    import subprocess

    from .helpers import BIN

    out = tmp_path / "Andy.usda"
    quiet = subprocess.run([str(BIN / "hanim-rebase"), str(ANDYLOW), "-o", str(out)], capture_output=True, text=True)
    assert quiet.returncode == 0 and quiet.stderr == ""
    told = subprocess.run([str(BIN / "hanim-rebase"), str(ANDYLOW), "-o", str(out), "--report", "-v"],
                          capture_output=True, text=True)
    assert "not in the USD: 1 NavigationInfo outside the humanoid" in told.stdout
    assert "WorldInfo outside the humanoid not written to USD" in told.stderr


def test_textures_are_named_once_per_kind(caplog):
    """"textures are not written to USD (appearance )" came 18 times for one file with an empty name."""
    from hanim_tools.exchange import vrml_reader as vrml

    shapes = " ".join(f'Transform {{ translation {k * 0.01} 1 0 children Shape {{ appearance Appearance {{ texture '
                      'ImageTexture { url "skin.png" } } geometry IndexedFaceSet { coord Coordinate { point '
                      '[ 0 0 0, 0.1 0 0, 0 0.1 0 ] } coordIndex [ 0 1 2 -1 ] } } }' for k in range(18))
    body = ('#VRML V2.0 utf8\nHAnimHumanoid { skeleton HAnimJoint { name "humanoid_root" center 0 1 0 children '
            f'HAnimSegment {{ name "pelvis" children [ {shapes} ] }} }} }}\n')
    stage_from_humanoid(rebase.rebase(extract.from_scene(vrml.parse(body, "tex.wrl")), RebaseOptions()))
    said = [r.getMessage() for r in caplog.records if "texture" in r.getMessage()]
    assert len(said) == 1 and "ImageTexture skin.png on 18 appearance(s)" in said[0]


def test_an_x3d_line_set_reaches_usd_as_curves(tmp_path):
    """Issue 22, item 2: LineSets (vertexCount) of real files were left out of USD (145 in one file)."""
    from hanim_tools import files as f

    x3d_text = ('<X3D profile="Immersive" version="4.0"><Scene><HAnimHumanoid name="ls" version="2.0">'
                '<HAnimJoint DEF="r" name="humanoid_root" center="0 1 0" containerField="skeleton">'
                '<HAnimSegment name="sacrum"><Shape><LineSet vertexCount="2 3">'
                '<Coordinate point="0 1 0 0.1 1 0 0 1.1 0 0.1 1.1 0 0 1.2 0"/></LineSet></Shape></HAnimSegment>'
                '</HAnimJoint><HAnimJoint USE="r" containerField="joints"/></HAnimHumanoid></Scene></X3D>')
    path = tmp_path / "ls.x3d"
    path.write_text(x3d_text, encoding="utf-8")
    h = rebase.rebase(f.read_humanoid(path), RebaseOptions())
    stage = stage_from_humanoid(h)
    (curves,) = [UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert list(curves.GetCurveVertexCountsAttr().Get()) == [2, 3]
    np.testing.assert_allclose(skinned_points(stage)[curves.GetPrim().GetName()][:, 1], [1, 1, 1.1, 1.1, 1.2],
                               atol=1e-6)
