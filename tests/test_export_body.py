"""Exports of a body that moves: the root's translation in every format, the humanoid's own scale in
metres (BVH, glTF), a T-pose rest that keeps every segment where the model's rest puts it, foot End
Sites that point forward, and Unity's bone names. Checked with this file's own forward kinematics and
an independent BVH parser, not with the exporters' code."""

from __future__ import annotations

import copy
import dataclasses
import json
import struct
import subprocess

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.motion.clip import Clip
from hanim_tools.export import ExportOptions, export_clip, skeleton_of
from hanim_tools.errors import HanimError
from hanim_tools.skeleton import UNITY_BONES

from .helpers import BIN, andy


def _clip(h, frames: int = 60, rate: float = 30.0, walk: bool = True) -> Clip:
    """Every joint turning about its own axis, the root walking 1 m forward and bobbing (metres)."""
    names, parents, off = skeleton_of(h)
    t = np.arange(frames) / rate
    rng = np.random.default_rng(3)
    rot = np.zeros((frames, len(names), 4))
    for k in range(len(names)):
        axis = rng.normal(size=3)
        rot[:, k] = quat.from_axis_angle(np.tile(axis / np.linalg.norm(axis), (frames, 1)),
                                         0.4 * np.sin(2 * np.pi * 0.5 * t + k))
    move = np.stack([0.1 * np.sin(t), -0.05 * (1 - np.cos(3 * t)), t / t[-1]], axis=1) if walk else None
    return Clip(names, parents, rate, t, rot, move, np.array([0.0, 0.92, 0.0]))


def _bvh_world(text: str, frame: int) -> dict[str, np.ndarray]:
    """Each joint's world place at a frame of a BVH file, by this test's own reading of it (with the
    independent ``bvh`` package for the hierarchy and channels)."""
    from bvh import Bvh
    from scipy.spatial.transform import Rotation

    mocap = Bvh(text)
    out, rot = {}, {}
    for name in mocap.get_joints_names():
        parent = mocap.joint_parent(name)
        off = np.array(mocap.joint_offset(name), dtype=float)
        z, x, y = mocap.frame_joint_channels(frame, name, ["Zrotation", "Xrotation", "Yrotation"])
        r = Rotation.from_euler("ZXY", [z, x, y], degrees=True).as_matrix()
        if parent is None:
            out[name] = np.array(mocap.frame_joint_channels(frame, name, ["Xposition", "Yposition", "Zposition"]))
            rot[name] = r
        else:
            out[name] = out[parent.name] + rot[parent.name] @ off
            rot[name] = rot[parent.name] @ r
    return out


def _scaled(h, factor: float):
    """The humanoid in units 1/``factor`` of a metre: every joint and point times ``factor``, and the
    humanoid's own scale 1/``factor`` (as a file modelled in centimetres or inches says it)."""
    h = copy.deepcopy(h)
    for j in h.root.walk():
        j.translation = j.translation * factor
        if j.segment is not None:
            j.segment = j.segment.moved(np.diag([factor, factor, factor, 1.0]),
                                        [dataclasses.replace(m, points=m.points * factor) for m in j.segment.meshes],
                                        j.segment.sites)
    h.scale = (1.0 / factor,) * 3
    return h


def test_bvh_walks_the_root_and_writes_a_scaled_humanoid_in_metres():
    h = andy()
    clip = _clip(h)
    plain = export_clip(clip, h, "a.bvh").decode()
    inches = export_clip(clip, _scaled(h, 39.37), "a.bvh").decode()
    for f in (0, 29, 59):
        a, b = _bvh_world(plain, f), _bvh_world(inches, f)
        for name in a:
            np.testing.assert_allclose(b[name], a[name], atol=2e-5)
        # the root walks with the clip (Andy's hips stand as high as the clip's performer's)
        np.testing.assert_allclose(a["HumanoidRoot"], h.root.translation + clip.translation[f], atol=1e-6)
    # A humanoid half as tall walks half as far (its hips are half as high).
    small = _scaled(h, 0.5)
    small.scale = (1.0,) * 3
    half = _bvh_world(export_clip(clip, small, "a.bvh").decode(), 59)
    np.testing.assert_allclose(half["HumanoidRoot"], (h.root.translation + clip.translation[59]) / 2, atol=1e-5)


def test_a_tpose_rest_keeps_every_joint_where_the_model_rest_puts_it():
    h = andy()
    clip = _clip(h)
    model = export_clip(clip, h, "a.bvh").decode()
    tpose = export_clip(clip, h, "a.bvh", ExportOptions(rest="tpose")).decode()
    for f in (0, 17, 59):
        a, b = _bvh_world(model, f), _bvh_world(tpose, f)
        for name in a:
            np.testing.assert_allclose(b[name], a[name], atol=1e-4)
    from bvh import Bvh

    rest = Bvh(tpose)
    for side, sign in (("l", 1.0), ("r", -1.0)):  # at rest the arms are out to the sides, level
        for joint in (f"{side}_elbow", f"{side}_wrist"):
            off = np.array(rest.joint_offset(joint))
            assert sign * off[0] > 0.2 and abs(off[1]) < 0.02 * np.linalg.norm(off), (joint, off)
    assert Bvh(model).joint_offset("l_elbow")[1] < -0.2  # the model's own rest: arms down


def test_foot_end_sites_point_forward_and_unity_names_the_bones():
    text = export_clip(_clip(andy()), andy(), "a.bvh", ExportOptions(names="unity")).decode()
    lines = text.splitlines()
    for bone in ("LeftFoot", "RightFoot"):
        at = lines.index(next(x for x in lines if x.strip() == f"JOINT {bone}"))
        site = next(i for i in range(at, len(lines)) if lines[i].strip() == "End Site")
        x, y, z = map(float, lines[site + 2].split()[1:])
        assert z > 0.08 and z > abs(x), (bone, x, y, z)  # forward, to the toes
    from bvh import Bvh

    names = set(Bvh(text).get_joints_names())
    assert {"Hips", "Spine", "Head", "LeftUpperLeg", "RightLowerLeg", "LeftUpperArm", "RightHand"} <= names
    assert names <= set(UNITY_BONES.values())


