"""The rebase algorithm, the skeleton it builds, and rest-pose invariance."""

from __future__ import annotations

import numpy as np
import pytest

from hanim_tools.errors import RebaseError
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d
from hanim_tools.humanoid import extract, rebase
from hanim_tools.humanoid import model as humanoid
from hanim_tools.humanoid.rebase import RebaseOptions, connection_points, load_rig
from hanim_tools.skeleton import ANDY15, default_ratio

from .helpers import ANDYLOW, x3d_joint_positions, x3d_world_points


def load(path) -> humanoid.Humanoid:
    return extract.from_scene(vrml.parse(path.read_text(encoding="utf-8"), path.name))


def source_world(h: humanoid.Humanoid) -> dict[str, np.ndarray]:
    return {j.segment.name: j.segment.points for j in h.root.walk() if j.segment is not None}


def test_connection_point_cases():
    lo = np.array([[0.0, 0.46, -0.3], [-0.28, 0.5, 0.1]])
    hi = np.array([[0.2, 0.92, -0.1], [-0.19, 1.0, 0.3]])
    r = np.array([[0.5, 0.9, 0.25], [0.5, 0.1, 0.5]])
    got = connection_points(lo, hi, r)
    # Case 2 (|hi| >= |lo|): lo + length * ratio; case 1 (|hi| < |lo|): hi - length * ratio.
    expected = np.array([
        [0.0 + 0.2 * 0.5, 0.46 + 0.46 * 0.9, -0.1 - 0.2 * 0.25],
        [-0.19 - 0.09 * 0.5, 0.5 + 0.5 * 0.1, 0.1 + 0.2 * 0.5],
    ])
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_default_ratios_follow_the_thesis():
    assert default_ratio("pelvis") == (0.5, 0.5, 0.5)
    for seg in ("l_thigh", "r_calf", "l_hindfoot", "r_upperarm", "l_forearm", "r_hand"):
        assert default_ratio(seg) == (0.5, 0.9, 0.5), seg
    for seg in ("l5", "skull", "c7", "t1"):
        assert default_ratio(seg) == (0.5, 0.1, 0.5), seg


def test_andylow_has_the_thesis_skeleton():
    h = load(ANDYLOW)
    r = rebase.rebase(h)
    joints = r.joints()
    assert [j.name for j in joints] == [s.joint for s in ANDY15]
    for spec, j in zip(ANDY15, joints):
        assert j.segment is not None and j.segment.name == spec.segment
        assert (j.parent.name if j.parent else None) == spec.parent
    assert x3d.pose_order(r) == [s.joint for s in ANDY15]


def test_joint_positions_are_the_connection_points():
    h = load(ANDYLOW)
    thigh = h.joint("l_hip").segment.points
    lo, hi = thigh.min(axis=0), thigh.max(axis=0)
    hip = lo + (hi - lo) * np.array([0.5, 0.9, 0.5])  # all of l_thigh is case 2
    data = x3d.to_x3d(rebase.rebase(h))
    np.testing.assert_allclose(x3d_joint_positions(data)["l_hip"], hip, atol=1e-9)
    # The mirrored right thigh is case 1 along x.
    rthigh = h.joint("r_hip").segment.points
    rlo, rhi = rthigh.min(axis=0), rthigh.max(axis=0)
    assert abs(rhi[0]) < abs(rlo[0])
    assert x3d_joint_positions(data)["r_hip"][0] == pytest.approx(rhi[0] - (rhi[0] - rlo[0]) * 0.5, abs=1e-9)


def test_local_layout_nests_translations_and_zeroes_centers():
    r = rebase.rebase(load(ANDYLOW), RebaseOptions(layout="local"))
    mats = r.world_matrices()
    for j in r.joints():
        assert not j.center.any()
        parent_world = mats[j.parent.name][:3, 3] if j.parent else np.zeros(3)
        np.testing.assert_allclose(mats[j.name][:3, 3], parent_world + j.translation, atol=1e-12)
        # The segment's vertices are around its joint, the connection is its local origin.
        pts = j.segment.points
        assert np.all(pts.min(axis=0) <= 1e-12) and np.all(pts.max(axis=0) >= -1e-12)


