"""hanim-export: a clip on Andy as BVH (read back by the `bvh` package, an independent parser), X3D
(4.0 HAnimMotion and 3.3 interpolators, schema-valid, evaluated here), USD (usd-core's skinning at
several time codes against the X3D world at the same times) and glTF (the Khronos validator, and
its animation read back); keyframe reduction keeps its bound."""

from __future__ import annotations

import json
import logging
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lxml import etree
from scipy.spatial.transform import Rotation

from hanim_tools import quat
from hanim_tools.motion.clip import Clip, angle_between, keyframes, slerp
from hanim_tools.export import ExportOptions, export_clip, skeleton_of

from .helpers import ROOT, andy, floats, x3d_schema, x3d_world_points

BIN = Path(sys.executable).parent


def _clip(frames: int = 120, rate: float = 50.0) -> Clip:
    """A clip on Andy's joints: every joint turns about its own axis at its own pace."""
    names, parents, _ = skeleton_of(andy())
    t = np.arange(frames) / rate
    rot = np.zeros((frames, len(names), 4))
    rng = np.random.default_rng(7)
    for k in range(len(names)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = (0.3 + 0.05 * k) * np.sin(2 * np.pi * (0.3 + 0.02 * k) * t)
        rot[:, k] = quat.from_axis_angle(np.tile(axis, (frames, 1)), angle)
    return Clip(names, parents, rate, t, rot)


def _q_from_bvh(z: float, x: float, y: float) -> np.ndarray:
    """BVH's Zrotation Xrotation Yrotation (degrees) as w, x, y, z: R = Rz Rx Ry."""
    r = Rotation.from_euler("ZXY", [z, x, y], degrees=True).as_quat()
    return np.array([r[3], r[0], r[1], r[2]])


def test_bvh_reads_back_with_an_independent_parser(tmp_path):
    from bvh import Bvh

    h, clip = andy(), _clip()
    text = export_clip(clip, h, "a.bvh").decode()
    mocap = Bvh(text)
    names, parents, offsets = skeleton_of(h)
    assert sorted(mocap.get_joints_names()) == sorted(names)
    assert mocap.nframes == clip.frames and mocap.frame_time == pytest.approx(1 / clip.rate, abs=1e-6)
    for k, n in enumerate(names):
        np.testing.assert_allclose(mocap.joint_offset(n), offsets[k], atol=1e-6)
        parent = mocap.joint_parent(n)
        assert (parent.name if parent is not None else None) == (names[parents[k]] if parents[k] >= 0 else None)
    worst = 0.0
    for f in range(0, clip.frames, 7):
        for k, n in enumerate(names):
            z, x, y = mocap.frame_joint_channels(f, n, ["Zrotation", "Xrotation", "Yrotation"])
            worst = max(worst, float(angle_between(_q_from_bvh(z, x, y), clip.rotations[f, k])))
    assert worst < 1e-4, worst
    # In centimetres, the offsets scale and the rotations do not.
    cm = Bvh(export_clip(clip, h, "a.bvh", ExportOptions(unit="cm")).decode())
    np.testing.assert_allclose(cm.joint_offset("l_knee"), offsets[names.index("l_knee")] * 100, atol=1e-4)


def _interp(key, values, f):
    """OrientationInterpolator semantics (slerp between keys), by this test's own code."""
    i = int(np.clip(np.searchsorted(key, f, side="right") - 1, 0, len(key) - 2))
    u = 0.0 if key[i + 1] == key[i] else float(np.clip((f - key[i]) / (key[i + 1] - key[i]), 0, 1))
    a, b = (quat.from_axis_angle(values[j, :3], values[j, 3]) for j in (i, i + 1))
    return slerp(a, b, u)


def test_x3d_33_interpolators_play_the_clip_within_the_tolerance():
    h, clip = andy(), _clip()
    tol = np.radians(0.5)
    out = export_clip(clip, h, "a.x3d", ExportOptions(x3d_version="3.3", tolerance_deg=0.5))
    root = etree.fromstring(out)
    x3d_schema("3.3").assertValid(root)
    clock = root.find(".//TimeSensor[@DEF='hanim_motion_clock']")
    duration = float(clock.get("cycleInterval"))
    assert duration == pytest.approx(clip.duration) and clock.get("loop") == "true"
    routes = {(r.get("fromNode"), r.get("toNode")): r.get("toField") for r in root.iter("ROUTE")}
    keys = 0
    for k, n in enumerate(clip.names):
        interp = root.find(f".//OrientationInterpolator[@DEF='hanim_{n}_motion']")
        assert routes[("hanim_motion_clock", interp.get("DEF"))] == "set_fraction"
        assert routes[(interp.get("DEF"), f"hanim_{n}")] == "set_rotation"
        key = floats(interp.get("key"), ())
        values = floats(interp.get("keyValue"), ()).reshape(-1, 4)
        keys += len(key)
        for i in range(clip.frames):
            got = _interp(key, values, clip.times[i] / duration)
            assert angle_between(got, clip.rotations[i, k]) <= tol + 1e-6
    assert keys < 0.6 * clip.frames * len(clip.names)  # the reduction drops samples


def test_x3d_40_hanim_motion_holds_every_frame():
    h, clip = andy(), _clip()
    out = export_clip(clip, h, "a.x3d")
    root = etree.fromstring(out)
    errors = [] if x3d_schema("4.0").validate(root) else [str(e.message) for e in x3d_schema("4.0").error_log]
    assert all("HAnimSegment" in e and "Coordinate" in e for e in errors), errors[:3]
    m = root.find(".//HAnimHumanoid/HAnimMotion")
    assert m.get("containerField") == "motions" and float(m.get("frameDuration")) == pytest.approx(1 / clip.rate)
    joints = m.get("joints").split()
    groups = [g.split() for g in __import__("re").split(r"\s*\b\d+\b\s*", m.get("channels")) if g.strip()]
    from hanim_tools.skeleton import to_hanim20

    # every joint by its H-Anim 2.0 name (the root humanoid_root, the ankles l_talocrural), none by its 1.1 name
    assert joints == [to_hanim20(n) for n in clip.names] and clip.names[0] == "HumanoidRoot"
    assert "l_talocrural" in joints and "l_ankle" not in joints
    # and the humanoid's joints list keeps the skeleton's order, the root first (it had gone last)
    listed = [u.get("USE") for u in root.find(".//HAnimHumanoid").findall("HAnimJoint[@containerField='joints']")]
    assert listed[0] == "hanim_humanoid_root" and len(listed) == len(clip.names)
    assert all(g == ["Zrotation", "Xrotation", "Yrotation"] for g in groups)
    assert root.find(".//HAnimJoint[@name='humanoid_root']").get("DEF") == "hanim_humanoid_root"
    values = floats(m.get("values"), ()).reshape(clip.frames, len(joints), 3)
    for i in range(0, clip.frames, 11):
        for k in range(len(joints)):
            assert angle_between(_q_from_bvh(*values[i, k]), clip.rotations[i, k]) < 1e-6


def test_usd_skinning_follows_the_x3d_world_at_several_times(tmp_path):
    from pxr import Usd, UsdGeom, UsdSkel

    h, clip = andy(), _clip()
    path = tmp_path / "a.usdc"
    path.write_bytes(export_clip(clip, h, str(path)))
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == clip.rate
    x3d_doc = export_clip(clip, h, "a.x3d", ExportOptions(x3d_version="3.3"))
    cache = UsdSkel.Cache()
    skel_root = UsdSkel.Root(stage.GetDefaultPrim())
    cache.Populate(skel_root, Usd.TraverseInstanceProxies())
    for i in (0, 17, 63, clip.frames - 1):
        code = Usd.TimeCode(clip.times[i] * clip.rate)
        got = {}
        for binding in cache.ComputeSkelBindings(skel_root, Usd.TraverseInstanceProxies()):
            xforms = cache.GetSkelQuery(binding.GetSkeleton()).ComputeSkinningTransforms(code)
            for target in binding.GetSkinningTargets():
                points = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get()
                assert target.ComputeSkinnedPoints(xforms, points, code)
                got[target.GetPrim().GetName()] = np.array(points, dtype=float)
        pose = {n: tuple(quat.to_axis_angle(clip.rotations[i, k])) for k, n in enumerate(clip.names)}
        want = x3d_world_points(x3d_doc, pose)
        for seg, pts in want.items():
            np.testing.assert_allclose(got[seg], pts, atol=2e-5, err_msg=f"frame {i}: {seg}")


def _glb_json_and_bin(data: bytes):
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    n, kind = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + n])
    m, kind2 = struct.unpack_from("<II", data, 20 + n)
    return doc, data[28 + n:28 + n + m]