def _glb(data: bytes):
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    binary = data[20 + n + 8:]

    def accessor(i):
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a["type"]]
        dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[a["componentType"]]
        return np.frombuffer(binary, dtype, a["count"] * width, v["byteOffset"]).reshape(a["count"], width)

    return doc, accessor


def _gltf_world(doc, accessor, frame: int) -> tuple[dict, list]:
    """Joint world matrices at keyframe ``frame`` (every sampler here has one key per frame) and the skinned
    mesh's vertices there (rigid skin: joint world ⊗ inverse bind ⊗ bind position)."""
    nodes = doc["nodes"]
    T = {k: np.array(n.get("translation", [0, 0, 0]), float) for k, n in enumerate(nodes)}
    R = {k: np.array(n.get("rotation", [0, 0, 0, 1]), float) for k, n in enumerate(nodes)}
    for ch in doc["animations"][0]["channels"]:
        v = accessor(doc["animations"][0]["samplers"][ch["sampler"]]["output"])[frame].astype(float)
        (T if ch["target"]["path"] == "translation" else R)[ch["target"]["node"]] = v
    world = {}

    def visit(k, parent):
        m = np.eye(4)
        m[:3, :3] = quat.to_matrix(R[k][[3, 0, 1, 2]])
        m[:3, 3] = T[k]
        world[k] = parent @ m
        for c in nodes[k].get("children", []):
            visit(c, world[k])

    visit(0, np.eye(4))
    skin = doc["skins"][0]
    ibm = accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    points = []
    for prim in doc["meshes"][0]["primitives"]:
        pos = accessor(prim["attributes"]["POSITION"]).astype(float)
        joint = accessor(prim["attributes"]["JOINTS_0"])[:, 0]
        for p, j in zip(pos, joint):
            jn = skin["joints"][j]
            points.append((world[jn] @ ibm[j] @ np.append(p, 1.0))[:3])
    return world, np.array(points)


def test_gltf_in_metres_walks_and_its_tpose_skins_as_the_model_rest_does():
    h = andy()
    clip = _clip(h, frames=10)
    plain = _glb(export_clip(clip, h, "a.glb"))
    scaled = _glb(export_clip(clip, _scaled(h, 100.0), "a.glb"))  # a humanoid in centimetres
    tpose = _glb(export_clip(clip, h, "a.glb", ExportOptions(rest="tpose", names="unity")))
    for f in (0, 9):
        wa, pa = _gltf_world(*plain, f)
        ws, ps = _gltf_world(*scaled, f)
        wt, pt = _gltf_world(*tpose, f)
        np.testing.assert_allclose(ps, pa, atol=2e-4)  # the same figure, in metres
        np.testing.assert_allclose(pt, pa, atol=2e-4)  # the T-pose bind skins to the same place
        np.testing.assert_allclose(wa[0][:3, 3], h.root.translation + clip.translation[f], atol=1e-5)
    height = np.ptp(_gltf_world(*scaled, 0)[1][:, 1])
    assert 1.5 < height < 1.9, height  # metres, not 175 units
    names = [n["name"] for n in tpose[0]["nodes"]]
    assert "Hips" in names and "LeftUpperArm" in names


def test_x3d_and_usd_walk_the_root_in_the_humanoids_own_units():
    pxr = pytest.importorskip("pxr")
    h = andy()
    clip = _clip(h, frames=12)
    stage_bytes = export_clip(clip, h, "a.usda")
    stage = pxr.Usd.Stage.CreateInMemory()
    stage.GetRootLayer().ImportFromString(stage_bytes.decode())
    anim = next(p for p in stage.Traverse() if p.GetTypeName() == "SkelAnimation")
    tr = pxr.UsdSkel.Animation(anim).GetTranslationsAttr()
    for f in (0, 11):
        got = np.array(tr.Get(clip.times[f] * clip.rate))[0]
        np.testing.assert_allclose(got, h.root.translation + clip.translation[f], atol=1e-5)
    from lxml import etree

    doc = etree.fromstring(export_clip(clip, h, "a.x3d"))
    motion = doc.find(".//HAnimMotion")
    assert motion.get("channels").startswith("6 Xposition Yposition Zposition")
    with pytest.raises(HanimError, match="BVH and glTF"):
        export_clip(clip, h, "a.x3d", ExportOptions(rest="tpose"))


def test_hanim_export_takes_the_options_on_the_command_line(tmp_path):
    from hanim_tools.marg import sim

    rec = sim.simulate(sim.builtin_motion("walk"), duration=6.0)
    npz = tmp_path / "walk.npz"
    np.savez(npz, **rec.save())
    out = tmp_path / "walk.bvh"
    done = subprocess.run([str(BIN / "hanim-export"), str(npz), "-o", str(out), "--rest", "tpose", "--names", "unity",
                           "-q"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    first, last = _bvh_world(out.read_text(), 0), _bvh_world(out.read_text(), len(rec.t) - 1)
    walked = last["Hips"] - first["Hips"]
    truth = rec.positions[-1, 0] - rec.positions[0, 0]
    np.testing.assert_allclose(walked, truth, atol=1e-4)  # the simulated walk's root, carried through
    done = subprocess.run([str(BIN / "hanim-export"), str(npz), "-o", str(tmp_path / "w.usda"), "--names", "unity"],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "BVH and glTF" in done.stderr
