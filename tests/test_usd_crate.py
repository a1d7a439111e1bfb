"""A motion's USD crate file with its samples streamed in (hanim_tools.exchange.usd_crate) holds exactly
the stage usd-core writes when it holds every sample itself: the same samples, bit for bit, the same
layer, and equal samples share their data as usd-core shares them."""

from __future__ import annotations

import io

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.exchange import usd_crate, usd_writer
from hanim_tools.motion.clip import Clip
from hanim_tools.export import ExportOptions, export_clip, export_to, skeleton_of

from .helpers import andy


def _walk(frames: int = 300, still: int = 0) -> Clip:
    """Every joint turning, the root walking; ``still`` frames at the end hold the last pose, and the
    first ten frames come back at the end (equal samples far apart)."""
    names, parents, _ = skeleton_of(andy())
    t = np.arange(frames) / 100.0
    rng = np.random.default_rng(3)
    rot = quat.from_axis_angle(np.broadcast_to(rng.normal(size=(len(names), 3)), (frames, len(names), 3)),
                               0.4 * np.sin(2 * np.pi * 0.7 * t[:, None] + np.arange(len(names))))
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    walk = np.stack([0.1 * np.sin(t), 0.02 * np.cos(5 * t), 0.8 * t], axis=1)
    if still:
        rot[-still:] = rot[-still - 1]
        walk[-still:] = walk[-still - 1]
    rot[-10:] = rot[:10]
    return Clip(names, parents, 100.0, t, rot, walk, np.array([0.0, 0.92, 0.0]))


def _held_stage(clip: Clip, h, tolerance: float = 0.0):
    """The stage as usd-core holds it with every sample (what it writes without the splice)."""
    from hanim_tools.export import prepare
    from hanim_tools.export.usd import usd_motion

    c = prepare(clip, h, ExportOptions())
    return usd_writer.stage_from_humanoid(h, motion=usd_motion(c, h, tolerance), fps=c.rate)


def _open(data: bytes, tmp_path, name: str):
    from pxr import Usd

    path = tmp_path / name
    path.write_bytes(data)
    return Usd.Stage.Open(str(path))


def _samples(stage, attr: str) -> tuple[list, list]:
    prim = next(p for p in stage.Traverse() if p.GetTypeName() == "SkelAnimation")
    a = prim.GetAttribute(attr)
    times = a.GetTimeSamples()
    return times, [np.asarray(a.Get(t)).tobytes() for t in times]


@pytest.mark.parametrize("tolerance", [0.0, np.radians(0.5)])
def test_a_streamed_crate_holds_the_samples_usd_core_writes(tmp_path, tolerance):
    h, clip = andy(), _walk(still=40)
    out = export_clip(clip, h, "a.usdc", ExportOptions(tolerance_deg=np.degrees(tolerance)))
    assert out[:8] == b"PXR-USDC"
    got = _open(out, tmp_path, "streamed.usdc")
    want = _held_stage(clip, h, tolerance)
    assert got.GetRootLayer().ExportToString() == want.GetRootLayer().ExportToString()
    for attr in ("rotations", "translations"):
        t_got, v_got = _samples(got, attr)
        t_want, v_want = _samples(want, attr)
        assert t_got == t_want and len(t_got) == (clip.frames if not tolerance else len(t_want))
        assert v_got == v_want  # bit for bit
    assert not usd_writer.validate_stage(got)


def test_equal_samples_share_their_data(tmp_path):
    """The still end and the repeated first frames are written once: the file grows by a sample's
    bytes for each distinct pose only."""
    h = andy()
    moving, holding = _walk(300), _walk(300, still=200)
    a, b = export_clip(moving, h, "a.usdc"), export_clip(holding, h, "b.usdc")
    per_sample = 8 + 16 * len(moving.names)  # a count and 15 quaternions
    assert len(a) - len(b) >= 190 * per_sample  # 290 distinct rotations against 100, and fewer translations
    _, rot = _samples(_open(b, tmp_path, "b.usdc"), "rotations")
    assert len(set(rot)) == 100 and rot[-10:] == rot[:10]  # frames 0-99; 100-289 hold 99; 290-299 are 0-9


def test_a_crate_goes_straight_into_a_file_and_matches_the_bytes(tmp_path):
    h, clip = andy(), _walk(120)
    path = tmp_path / "c.usdc"
    with open(path, "wb") as f:
        f.write(b"")
        export_to(clip, h, str(path), f)
    assert path.read_bytes() == export_clip(clip, h, "c.usdc")


def test_an_unknown_crate_version_falls_back_to_usd_cores_samples(tmp_path, monkeypatch):
    """A usd-core that writes a crate version this module does not know (here: 0.99) still gets its
    motion written, by usd-core holding the samples."""
    h, clip = andy(), _walk(60)
    real = usd_crate._Sections.__init__

    def newer(self, data):
        real(self, data[:8] + bytes([0, 99]) + data[10:])

    monkeypatch.setattr(usd_crate._Sections, "__init__", newer)
    with pytest.raises(usd_crate.CrateError, match="0.99"):
        usd_crate._Sections(b"PXR-USDC" + bytes(80))
    out = export_clip(clip, h, "d.usdc")
    t, rot = _samples(_open(out, tmp_path, "d.usdc"), "rotations")
    assert len(t) == clip.frames and len(set(rot)) == clip.frames - 10


def test_the_splicer_refuses_what_is_not_a_crate_file(tmp_path):
    path = tmp_path / "x.usdc"
    path.write_bytes(b"#usda 1.0\n")
    with pytest.raises(usd_crate.CrateError, match="not a USD crate"):
        usd_crate.splice_samples(path, io.BytesIO(), np.zeros(1), {usd_crate.QUATF: iter(())})
