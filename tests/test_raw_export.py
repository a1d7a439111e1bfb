"""A raw sensor recording exported offline: fused by VQF's offline estimator (or the live one, or QUEST),
reset in the first still second, the body solved, written as motion; checked against the simulator's
truth."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.marg import estimate_orientation
from hanim_tools.recording.load import RawOptions, load_clip
from hanim_tools.recording.raw import raw_samples

from .helpers import BIN


@pytest.fixture(scope="module")
def walk_raw(tmp_path_factory):
    """hanim-sim's walk after 3 s standing: its raw byte stream, its calibration and its truth."""
    d = tmp_path_factory.mktemp("raw")
    raw, cal, truth = d / "walk.raw", d / "cal.json", d / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "walk", "--hold", "3", "--no-send", "--raw", str(raw),
                           "--calibration-out", str(cal), "--out", str(truth), "-q"]).returncode == 0
    with np.load(truth) as t:
        return raw, cal, {k: t[k] for k in ("q_local", "positions", "q_sensor", "t")}


def test_a_raw_stream_exports_the_walk_with_its_root(walk_raw, tmp_path):
    raw, cal, truth = walk_raw
    out = tmp_path / "walk.bvh"
    done = subprocess.run([str(BIN / "hanim-export"), str(raw), "-o", str(out), "--calibration", str(cal), "-v"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    at = re.search(r"fused by vqf-offline, reset at ([0-9.]+) s", done.stderr)
    assert at and 0.9 <= float(at.group(1)) <= 1.1  # the end of the first second standing still
    from hanim_tools.marg.calibration import loads

    calibration = loads(cal.read_text())
    clip = load_clip(str(raw), raw=RawOptions(calibration))
    start = int(round(float(at.group(1)) * 100))  # the reset's instant
    t_local = truth["q_local"][start:start + clip.frames]
    err = np.degrees(quat.angle_between(clip.rotations, t_local))
    assert np.median(err) < 1.5 and np.percentile(err, 99) < 6
    walked = clip.translation[-1] - clip.translation[0]
    assert abs(walked[2] - 12.0) < 0.25 and abs(walked[0]) < 0.25
    lines = out.read_text().splitlines()
    assert f"Frames: {clip.frames}" in lines


def test_the_offline_estimator_is_no_worse_than_the_live_one_on_the_walk(walk_raw):
    raw, cal, truth = walk_raw
    from hanim_tools.marg.calibration import loads

    calibration = loads(cal.read_text())
    s = raw_samples(str(raw))
    skip = 300
    errs = {}
    for est in ("vqf", "vqf-offline"):
        per = []
        for j in range(15):
            g, a, m = calibration[j].apply(s.counts[:, j])
            q = estimate_orientation(g, a, m, rate_hz=100.0, estimator=est)
            per.append(np.sqrt(np.mean(quat.angle_between(q[skip:], truth["q_sensor"][skip:, j]) ** 2)))
        errs[est] = np.degrees(np.mean(per))
    assert errs["vqf-offline"] <= errs["vqf"] * 1.1 and errs["vqf-offline"] < 1.5, errs


def test_a_raw_recording_without_a_still_second_asks_for_the_reset_time(tmp_path):
    raw = tmp_path / "fast.raw"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "fast", "--duration", "4", "--no-send", "--raw",
                           str(raw), "-q"]).returncode == 0
    with pytest.raises(HanimError, match="--reset-at"):
        load_clip(str(raw))
    done = subprocess.run([str(BIN / "hanim-export"), str(raw), "-o", str(tmp_path / "f.bvh"), "--reset-at", "0.5",
                           "--estimator", "quest", "-q"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([str(BIN / "hanim-export"), str(raw), "-o", str(tmp_path / "f.bvh"), "--reset-at", "99"],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "outside the recording" in done.stderr
