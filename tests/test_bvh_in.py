"""BVH in: the reader (grammar, channels in any order, limits, one-line errors), the retargeting onto
H-Anim humanoids (names of the usual conventions, rest poses aligned by bone direction, the root's path
scaled), checked against the project's own BVH export read back, a BVH written by an independent library
(bvhio) from known rotations, and the captured clips of ../shared on Andy and on Nancy."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.humanoid.rebase import RebaseOptions, rebase
from hanim_tools.motion.bvh_reader import BvhError, guess_unit, parse_bvh
from hanim_tools.motion.clip import Clip
from hanim_tools.export import ExportOptions, export_clip
from hanim_tools.motion.retarget import canonical, pose_of, retarget, target_of

from .helpers import BIN, NANCY, SHARED, andy

BANDAI = SHARED / "data" / "motion" / "bandai"
CLIPS = sorted(BANDAI.glob("*.bvh")) if BANDAI.exists() else []


def _nancy():
    if not NANCY.exists():
        pytest.skip(f"{NANCY} is absent (it comes with ../shared, beside the checkout)")
    from hanim_tools import files

    return rebase(files.read_humanoid(NANCY), RebaseOptions(layout="local"))


def _clip_on(h, frames: int = 90, rate: float = 30.0, walk: bool = True) -> Clip:
    """test_export_body's clip on the humanoid (every joint turning, the root walking and bobbing), its rest
    root at the humanoid's own hip height, and a constant turn added so no joint rests at the identity."""
    from .test_export_body import _clip

    c = _clip(h, frames, rate, walk)
    c.rotations = quat.multiply(c.rotations, quat.from_axis_angle(np.array([0.3, 1.0, 0.2]), 0.1))
    c.rest_root = np.array([0.0, float(target_of(h).places[0][1]), 0.0])
    return c


def _parse(text: str):
    return parse_bvh(text, "t.bvh")


# -- the reader -------------------------------------------------------------------------------------------

SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 90 0
\tCHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
\tJOINT Left Up Leg {
\t\tOFFSET 10 -5 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -40 0
\t\t}
\t}
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 0
\t\tEnd Site { OFFSET 0 30 0 }
\t}
}
MOTION
Frames: 2
Frame Time: 0.04
1 90 3 10 20 30 40 50 60
1.5 91 4 0 0 90 0 0 0
"""


def test_channels_in_any_order_tabs_crlf_names_with_spaces_and_end_sites():
    for text in (SMALL, SMALL.replace("\n", "\r\n")):
        b = _parse(text)
        assert b.names == ["Hips", "Left Up Leg", "Spine"] and b.parents == [-1, 0, 0]
        assert b.channels[0][3:] == ("Yrotation", "Xrotation", "Zrotation") and b.channels[2] == ()
        assert b.frames == 2 and b.rate == pytest.approx(25.0)
        np.testing.assert_allclose(b.ends[1], [0, -40, 0])
        rot, place = b.local()
        # the root's position channels replace its offset; rotations multiply in the listed order
        np.testing.assert_allclose(place[0, 0], [1, 90, 3])
        ry, rx, rz = (quat.from_axis_angle(np.array(a, float), np.radians(d))
                      for a, d in (([0, 1, 0], 10), ([1, 0, 0], 20), ([0, 0, 1], 30)))
        want = quat.multiply(quat.multiply(ry, rx), rz)
        assert quat.angle_between(rot[0, 0], want) < 1e-12
        rx, ry, rz = (quat.from_axis_angle(np.array(a, float), np.radians(d))
                      for a, d in (([1, 0, 0], 40), ([0, 1, 0], 50), ([0, 0, 1], 60)))
        assert quat.angle_between(rot[0, 1], quat.multiply(quat.multiply(rx, ry), rz)) < 1e-12
        G, P = b.world()
        # frame 1: the root turned 90 degrees about z carries the leg's offset (10, -5, 0) to (5, 10, 0)
        np.testing.assert_allclose(P[1, 1], [1.5 + 5, 91 + 10, 4], atol=1e-9)


def test_a_skeleton_of_several_hundred_joints_reads_and_poses():
    n = 400
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation "
             "Xrotation Yrotation"]
    for k in range(1, n):
        lines += [f"JOINT j{k}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * n
    row = " ".join(["0"] * 6 + ["0 0 0"] * (n - 1))
    bend = " ".join(["0"] * 6 + ["0.1 0 0"] * (n - 1))
    lines += ["MOTION", "Frames: 2", "Frame Time: 0.01", row, bend]
    b = _parse("\n".join(lines) + "\n")
    assert len(b.names) == n and b.parents[-1] == n - 2
    G, P = b.world()
    assert P[0, -1, 1] == pytest.approx(n - 1)  # straight up at rest
    # bent 0.1 degree at each of 399 joints about z: the last joint's frame turned 39.9 degrees
    assert np.degrees(quat.angle_between(G[1, -1], quat.identity())) == pytest.approx(39.9, abs=1e-6)


@pytest.mark.parametrize("change, message", [
    (lambda s: s.replace("1.5 91 4 0 0 90 0 0 0", "1.5 91 4 0 0 90 0 0"), "t.bvh:25: frame 2 has 8 numbers where"),
    (lambda s: s.replace("1.5 91 4 0 0 90 0 0 0\n", ""), "t.bvh:24: the MOTION ends after 1 of the 2 frames"),
    (lambda s: s.replace("1.5 91 4 0 0 90", "1.5 91 4 0 nan 90"), "t.bvh:25: frame 2: channel 5 is not a finite"),
    (lambda s: s.replace("Frames: 2", "Frames: 99999999999"), "t.bvh:22: 99999999999 frames: more than the"),
    (lambda s: s.replace("Xrotation Yrotation Zrotation", "Xrotation Wrotation Zrotation"),
     "t.bvh:8: the CHANNELS of 'Left Up Leg': unknown channel 'Wrotation'"),
    (lambda s: s.replace("OFFSET 10 -5 0", "OFFSET 10 -5"), "t.bvh:7: the OFFSET of 'Left Up Leg' expects 3"),
    (lambda s: s.replace("MOTION", "MOTON"), "t.bvh:21: JOINT, End Site, '}' or MOTION expected, got 'MOTON'"),
    (lambda s: s.replace("}\nMOTION", "MOTION"), "t.bvh:19: the HIERARCHY ends with a joint still open"),
    (lambda s: s.replace("Frame Time: 0.04", "Frame Time: -1"), "t.bvh:23: 'Frame Time:' must be a positive"),
    (lambda s: s.replace("ROOT Hips", "ROOT Hips\n{\nOFFSET 0 0 0\n}\nROOT Two"), "only one ROOT is read"),
    (lambda s: s[:37], "t.bvh:4: the HIERARCHY ends with a joint still open"),
    (lambda s: s[:60], "t.bvh:5: the CHANNELS of 'Hips': unknown channel 'Y'"),
])
def test_bad_input_is_one_line_naming_the_file_and_line(change, message):
    with pytest.raises(BvhError) as exc:
        _parse(change(SMALL))
    assert message in str(exc.value) and "\n" not in str(exc.value)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400).map(lambda b: b.decode("latin-1")), st.integers(0, len(SMALL)))
def test_any_damage_to_a_file_is_a_bvh_error_or_a_file_never_a_traceback(junk, at):
    text = SMALL[:at] + junk + SMALL[at:]
    try:
        b = _parse(text)
    except BvhError as exc:
        assert str(exc).startswith("t.bvh")
    else:
        assert np.isfinite(b.motion).all() and b.motion.shape[1] == sum(len(c) for c in b.channels)


def test_the_unit_rule_reads_metres_centimetres_and_inches():
    h = andy()
    clip = _clip_on(h, frames=3)
    assert guess_unit(_parse(export_clip(clip, h, "a.bvh").decode())) == "m"
    assert guess_unit(_parse(export_clip(clip, h, "a.bvh", ExportOptions(unit="cm")).decode())) == "cm"
    inch = _parse(export_clip(clip, h, "a.bvh").decode())
    inch.offsets = inch.offsets / 0.0254
    assert guess_unit(inch) == "in"


# -- names ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, h11", [
    ("l_knee", "l_knee"), ("l_talocrural", "l_ankle"), ("humanoid_root", "HumanoidRoot"),
    ("LeftUpperLeg", "l_hip"), ("RightLowerArm", "r_elbow"), ("LeftShoulder", "l_sternoclavicular"),
    ("mixamorig:LeftUpLeg", "l_hip"), ("mixamorig:RightForeArm", "r_elbow"), ("mixamorig:LeftArm", "l_shoulder"),
    ("mixamorig:Hips", "HumanoidRoot"), ("mixamorig:Head", "skullbase"), ("mixamorig:LeftToeBase",
                                                                         "l_metatarsophalangeal_2"),
    ("LeftUpLeg", "l_hip"), ("RightLeg", "r_knee"), ("LHipJoint", None), ("LeftFoot", "l_ankle"),
    ("thigh.L", "l_hip"), ("shin.R", "r_knee"), ("upper_arm.L", "l_shoulder"), ("forearm.R", "r_elbow"),
    ("hand.L", "l_wrist"), ("foot.R", "r_ankle"),
    ("UpperLeg_L", "l_hip"), ("LowerLeg_R", "r_knee"), ("UpperArm_L", "l_shoulder"), ("Shoulder_R",
                                                                                      "r_sternoclavicular"),
    ("Hand_L", "l_wrist"), ("Toes_R", "r_metatarsophalangeal_2"), ("Hips", "HumanoidRoot"), ("joint_Root", None),
    ("Spine", None), ("Neck", None),
])
def test_joint_names_of_the_usual_conventions(name, h11):
    assert canonical(name) == h11


# -- read back what the project wrote ----------------------------------------------------------------------

def _worst(W1, W2) -> float:
    return float(np.degrees(quat.angle_between(W1, W2)).max())


@pytest.mark.parametrize("humanoid", ["andy", "nancy"])
@pytest.mark.parametrize("options", [ExportOptions(), ExportOptions(unit="cm"),
                                     ExportOptions(rest="tpose", names="unity")])
def test_the_projects_bvh_reads_back_to_the_same_world_orientations_and_root(humanoid, options):
    h = andy() if humanoid == "andy" else _nancy()
    tgt = target_of(h)
    clip = _clip_on(h)
    text = export_clip(clip, h, "a.bvh", options).decode()
    back, report = retarget(_parse(text), tgt)
    assert report.reference == "rest pose" and not report.inferred
    W0, P0 = pose_of(clip, tgt)
    W1, P1 = pose_of(back, tgt)
    assert _worst(W0, W1) < 0.01
    assert np.abs(P1[:, 0] - P0[:, 0]).max() < 1e-3
    assert np.abs(P1 - P0).max() < 1e-3


def test_a_map_file_drives_joints_the_tables_do_not_know(tmp_path):
    h = andy()
    clip = _clip_on(h, frames=10)
    text = export_clip(clip, h, "a.bvh").decode().replace("l_elbow", "Ellbogen_links")
    b = _parse(text)
    _, report = retarget(b, target_of(h))
    assert "l_elbow" in report.inferred and "Ellbogen_links" in report.dropped
    back, report = retarget(b, target_of(h), mapping={"l_elbow": "Ellbogen_links"})
    assert not report.inferred
    assert _worst(pose_of(back, target_of(h))[0], pose_of(clip, target_of(h))[0]) < 0.01
    with pytest.raises(HanimError, match="names 'Nope' for l_elbow, which the clip does not have"):
        retarget(b, target_of(h), mapping={"l_elbow": "Nope"})


# -- a BVH written by an independent library -------------------------------------------------------------

def test_a_bvh_written_by_bvhio_reads_back_to_the_rotations_it_was_given(tmp_path):
    """bvhio (its own Euler code) writes a Mixamo-named T-pose skeleton with a different rotation order on
    each joint from known quaternions; the reader gives those rotations back, and the retargeted Andy's
    bones point where bvhio's own forward kinematics puts the skeleton's."""
    bvhio = pytest.importorskip("bvhio")
    import glm
    from SpatialTransform import Pose

    orders = ["ZXY", "XYZ", "YZX", "ZYX", "XZY", "YXZ"]
    skel = [  # name, parent, offset (cm), a T-pose
        ("mixamorig:Hips", None, (0, 95, 0)),
        ("mixamorig:Spine", 0, (0, 10, 0)), ("mixamorig:Spine1", 1, (0, 15, 0)), ("mixamorig:Neck", 2, (0, 25, 0)),
        ("mixamorig:Head", 3, (0, 10, 0)),
        ("mixamorig:LeftShoulder", 2, (5, 20, 0)), ("mixamorig:LeftArm", 5, (12, 0, 0)),
        ("mixamorig:LeftForeArm", 6, (28, 0, 0)), ("mixamorig:LeftHand", 7, (26, 0, 0)),
        ("mixamorig:RightShoulder", 2, (-5, 20, 0)), ("mixamorig:RightArm", 9, (-12, 0, 0)),
        ("mixamorig:RightForeArm", 10, (-28, 0, 0)), ("mixamorig:RightHand", 11, (-26, 0, 0)),
        ("mixamorig:LeftUpLeg", 0, (9, -5, 0)), ("mixamorig:LeftLeg", 13, (0, -42, 0)),
        ("mixamorig:LeftFoot", 14, (0, -40, 0)), ("mixamorig:LeftToeBase", 15, (0, -6, 13)),
        ("mixamorig:RightUpLeg", 0, (-9, -5, 0)), ("mixamorig:RightLeg", 17, (0, -42, 0)),
        ("mixamorig:RightFoot", 18, (0, -40, 0)), ("mixamorig:RightToeBase", 19, (0, -6, 13)),
    ]
    T = 12
    rng = np.random.default_rng(3)
    known = np.zeros((T, len(skel), 4))
    joints = []
    for k, (name, parent, off) in enumerate(skel):
        j = bvhio.BvhJoint(name, glm.vec3(*off))
        order = orders[k % len(orders)]
        j.Channels = ([f"{a}position" for a in "XYZ"] if parent is None else []) + [f"{a}rotation" for a in order]
        j.EndSite = glm.vec3(0, 8, 0)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for f in range(T):
            q = quat.from_axis_angle(axis, 0.15 + 0.6 * np.sin(0.5 * f + k))
            known[f, k] = q
            pos = glm.vec3(3.0 * f, 95.0, 0.5 * f) if parent is None else glm.vec3(*off)
            j.Keyframes.append(Pose(pos, glm.quat(*q)))
        joints.append(j)
        if parent is not None:
            joints[parent].Children.append(j)
    path = tmp_path / "bvhio.bvh"
    bvhio.writeBvh(str(path), bvhio.BvhContainer(joints[0], T, 1 / 30), percision=9)
    b = parse_bvh(path.read_text(), path.name)
    assert [c for c in b.channels[1] if c.endswith("rotation")] == [f"{a}rotation" for a in orders[1]]
    rot, place = b.local()
    worst = max(float(np.degrees(quat.angle_between(rot[:, k], known[:, k])).max()) for k in range(len(skel)))
    assert worst < 1e-5
    np.testing.assert_allclose(place[:, 0], [[3.0 * f, 95.0, 0.5 * f] for f in range(T)], atol=1e-9)
    # bvhio's own forward kinematics: its hierarchy read back, world positions per frame
    root = bvhio.readAsHierarchy(str(path))
    h = andy()
    tgt = target_of(h)
    clip, report = retarget(b, tgt)
    assert report.reference == "rest pose" and report.unit == "cm"
    W, P = pose_of(clip, tgt)
    pairs = [("l_hip", "l_knee", "mixamorig:LeftUpLeg", "mixamorig:LeftLeg"),
             ("l_knee", "l_ankle", "mixamorig:LeftLeg", "mixamorig:LeftFoot"),
             ("r_shoulder", "r_elbow", "mixamorig:RightArm", "mixamorig:RightForeArm"),
             ("l_elbow", "l_wrist", "mixamorig:LeftForeArm", "mixamorig:LeftHand")]
    names = tgt.names
    worst = 0.0
    for f in range(T):
        root.loadPose(f)
        # glm's vectors are float32: taken as float64, the angle by atan2 (an arccos of a float32 dot is
        # only good to 0.02 degrees)
        world = {j.Name: np.array(j.PositionWorld, dtype=float) for j, _, _ in root.layout()}
        for a, c, sa, sc in pairs:
            d_t = P[f, names.index(c)] - P[f, names.index(a)]
            d_s = world[sc] - world[sa]
            worst = max(worst, float(np.degrees(np.arctan2(np.linalg.norm(np.cross(d_t, d_s)), np.dot(d_t, d_s)))))
    assert worst < 0.01, worst


# -- captured motion ---------------------------------------------------------------------------------------

@pytest.mark.skipif(not CLIPS, reason=f"{BANDAI} is absent (it comes with ../shared, beside the checkout)")
@pytest.mark.parametrize("humanoid", ["andy", "nancy"])
def test_each_captured_clip_plays_on_andy_and_nancy_as_the_capture_moves(humanoid):
    """Feet below the knees wherever the capture has them so (a run's back kick lifts the ankle above the
    knee in the capture itself), each shin's height span the capture's scaled by leg length, the head
    above the shoulders on every frame, the root's path the capture's scaled, the feet on the floor."""
    h = andy() if humanoid == "andy" else _nancy()
    tgt = target_of(h)
    n = tgt.h11
    for path in CLIPS:
        b = parse_bvh(path.read_text(), path.name)
        clip, report = retarget(b, tgt)
        assert report.unit == "cm" and report.reference.startswith("frame")
        assert {"l_hip", "r_knee", "l_ankle", "skullbase", "l_shoulder", "r_wrist"} <= {t for t, _ in report.matched}
        G, S = b.world()
        W, P = pose_of(clip, tgt)
        sn = b.names
        for side, s in (("l", "L"), ("r", "R")):
            shin_t = P[:, n.index(f"{side}_knee"), 1] - P[:, n.index(f"{side}_ankle"), 1]
            shin_s = S[:, sn.index(f"LowerLeg_{s}"), 1] - S[:, sn.index(f"Foot_{s}"), 1]
            len_t = np.linalg.norm(tgt.places[n.index(f"{side}_ankle")] - tgt.places[n.index(f"{side}_knee")])
            len_s = np.linalg.norm(b.offsets[sn.index(f"Foot_{s}")])
            # the shin's direction is the capture's: its rise is the capture's times the length ratio
            np.testing.assert_allclose(shin_t, shin_s * len_t / len_s, atol=0.01)
            assert np.all((shin_t > 0) == (shin_s > 0))
            if "run" not in path.name:
                assert shin_t.min() > 0.1, path.name
        head = P[:, n.index("skullbase"), 1] - np.maximum(P[:, n.index("l_shoulder"), 1], P[:, n.index("r_shoulder"), 1])
        assert head.min() > 0.02, path.name
        # the root's horizontal path is the capture's, scaled by leg length
        src_root = S[:, sn.index("Hips")] * 0.01
        np.testing.assert_allclose(P[:, 0, [0, 2]], src_root[:, [0, 2]] * report.scale / 0.01, atol=1e-6)
        ankles = P[:, [n.index("l_ankle"), n.index("r_ankle")], 1]
        assert 0.0 < ankles.min() < 0.25, path.name  # an ankle's height over the floor, never below it


@pytest.mark.skipif(not CLIPS, reason=f"{BANDAI} is absent (it comes with ../shared, beside the checkout)")
def test_the_left_arm_raise_raises_the_left_arm():
    clip_path = next(p for p in CLIPS if "raise-up-left-hand" in p.name)
    h = andy()
    tgt = target_of(h)
    clip, _ = retarget(parse_bvh(clip_path.read_text(), clip_path.name), tgt)
    _, P = pose_of(clip, tgt)
    n = tgt.names
    lift_l = P[:, n.index("l_wrist"), 1] - P[:, n.index("l_shoulder"), 1]
    lift_r = P[:, n.index("r_wrist"), 1] - P[:, n.index("r_shoulder"), 1]
    # the capture lifts its left hand 19 cm above the shoulder (an arm of 47 cm), the right one hangs
    assert lift_l.max() > 0.15 and lift_r.max() < -0.3
    assert lift_l[0] < -0.3  # from a hanging start


@pytest.mark.skipif(not CLIPS, reason=f"{BANDAI} is absent (it comes with ../shared, beside the checkout)")
def test_hanim_export_puts_a_captured_clip_on_nancy_in_every_format(tmp_path):
    walk = next(p for p in CLIPS if p.name.startswith("dataset-2_walk"))
    humanoid = str(NANCY) if NANCY.exists() else None
    outs = []
    for ext in (".x3d", ".usda", ".glb", ".bvh"):
        out = tmp_path / f"walk{ext}"
        cmd = [str(BIN / "hanim-export"), str(walk), "-o", str(out), "--report"]
        if humanoid and ext == ".x3d":
            cmd += ["--humanoid", humanoid]
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert out.stat().st_size > 10_000
        outs.append(r.stdout)
    assert "matched" in outs[0] and "dropped" in outs[0] and "UpperLeg_L" in outs[0]
    # the BVH written reads back onto Andy with its rest pose (the humanoid's own)
    again = parse_bvh((tmp_path / "walk.bvh").read_text(), "walk.bvh")
    _, report = retarget(again, target_of(andy()))
    assert report.reference == "rest pose" and not report.inferred


def test_hanim_export_refuses_a_broken_bvh_in_one_line(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text(SMALL.replace("1.5 91 4 0 0 90 0 0 0", "1.5 91 4 0 0 90 0 0"))
    r = subprocess.run([str(BIN / "hanim-export"), str(bad), "-o", str(tmp_path / "x.bvh")], capture_output=True,
                       text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == "hanim-export: error: bad.bvh:25: frame 2 has 8 numbers where the hierarchy's " \
                               "channels are 9"
    assert not (tmp_path / "x.bvh").exists()
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"l_hip": "Left Up Leg"}))
    ok = tmp_path / "ok.bvh"
    ok.write_text(SMALL)
    r = subprocess.run([str(BIN / "hanim-export"), str(ok), "-o", str(tmp_path / "x.bvh"), "--map", str(mapping),
                        "--report"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "l_hip <- Left Up Leg" in r.stdout


@pytest.mark.skipif(not CLIPS, reason=f"{BANDAI} is absent (it comes with ../shared, beside the checkout)")
def test_hanim_replay_serves_a_captured_clip_to_a_mutup_client(tmp_path):
    """hanim-replay walk.bvh: a MUTUP client gets the clip retargeted onto Andy, frame for frame."""
    from hanim_tools.recording.load import load_clip

    from .helpers import jsonl_of_replay

    clip_path = next(p for p in CLIPS if "raise-up-left-hand" in p.name)
    clip = load_clip(str(clip_path))
    lines = jsonl_of_replay(clip_path, 40, "--loop")  # looping: a client that joins late still gets 40
    assert len(lines) == 40
    state: dict = {}
    worst = 0.0
    for line in lines:
        state.update(line["set_rotation"])
        i = int(line["counter"]) % clip.frames
        for k, n in enumerate(clip.names):
            if "hanim_" + n in state:
                x, y, z, a = state["hanim_" + n]
                q = quat.from_axis_angle(np.array([x, y, z], dtype=float), float(a))
                worst = max(worst, float(np.degrees(quat.angle_between(q, clip.rotations[i, k]))))
    assert worst < 0.01, worst
