"""Issue 31, item 4: a 401-digit integer (or 1e400, NaN, a deep nesting) in any JSON the project reads was
an OverflowError or RecursionError traceback. Each is now a parse error, which every reader turns into
one line: here through the files a user gives (a body, a calibration, a pose) and the recording reader."""

from __future__ import annotations

import json
import subprocess

import pytest

from hanim_tools import jsonin
from hanim_tools.errors import HanimError
from hanim_tools.marg import calibration
from hanim_tools.motion.proportions import BodyDescription

from .helpers import BIN

HOSTILE = ["9" * 401, "-" + "9" * 401, "1e400", "NaN", "Infinity", "[" * 100_000 + "]" * 100_000]


@pytest.mark.parametrize("value", HOSTILE, ids=["int401", "neg401", "1e400", "nan", "inf", "deep"])
def test_hostile_numbers_and_nesting_are_parse_errors(value):
    with pytest.raises(json.JSONDecodeError):
        jsonin.loads(value if value.startswith("[") else '{"height": %s}' % value)
    assert jsonin.loads('{"a": [1, 2.5, -3, 123456789012345678901234567890]}') == {
        "a": [1, 2.5, -3, 123456789012345678901234567890]}


@pytest.mark.parametrize("value", HOSTILE[:3], ids=["int401", "neg401", "1e400"])
def test_a_body_or_calibration_file_with_one_is_one_line(tmp_path, value):
    with pytest.raises(HanimError):
        BodyDescription.loads('{"height": %s, "lengths": {}}' % value)
    with pytest.raises(HanimError):
        calibration.loads('{"format": "%s", "version": 1, "sensors": [{"gyr": {"bias": [%s, 0, 0]}}]}'
                          % (calibration.FORMAT, value))
    body = tmp_path / "body.json"
    body.write_text('{"height": %s}' % value)
    for cmd in (["hanim-sim", "--no-send", "--body", str(body), "--out", str(tmp_path / "t.npz")],
                ["hanim-export", str(tmp_path / "nothing.npz"), "-o", str(tmp_path / "x.bvh"), "--body", str(body)]):
        r = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("value", ["nan", "inf", "1e308", "-1"])
def test_reset_at_must_be_a_time(tmp_path, value):
    """Issue 31, item 11: --reset-at nan, inf or 1e308 in hanim-export and hanim-calibrate was a ValueError
    or OverflowError traceback."""
    for cmd in ("hanim-export", "hanim-calibrate"):
        args = [str(tmp_path / "x.raw"), "--reset-at", value] + (["-o", str(tmp_path / "x.bvh")]
                                                                 if cmd == "hanim-export" else [])
        r = subprocess.run([str(BIN / cmd), *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr and "--reset-at" in r.stderr, r.stderr


def test_a_settings_file_that_is_a_fifo_or_nested_too_deep_is_one_line(tmp_path):
    """Issue 31, item 11: --body naming a FIFO held hanim-serve for ever; a deeply nested --calibration was
    a RecursionError."""
    import os

    fifo = tmp_path / "body.json"
    os.mkfifo(fifo)
    deep = tmp_path / "cal.json"
    deep.write_text("[" * 200_000 + "]" * 200_000)
    for cmd in (["hanim-serve", "--body", str(fifo), "--port", "1"], ["hanim-sim", "--no-send", "--body", str(fifo)],
                ["hanim-serve", "--calibration", str(deep), "--port", "1"],
                ["hanim-export", str(deep), "-o", str(tmp_path / "o.bvh"), "--calibration", str(deep)]):
        r = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (cmd, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        if str(fifo) in cmd:
            assert "must be a regular file" in r.stderr
