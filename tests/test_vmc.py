"""VMC out: hanim-stream --vmc against a receiver that decodes OSC by the OSC 1.0 specification (written here,
not python-osc), checked against the frames the same client wrote as JSON lines."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess

import numpy as np
from scipy.spatial.transform import Rotation

from hanim_tools import files
from hanim_tools.adapters.vmc import UNITY_BONES, VmcEncoder, joint_places
from hanim_tools.humanoid.rebase import rebase
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS

from .helpers import BIN

# -- an OSC 1.0 decoder: strings are NUL-terminated and padded to 4 bytes, numbers big-endian --------------


def _string(data: bytes, at: int) -> tuple[str, int]:
    end = data.index(b"\0", at)
    return data[at:end].decode("ascii"), (end + 4) & ~3


def osc_message(data: bytes) -> tuple[str, list]:
    address, at = _string(data, 0)
    tags, at = _string(data, at)
    assert tags.startswith(","), tags
    args: list = []
    for t in tags[1:]:
        if t == "i":
            args.append(struct.unpack_from(">i", data, at)[0])
            at += 4
        elif t == "f":
            args.append(struct.unpack_from(">f", data, at)[0])
            at += 4
        elif t == "s":
            s, at = _string(data, at)
            args.append(s)
        else:
            raise AssertionError(f"unexpected OSC type tag {t!r}")
    assert at == len(data), "trailing bytes after the arguments"
    return address, args


def osc_bundle(data: bytes) -> list[tuple[str, list]]:
    assert data[:8] == b"#bundle\0"
    at, out = 16, []  # after the 8-byte time tag
    while at < len(data):
        (size,) = struct.unpack_from(">i", data, at)
        assert size % 4 == 0 and at + 4 + size <= len(data)
        out.append(osc_message(data[at + 4:at + 4 + size]))
        at += 4 + size
    return out


def _quat_xyzw(args) -> np.ndarray:
    return np.array(args[4:8], dtype=float)


def andy_places() -> dict[str, np.ndarray]:
    return joint_places(rebase(files.read_humanoid(files.bundled_model())))


def unity_globals(names: list[str], parents_of: dict[str, str | None], local: dict[str, np.ndarray]):
    """Compose Unity local rotations (x, y, z, w) down the bone chain into global Rotations."""
    out: dict[str, Rotation] = {}
    for name in names:
        r = Rotation.from_quat(local[name])
        p = parents_of[name]
        out[name] = r if p is None else out[p] * r
    return out


def _mirror(v: np.ndarray) -> np.ndarray:
    return np.array([-v[0], v[1], v[2]])


def test_bones_follow_the_segments_in_unity_frame_from_a_t_pose():
    """Property: a bone's global rotation applied to its T-pose direction in Unity is the mirror of the
    segment's direction in X3D, for random poses; the rest pose has the arms where the model has them."""
    places = andy_places()
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, places)
    bones = [b for _, b, _ in enc.bones]
    assert bones[:4] == ["Hips", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot"]
    assert set(bones) == {UNITY_BONES[n] for n in ANDY15_NAMES}
    parent_of = {b: (None if p < 0 else UNITY_BONES[ANDY15_NAMES[p]]) for _, b, p in enc.bones}
    arm = {"l": places["l_elbow"] - places["l_shoulder"], "r": places["r_elbow"] - places["r_shoulder"]}
    assert all(np.degrees(np.arccos(-v[1] / np.linalg.norm(v))) < 30 for v in arm.values()), "Andy's arms hang down"
    rng = np.random.default_rng(7)
    for trial in range(20):
        world_rot = Rotation.random(15, random_state=rng) if trial else Rotation.identity(15)
        world = world_rot.as_quat()[:, [3, 0, 1, 2]]
        local = enc.local_rotations(world)
        g = unity_globals(bones, parent_of, {b: local[i][[1, 2, 3, 0]] for i, b in enumerate(bones)})
        for side, unity_side in (("l", "Left"), ("r", "Right")):
            k = ANDY15_NAMES.index(f"{side}_shoulder")
            t_pose = np.array([-1.0 if side == "l" else 1.0, 0.0, 0.0])  # Unity: the avatar's left is -X
            model_dir = world_rot[k].apply(arm[side] / np.linalg.norm(arm[side]))
            np.testing.assert_allclose(g[f"{unity_side}UpperArm"].apply(t_pose), _mirror(model_dir), atol=1e-9)
        for name in ("l_hip", "r_knee", "vl5", "skullbase", "HumanoidRoot"):  # no rest correction: any axis
            k = ANDY15_NAMES.index(name)
            for axis in np.eye(3):
                np.testing.assert_allclose(g[UNITY_BONES[name]].apply(_mirror(axis)),
                                           _mirror(world_rot[k].apply(axis)), atol=1e-9)
    hips = enc.positions[bones.index("Hips")]
    assert 0.7 < hips[1] < 1.2, f"hip height {hips[1]} m"


def test_model_rest_sends_the_h_anim_rotations_mirrored():
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, andy_places(), rest="model")
    world = np.tile([1.0, 0.0, 0.0, 0.0], (15, 1))
    k = ANDY15_NAMES.index("l_elbow")
    world[k] = [np.cos(0.5), np.sin(0.5), 0.0, 0.0]  # the left forearm bent 1 rad about +X (X3D)
    world[k + 1] = world[k]
    local = enc.local_rotations(world)
    bones = [b for _, b, _ in enc.bones]
    np.testing.assert_allclose(local[bones.index("LeftLowerArm")], [np.cos(0.5), np.sin(0.5), 0, 0], atol=1e-12)
    np.testing.assert_allclose(local[bones.index("LeftHand")], [1, 0, 0, 0], atol=1e-12)