def test_gltf_animation_reads_back():
    h, clip = andy(), _clip()
    doc, binary = _glb_json_and_bin(export_clip(clip, h, "a.glb"))
    names = [n["name"] for n in doc["nodes"]]
    anim = doc["animations"][0]

    def accessor(i):
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a["type"]]
        return np.frombuffer(binary, np.float32, a["count"] * width, v["byteOffset"]).reshape(a["count"], width)

    seen = set()
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        k = clip.names.index(names[ch["target"]["node"]])
        t, v = accessor(s["input"])[:, 0], accessor(s["output"])
        q = v[:, [3, 0, 1, 2]]
        idx = np.searchsorted(clip.times, t - 1e-6)
        assert np.all(angle_between(q.astype(float), clip.rotations[idx, k]) < 1e-6)
        seen.add(k)
    assert seen == set(range(len(clip.names)))


def _validator():
    js = ROOT / "node_modules" / "gltf-validator"
    if not js.exists() or not shutil.which("node"):
        import os

        message = "the glTF validator needs node and npm's gltf-validator (make test installs it)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return js


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_gltf_passes_the_khronos_validator(tmp_path, ext):
    _validator()
    out = tmp_path / f"andy{ext}"
    out.write_bytes(export_clip(_clip(), andy(), str(out), ExportOptions(tolerance_deg=0.2)))
    script = ("const v = require('gltf-validator'); const fs = require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
              ".then(r => { console.log(JSON.stringify(r.issues)); })"
              ".catch(e => { console.error(e); process.exit(3); });")
    r = subprocess.run(["node", "-e", script, str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    issues = json.loads(r.stdout)
    assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0][:5]
    assert issues["numWarnings"] == 0, [m for m in issues["messages"] if m["severity"] == 1][:5]


def test_keyframes_keep_their_bound_and_drop_what_slerp_gives():
    clip = _clip(400, 100.0)
    for tol_deg in (0.1, 1.0, 5.0):
        tol = np.radians(tol_deg)
        for k in (0, 5, 14):
            q = clip.rotations[:, k]
            keep = keyframes(q, clip.times, tol)
            assert keep[0] == 0 and keep[-1] == len(q) - 1
            i = np.clip(np.searchsorted(keep, np.arange(len(q)), side="right") - 1, 0, len(keep) - 2)
            a, b = keep[i], keep[i + 1]
            u = (clip.times - clip.times[a]) / (clip.times[b] - clip.times[a])
            approx = slerp(q[a], q[b], u)
            assert np.all(angle_between(approx, q) <= tol + 1e-9)
            assert len(keep) < len(q) * (0.5 if tol_deg >= 1.0 else 0.9)


def test_hanim_export_from_ground_truth_on_the_command_line(tmp_path):
    truth = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "arm-raise", "--duration", "2", "--no-send",
                           "--out", str(truth), "-q"]).returncode == 0
    for ext in (".bvh", ".x3d", ".usda", ".glb"):
        out = tmp_path / f"arm{ext}"
        r = subprocess.run([str(BIN / "hanim-export"), str(truth), "-o", str(out), "--rate", "50"],
                           capture_output=True, text=True)
        assert r.returncode == 0 and out.stat().st_size > 1000, r.stderr
    bad = subprocess.run([str(BIN / "hanim-export"), str(truth), "-o", str(tmp_path / "x.fbx")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown motion format" in bad.stderr and "Traceback" not in bad.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording")
    bad = subprocess.run([str(BIN / "hanim-export"), str(junk), "-o", str(tmp_path / "x.bvh")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "not a motion file this project reads" in bad.stderr and "MCAP recording" in bad.stderr
    logging.getLogger(__name__).info("exported")


_SAMPLE_JS = """async ([url, joints, frames, mode, duration]) => {
  const browser = X3D.getBrowser(document.querySelector("x3d-canvas"));
  await browser.loadURL(new X3D.MFString(url));
  const scene = browser.currentScene;
  const tick = () => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
  const out = [];
  const motion = mode === "4.0" ? scene.getNamedNode("hanim_motion") : null;
  if (motion) motion.enabled = false;
  else scene.getNamedNode("hanim_motion_clock").enabled = false;
  await tick();
  for (const [k, t] of frames) {
    if (motion) motion.frameIndex = k;
    else for (const j of joints) scene.getNamedNode("hanim_" + j + "_motion").set_fraction = t / duration;
    await tick();
    out.push(joints.map(j => { const r = scene.getNamedNode("hanim_" + j).rotation; return [r.x, r.y, r.z, r.angle]; }));
  }
  return out;
}"""


@pytest.mark.parametrize("version", ["4.0", "3.3"])
@pytest.mark.browser
def test_x_ite_plays_the_exported_x3d_as_the_clip(tmp_path, version):
    """The exported X3D in X_ITE: at several frames, the joints' rotations read through its scripting
    interface equal the clip's (HAnimMotion driven by frameIndex; interpolators by set_fraction)."""
    from hanim_tools.viewer.server import xite_dir

    from .browser import launch, playwright

    clip = _clip(40, 20.0)
    site = tmp_path / "site"
    site.mkdir()
    (site / "x_ite").symlink_to(Path(xite_dir()).resolve())
    (site / "index.html").write_text('<!DOCTYPE html><html><head><script src="x_ite/x_ite.min.js"></script></head>'
                                     '<body><x3d-canvas style="width:320px;height:240px"></x3d-canvas></body></html>')
    (site / "motion.x3d").write_bytes(export_clip(clip, andy(), "motion.x3d", ExportOptions(x3d_version=version)))
    base = "http://x3d.test"
    frames = [(k, float(clip.times[k])) for k in (0, 7, 19, 33, 39)]
    # In 4.0 the root has its H-Anim 2.0 name (how an HAnimMotion reaches it).
    joints = ["l_shoulder", "l_elbow", "r_knee", "skullbase", "humanoid_root" if version == "4.0" else "HumanoidRoot"]
    with playwright() as pw:
        browser = launch(pw)
        page = browser.new_page()
        page.route(base + "/**", lambda route: route.fulfill(path=str((site / route.request.url[len(base) + 1:])
                                                                      .resolve())))
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base + "/index.html")
        page.wait_for_function("window.X3D && document.querySelector('x3d-canvas').browser", timeout=60000)
        got = page.evaluate(_SAMPLE_JS, [f"{base}/motion.x3d", joints, frames, version, clip.duration])
        browser.close()
    assert errors == []
    for (k, _), row in zip(frames, got):
        for j, r in zip(joints, row):
            q = quat.from_axis_angle(np.array(r[:3], dtype=float), float(r[3]))
            src = "HumanoidRoot" if j == "humanoid_root" else j
            assert angle_between(q, clip.rotations[k, clip.names.index(src)]) < 2e-4, (version, k, j)


def test_a_rotation_at_gimbal_lock_gives_bvh_angles_without_a_warning():
    """Issue 23, item 6: scipy's "Gimbal lock detected" UserWarning reached the terminal."""
    import warnings

    from scipy.spatial.transform import Rotation

    from hanim_tools import quat as q
    from hanim_tools.export.bvh import euler_degrees

    locked = q.from_axis_angle(np.array([[1.0, 0.0, 0.0], [0.6, 0.0, 0.8]]), np.array([np.pi / 2, 0.4]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        angles = euler_degrees(locked)
    back = Rotation.from_euler("ZXY", angles, degrees=True).as_quat()[:, [3, 0, 1, 2]]
    assert np.allclose(np.abs(np.sum(back * locked, axis=1)), 1.0)  # the angles give the rotation exactly
