"""VMC in (issue 32, item 12): the project's own VMC output fed back in gives the same joint rotations
within 0.1°; hostile OSC (wrong types, unknown bones, garbage, floods) is counted and survived; hanim-serve
--input vmc serves a VMC sender's performer to a MUTUP client."""

from __future__ import annotations

import json
import socket
import subprocess
import time

import numpy as np
import pytest
from pythonosc import osc_bundle_builder, osc_message_builder

from hanim_tools import quat
from hanim_tools.adapters.vmc import VmcEncoder
from hanim_tools.adapters.vmc_input import VmcDecoder
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS

from .helpers import BIN, Process, free_ports


def _places():
    off = np.array(ANDY15_OFFSETS)
    at = np.zeros_like(off)
    for k, p in enumerate(ANDY15_PARENTS):
        at[k] = off[k] + (at[p] if p >= 0 else 0.0)
    return dict(zip(ANDY15_NAMES, at))


def _pose(rng) -> np.ndarray:
    """Random segment world orientations of a body (15, 4)."""
    local = quat.normalize(np.tile(quat.identity(), (15, 1)) + 0.4 * rng.normal(size=(15, 4)))
    world = np.empty_like(local)
    for k, p in enumerate(ANDY15_PARENTS):
        world[k] = local[k] if p < 0 else quat.multiply(world[p], local[k])
    return world


@pytest.mark.parametrize("rest", ["tpose"])
def test_the_projects_own_vmc_reads_back_to_the_same_rotations(rest):
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, _places(), rest)
    dec = VmcDecoder(ANDY15_NAMES, ANDY15_PARENTS, _places())
    rng = np.random.default_rng(9)
    worst = 0.0
    for i in range(20):
        W = _pose(rng)
        moved = rng.normal(size=3) * 0.5
        frames = dec.feed(enc.encode(W, 0.01 * i, True, moved))
        assert len(frames) == 1
        got, got_moved = frames[0]
        worst = max(worst, float(np.degrees(quat.angle_between(got, W)).max()))
        np.testing.assert_allclose(got_moved, moved, atol=1e-6)
        local_in = np.array([W[k] if p < 0 else quat.multiply(quat.conjugate(W[p]), W[k])
                             for k, p in enumerate(ANDY15_PARENTS)])
        assert float(np.degrees(quat.angle_between(dec.local(got), local_in)).max()) < 0.1
    assert worst < 0.1, worst  # float32 on the wire
    assert dec.stats.frames == 20 and dec.stats.bad_messages == 0


def _msg(address, *args):
    m = osc_message_builder.OscMessageBuilder(address)
    for a in args:
        m.add_arg(a)
    return m.build()


def test_hostile_osc_is_counted_and_survived():
    dec = VmcDecoder(ANDY15_NAMES, ANDY15_PARENTS, _places())
    b = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
    b.add_content(_msg("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # too few
    b.add_content(_msg("/VMC/Ext/Bone/Pos", 3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))  # the name an int
    b.add_content(_msg("/VMC/Ext/Bone/Pos", "Tail", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))  # no such bone
    b.add_content(_msg("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, 1.0))
    b.add_content(_msg("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # no rotation
    b.add_content(_msg("/VMC/Ext/Blend/Val", "A", 1.0))  # not the body's: ignored
    assert dec.feed(b.build().dgram) == []
    assert dec.stats.bad_messages == 4 and dec.stats.unknown_bones == 1
    rng = np.random.default_rng(2)
    for _ in range(200):
        dec.feed(bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)))
    dec.feed(b"#bundle\x00" + b"\xff" * 40)
    assert dec.stats.bad_packets >= 150
    # and it still reads a good frame after all that
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, _places())
    W = _pose(rng)
    got, _ = dec.feed(enc.encode(W, 0.0))[0]
    assert float(np.degrees(quat.angle_between(got, W)).max()) < 0.1


def test_hanim_serve_takes_a_vmc_performer_and_streams_it(tmp_path):
    """A VMC sender (the project's own encoder) -> hanim-serve --input vmc -> hanim-stream --format jsonl:
    the joint rotations the client gets are the ones sent; a flood of garbage beside it is survived."""
    base = free_ports(3)
    vmc_port, port = base, base + 1
    serve = Process("hanim-serve", "--input", "vmc", "--vmc-port", vmc_port, "--port", port)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = VmcEncoder(ANDY15_NAMES, ANDY15_PARENTS, _places())
    W = _pose(np.random.default_rng(12))
    try:
        serve.wait_line("VMC on UDP")
        client = subprocess.Popen([str(BIN / "hanim-stream"), "--server", f"127.0.0.1:{port}", "--format", "jsonl",
                                   "--count", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while client.poll() is None and time.monotonic() < deadline:
            sender.sendto(enc.encode(W, 0.0, True, (0.0, 0.0, 0.5)), ("127.0.0.1", vmc_port))
            sender.sendto(b"\x00" * 64, ("127.0.0.1", vmc_port))
            time.sleep(0.01)
        out, err = client.communicate(timeout=30)
    finally:
        sender.close()
        serve.stop()
    assert client.returncode == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    assert len(lines) == 30
    # each line carries the joints that changed (set_rotation: x, y, z, angle): the last of each, as sent
    rot = {}
    for line in lines:
        rot.update(line["set_rotation"])
    local_in = np.array([W[k] if p < 0 else quat.multiply(quat.conjugate(W[p]), W[k])
                         for k, p in enumerate(ANDY15_PARENTS)])
    for k, n in enumerate(ANDY15_NAMES):
        r = [float(v) for v in rot["hanim_" + n]]
        q = quat.from_axis_angle(np.array(r[:3]), r[3])
        assert float(np.degrees(quat.angle_between(q, local_in[k]))) < 0.1, n
    # the root moved 0.5 m forward of where Andy stands
    assert lines[-1]["root"][2] == pytest.approx(0.5, abs=1e-3)