def test_hanim_stream_sends_one_vmc_bundle_per_frame(live, tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    events = tmp_path / "events.jsonl"
    try:
        done = subprocess.run([str(BIN / "hanim-stream"), "--server", "127.0.0.1", "--port", str(live),
                               "--vmc", f"127.0.0.1:{rx.getsockname()[1]}", "--events", "--format", "jsonl",
                               "-o", str(events), "--count", "200", "--no-reconnect", "-q"],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        rx.settimeout(0.5)
        bundles = []
        while True:
            try:
                bundles.append(osc_bundle(rx.recv(65536)))
            except socket.timeout:
                break
    finally:
        rx.close()
    lines = [json.loads(x) for x in events.read_text().splitlines()]
    assert len(lines) == 200 and len(bundles) == 200
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, andy_places())
    bones = [b for _, b, _ in enc.bones]
    state = {n: (0.0, 0.0, 1.0, 0.0) for n in ANDY15_NAMES}
    t0 = lines[0]["time_us"]
    moved = 0
    for line, msgs in zip(lines, bundles):
        addresses = [a for a, _ in msgs]
        assert addresses == ["/VMC/Ext/Root/Pos"] + ["/VMC/Ext/Bone/Pos"] * len(bones) + ["/VMC/Ext/OK", "/VMC/Ext/T"]
        assert [m[1][0] for m in msgs[1:-2]] == bones
        assert msgs[-2][1] == [1, 3 if line["calibrated"] else 0, 0, 1]
        assert abs(msgs[-1][1][0] - (line["time_us"] - t0) / 1e6) < 1e-3
        for k, v in line["set_rotation"].items():
            state[k.removeprefix("hanim_")] = tuple(v)
        # The joints' rotations (local, X3D) to segment worlds, then what the bundle must say.
        loc = Rotation.from_rotvec([np.array(state[n][:3]) * state[n][3] for n in ANDY15_NAMES])
        world = []
        for k, p in enumerate(ANDY15_PARENTS):
            world.append(loc[k] if p < 0 else world[p] * loc[k])
        wq = np.array([w.as_quat()[[3, 0, 1, 2]] for w in world])
        want = enc.local_rotations(wq)
        for i, (_, args) in enumerate(msgs[1:-2]):
            got = _quat_xyzw(args)
            w = want[i][[1, 2, 3, 0]]
            assert min(np.abs(got - w).max(), np.abs(got + w).max()) < 2e-5, (line["seq"], bones[i], got, w)
        moved += any(abs(v[3]) > 0.2 for v in line["set_rotation"].values())
        # Root/Pos: how far the root is from where it rests (the welcome's body: Andy's hips), mirrored
        shift = _mirror(np.array(line["root"]) - np.array(ANDY15_OFFSETS[0]))
        np.testing.assert_allclose(msgs[0][1][1:4], shift, atol=1e-4)  # the events' root has four decimals
        assert msgs[0][1][0] == "root"
    assert moved, "the arm raise moved no joint"


def test_vmc_root_pos_carries_the_walk():
    """VmcSink's Root/Pos is the frame's root less the performer's rest place (the welcome's body), in
    Unity's frame; the bones as before."""
    from hanim_tools.adapters.vmc import VmcSink
    from hanim_tools.mutup.events import BodyShape, Layout, Roster
    from hanim_tools.stream import StreamFrame

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    try:
        sink = VmcSink("127.0.0.1", rx.getsockname()[1], andy_places())
        rest = tuple((0.0, 1.0, 0.0) if k == 0 else tuple(o) for k, o in enumerate(ANDY15_OFFSETS))
        sink.on_layout(Layout(ANDY15_NAMES, ANDY15_PARENTS, roster=Roster(((0, "alice"),)),
                              bodies=(("alice", BodyShape(1.9, (), rest)),)))
        ident = np.tile([1.0, 0.0, 0.0, 0.0], (15, 1))
        frame = StreamFrame(1, 0, 0, ident, ident, ident, np.tile([0, 0, 1, 0.0], (15, 1)), [], True,
                            root=np.array([0.5, 0.9, 2.0]))
        sink.on_frame(frame)
        msgs = osc_bundle(rx.recv(65536))
        asyncio.run(sink.close())
    finally:
        rx.close()
    assert msgs[0][0] == "/VMC/Ext/Root/Pos"
    np.testing.assert_allclose(msgs[0][1][1:4], [-0.5, -0.1, 2.0], atol=1e-6)
