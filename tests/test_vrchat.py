"""VRChat's OSC trackers out (issue 32, item 11): a real OSC receiver (python-osc's server) gets each
tracker's place and Unity Euler angles, checked against the body's own world places and orientations
computed here from the frames' pose, and Unity's Euler convention checked against composed rotations."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest
from pythonosc import dispatcher, osc_server

from hanim_tools import quat
from hanim_tools.adapters.vmc import to_unity_points, to_unity_quats
from hanim_tools.adapters.vrchat import VrchatEncoder, VrchatSink, expand, unity_euler
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS


def _axis(a, deg):
    return quat.from_axis_angle(np.array(a, dtype=float), np.radians(deg))


def test_unity_euler_angles_are_z_then_x_then_y_about_the_world():
    rng = np.random.default_rng(4)
    for x, y, z in rng.uniform([-85, -179, -179], [85, 179, 179], size=(50, 3)):
        q = quat.multiply(quat.multiply(_axis([0, 1, 0], y), _axis([1, 0, 0], x)), _axis([0, 0, 1], z))
        np.testing.assert_allclose(unity_euler(q), [x, y, z], atol=1e-7)


def test_trackers_sit_on_the_bodys_joints_in_unitys_frame_scaled_to_the_wearer():
    offsets = np.array(ANDY15_OFFSETS)
    rng = np.random.default_rng(5)
    world = quat.normalize(np.tile(quat.identity(), (15, 1)) + 0.3 * rng.normal(size=(15, 4)))
    root = np.array([0.4, 0.9, -1.2])
    enc = VrchatEncoder(ANDY15_NAMES, ANDY15_PARENTS, offsets, ["hip", "feet", "elbows"], scale=1.8 / 1.75)
    assert [n for _, n, _ in enc.slots] == ["hip", "left_foot", "right_foot", "left_elbow", "right_elbow"]
    # the joints' world places by forward kinematics, written out here
    at = {0: root}
    for k in range(1, 15):
        p = ANDY15_PARENTS[k]
        at[k] = at[p] + quat.rotate(world[p], offsets[k])
    poses = dict((stem, (p, e)) for stem, p, e in enc.poses(world, root))
    for n, name, j in enc.slots:
        p, e = poses[f"/tracking/trackers/{n}"]
        np.testing.assert_allclose(p, to_unity_points(at[j]) * 1.8 / 1.75, atol=1e-12)
        np.testing.assert_allclose(e, unity_euler(to_unity_quats(world[j])), atol=1e-9)
    assert "/tracking/trackers/head" in poses
    with pytest.raises(ValueError, match="unknown tracker"):
        expand(["tail"])


def test_a_real_osc_receiver_gets_the_stream_of_trackers():
    """The sink's bundles through UDP to python-osc's server: every tracker's position and rotation each
    frame, with VRChat's addresses and three floats each."""
    from hanim_tools.mutup.events import BodyShape, Layout
    from hanim_tools.stream import StreamFrame

    got: list = []
    d = dispatcher.Dispatcher()
    d.map("/tracking/trackers/*", lambda address, *args: got.append((address, args)))
    server = osc_server.ThreadingOSCUDPServer(("127.0.0.1", 0), d)
    port = server.server_address[1]
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        sink = VrchatSink("127.0.0.1", port, ["hip", "feet"], height=1.75)
        layout = Layout(ANDY15_NAMES, ANDY15_PARENTS, bodies=(("default", BodyShape(1.75, (), tuple(
            map(tuple, ANDY15_OFFSETS)))),))
        sink.on_layout(layout)
        world = np.tile(quat.identity(), (15, 1))
        for i in range(5):
            root = np.array([0.0, 0.92, 0.1 * i])
            f = StreamFrame(i, 0, i, world, world, world, np.zeros((15, 4)), [], True, root=root)
            sink.on_frame(f)
        import time

        deadline = time.monotonic() + 5
        while len(got) < 5 * 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        asyncio.run(sink.close())
    finally:
        server.shutdown()
        server.server_close()
    addresses = {a for a, _ in got}
    assert addresses == {f"/tracking/trackers/{n}/{s}" for n in ("1", "2", "3", "head") for s in ("position", "rotation")}
    assert all(len(args) == 3 for _, args in got)
    hips = [args for a, args in got if a == "/tracking/trackers/1/position"]
    assert len(hips) == 5 and hips[-1] == pytest.approx((0.0, 0.92, 0.4), abs=1e-6)
    # the left foot, at +x in X3D, is at -x in Unity (the avatar's right is Unity's +x)
    left = [args for a, args in got if a == "/tracking/trackers/2/position"][0]
    assert left[0] < -0.05


def test_hanim_stream_vrchat_sends_trackers_from_a_server(tmp_path):
    import subprocess
    import time

    from .helpers import BIN, Process, free_ports

    truth = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "walk", "--duration", "3", "--no-send", "--out",
                           str(truth), "-q"]).returncode == 0
    got: list = []
    d = dispatcher.Dispatcher()
    d.map("/tracking/trackers/*", lambda address, *args: got.append((address, args)))
    server = osc_server.ThreadingOSCUDPServer(("127.0.0.1", 0), d)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = free_ports(2)
    replay = Process("hanim-replay", truth, "--port", port, "--loop")
    try:
        replay.wait_line("listening on")
        r = subprocess.run([str(BIN / "hanim-stream"), "--server", f"127.0.0.1:{port}", "--vrchat",
                            f"127.0.0.1:{server.server_address[1]}", "--vrchat-trackers", "hip,feet,knees",
                            "--count", "250"], capture_output=True, text=True, timeout=60)
        time.sleep(0.2)
    finally:
        replay.stop()
        server.shutdown()
        server.server_close()
    assert r.returncode == 0, r.stderr
    hips = [args for a, args in got if a == "/tracking/trackers/1/position"]
    assert len(hips) >= 40 and {a.split("/")[3] for a, _ in got} == {"1", "2", "3", "4", "5", "head"}
    # the walk moves the hip along z (+z, in Unity too); the replay loops, so where it is at the first and
    # the last frame received depends on when the client joined: the span is what it checks
    zs = [h[2] for h in hips]
    assert max(zs) - min(zs) > 0.2