def test_centers_layout_keeps_vertices_and_sets_centers():
    h = load(ANDYLOW)
    local = rebase.rebase(h, RebaseOptions(layout="local"))
    centers = rebase.rebase(h, RebaseOptions(layout="centers"))
    lw = local.world_matrices()
    for j in centers.joints():
        assert not j.translation.any()
        np.testing.assert_allclose(j.center, lw[j.name][:3, 3], atol=1e-12)
        np.testing.assert_array_equal(j.segment.points, h.joint(j.name).segment.points)


CASES = [("andylow", "local", "all"), ("andylow", "centers", "all"), ("nancy", "local", "all"),
         ("nancy", "centers", "all"), ("nancy", "local", "andy15"), ("nancy", "centers", "andy15")]


@pytest.mark.parametrize("model, layout, joints", CASES)
@pytest.mark.parametrize("pivot", ["ratio", "center"])
def test_rest_pose_invariance_through_the_x3d_file(model, layout, joints, pivot, request):
    """Every output vertex, placed through its joint chain at zero rotations, is the input vertex."""
    path = ANDYLOW if model == "andylow" else request.getfixturevalue("nancy_path")
    h = load(path)
    r = rebase.rebase(h, RebaseOptions(layout=layout, joints=joints, pivot=pivot))
    world = x3d_world_points(x3d.to_x3d(r))
    if joints == "all":
        expected = source_world(h)
        assert set(world) == set(expected)
        for name, pts in expected.items():
            np.testing.assert_allclose(world[name], pts, atol=1e-6, rtol=0, err_msg=name)
    else:
        got = np.concatenate([world[j.segment.name] for j in r.joints() if j.segment])
        want = np.concatenate(list(source_world(h).values()))
        assert len(got) == len(want)
        # Merged segments reorder vertices; compare as sorted rows.
        np.testing.assert_allclose(np.unique(got.round(7), axis=0), np.unique(want.round(7), axis=0), atol=2e-7)


def test_andylow_raw_coordinates_are_the_reference():
    """The source model is the file's own coordinates (AndyLow has no transforms)."""
    scene = vrml.parse(ANDYLOW.read_text(), "AndyLow.wrl")
    raw = {n.fields["name"]: n.fields["children"][0].fields["geometry"].fields["coord"].fields["point"]
           for n in scene.walk() if n.type == "Segment"}
    world = x3d_world_points(x3d.to_x3d(rebase.rebase(load(ANDYLOW))))
    assert len(raw) == 15
    for name, pts in raw.items():
        np.testing.assert_allclose(world[name], pts, atol=1e-6, rtol=0)


@pytest.mark.parametrize("layout", ["local", "centers"])
def test_rotating_the_elbow_turns_only_forearm_and_hand_about_the_elbow(layout):
    h = load(ANDYLOW)
    data = x3d.to_x3d(rebase.rebase(h, RebaseOptions(layout=layout)))
    rest = x3d_world_points(data)
    elbow = x3d_joint_positions(data)["l_elbow"]
    posed = x3d_world_points(data, {"l_elbow": (1.0, 0.0, 0.0, np.pi / 2)})
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float)
    for name in rest:
        if name in ("l_forearm", "l_hand"):
            expected = (rest[name] - elbow) @ R.T + elbow
            np.testing.assert_allclose(posed[name], expected, atol=1e-9)
            assert np.abs(posed[name] - rest[name]).max() > 0.05  # it really moved
        else:
            np.testing.assert_allclose(posed[name], rest[name], atol=1e-12)
    # The forearm hangs down (-y) from the elbow; +90 degrees about x takes -y to -z (backward).
    tip = posed["l_hand"][np.argmin(posed["l_hand"][:, 2])]
    assert elbow[2] - tip[2] > 0.3


def test_per_segment_ratios_move_the_joint():
    h = load(ANDYLOW)
    base = rebase.rebase(h).joint("l_knee").translation
    moved = rebase.rebase(h, RebaseOptions(ratios={"l_calf": (0.5, 0.5, 0.5)})).joint("l_knee").translation
    calf = h.joint("l_knee").segment.points
    length = calf[:, 1].max() - calf[:, 1].min()
    assert moved[1] - base[1] == pytest.approx(-0.4 * length, abs=1e-12)


def test_rig_file_toml_and_json():
    assert load_rig("[ratios]\nl_thigh = [0.5, 0.8, 0.5]\nskull = 0.2\n", "rig.toml") == {
        "l_thigh": (0.5, 0.8, 0.5), "skull": (0.5, 0.2, 0.5)}
    assert load_rig('{"ratios": {"l_hand": [0.4, 0.95, 0.5]}}', "rig.json") == {"l_hand": (0.4, 0.95, 0.5)}
    with pytest.raises(RebaseError, match="needs a table 'ratios'"):
        load_rig("x = 1", "rig.toml")
    with pytest.raises(RebaseError, match="cannot read rig file"):
        load_rig("[ratios", "rig.toml")
    with pytest.raises(RebaseError, match="must be a number or three numbers"):
        load_rig("[ratios]\nl_hand = [1, 2]", "rig.toml")


def test_bad_options_are_rebase_errors():
    with pytest.raises(RebaseError, match="three numbers in \\[0, 1\\]"):
        RebaseOptions(ratios={"l_hand": (0.5, 1.5, 0.5)})
    with pytest.raises(RebaseError, match="layout must be"):
        RebaseOptions(layout="nested")  # type: ignore[arg-type]
    with pytest.raises(RebaseError, match="segments the humanoid does not have: l_tail"):
        rebase.rebase(load(ANDYLOW), RebaseOptions(ratios={"l_tail": (0.5, 0.5, 0.5)}))


def test_pivot_center_uses_the_sources_centers(nancy_path):
    h = load(nancy_path)
    r = rebase.rebase(h, RebaseOptions(pivot="center", layout="centers"))
    scene = vrml.parse(nancy_path.read_text(), "nancy.wrl")
    for j in r.joints():
        np.testing.assert_allclose(j.center, scene.defs["hanim_" + j.name].fields["center"], atol=1e-12)


def test_andy15_reduction_of_nancy(nancy_path):
    h = load(nancy_path)
    r = rebase.rebase(h, RebaseOptions(joints="andy15"))
    joints = r.joints()
    assert [j.name for j in joints] == [s.joint for s in ANDY15]
    assert [j.segment.name for j in joints] == [s.segment for s in ANDY15]
    # sacroiliac's pelvis merges into HumanoidRoot; vl1 stands in for vl5 and takes vc4's neck (c4).
    assert r.joint("HumanoidRoot").segment.vertex_count == h.joint("sacroiliac").segment.vertex_count
    assert r.joint("vl5").segment.vertex_count == (
        h.joint("vl1").segment.vertex_count + h.joint("vc4").segment.vertex_count)
    total = sum(j.segment.vertex_count for j in h.root.walk() if j.segment)
    assert sum(j.segment.vertex_count for j in joints) == total


def test_andy15_reduction_needs_every_joint():
    h = load(ANDYLOW)
    elbow = h.joint("l_elbow")
    elbow.name = "l_elbow_joint"
    with pytest.raises(RebaseError, match="no joint for l_elbow"):
        rebase.rebase(h, RebaseOptions(joints="andy15"))


def test_hanim20_names():
    r = rebase.rebase(load(ANDYLOW), RebaseOptions(names="2.0"))
    names = [j.name for j in r.joints()]
    assert names[0] == "humanoid_root"
    assert "l_talocrural" in names and "r_radiocarpal" in names and "l_ankle" not in names
    data = x3d.to_x3d(r)
    assert b'DEF="hanim_humanoid_root"' in data and b'toNode="hanim_l_radiocarpal"' in data


def test_simulator_offsets_match_the_rebased_model():
    from hanim_tools.skeleton import ANDY15_OFFSETS

    r = rebase.rebase(load(ANDYLOW))
    got = np.array([j.translation for j in r.joints()])
    np.testing.assert_allclose(got, np.array(ANDY15_OFFSETS), atol=1e-9)
