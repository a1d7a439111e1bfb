"""Progress on long work (issue 23, item 7): a line on a terminal (none piped or with -q), log records
on their own lines above it, and the simulator's ground truth written a minute at a time."""

from __future__ import annotations

import io
import logging
import os
import pty
import select
import subprocess

import numpy as np
import pytest

from hanim_tools.cli.progress import LineHandler, Progress
from hanim_tools.marg import sim

from .helpers import BIN


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_warning_goes_on_its_own_line_above_the_progress_line():
    term = _Terminal()
    log = logging.getLogger("hanim_tools.test_progress")
    handler = LineHandler(term)
    handler.setFormatter(logging.Formatter("hanim-rebase: %(levelname)s: %(message)s"))
    log.addHandler(handler)
    log.propagate = False
    try:
        with Progress(["read", "rebase", "write"], enabled=True, stream=term, tick=60) as bar:
            bar.step("read")
            bar.step("rebase")
            log.warning("an IndexedFaceSet with no coordIndex is left out")
            bar.update(1, 2)
        out = term.getvalue()
    finally:
        log.removeHandler(handler)
    # Every record starts its own line: the progress line is cleared before it and drawn again after it.
    shown = out.split("\r")
    record = next(i for i, part in enumerate(shown) if "WARNING" in part)
    assert shown[record] == "hanim-rebase: WARNING: an IndexedFaceSet with no coordIndex is left out\n"
    assert shown[record - 1].strip() == ""  # the line blanked
    assert shown[record - 2].startswith("[") and "2/3 rebase" in shown[record - 2]
    assert shown[record + 1].startswith("[") and "2/3 rebase" in shown[record + 1]  # and back
    assert "50%" in out and out.endswith("\r") and shown[-2].strip() == ""  # closed: the line is gone
    # Not a terminal, or not enabled: nothing is written.
    for stream, enabled in ((io.StringIO(), True), (_Terminal(), False)):
        with Progress(["read"], enabled=enabled, stream=stream) as bar:
            bar.step("read")
            bar.update(1, 1)
        assert stream.getvalue() == ""


def _on_a_terminal(cmd: list[str], timeout: float = 60.0) -> tuple[int, bytes]:
    """Run ``cmd`` with its stderr on a pseudo-terminal; (exit status, what it wrote there)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    out = b""
    try:
        while True:
            ready, _, _ = select.select([master], [], [], timeout)
            if not ready:
                break
            try:
                data = os.read(master, 65536)
            except OSError:  # the command ended and closed the terminal
                break
            if not data:
                break
            out += data
        return proc.wait(timeout=timeout), out
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_hanim_sim_out_shows_progress_on_a_terminal_only(tmp_path):
    out = tmp_path / "truth.npz"
    cmd = [str(BIN / "hanim-sim"), "--motion", "walk", "--duration", "150", "--no-send", "--out", str(out)]
    code, shown = _on_a_terminal(cmd)
    assert code == 0 and out.exists()
    text = shown.decode()
    assert "1/2 simulate" in text and "2/2 write" in text and "100%" in text, text[-500:]
    assert text.endswith("\r") and text.split("\r")[-2].strip() == ""  # the line taken away at the end
    code, quiet = _on_a_terminal([*cmd, "-q"])
    assert code == 0 and quiet == b""
    piped = subprocess.run(cmd, capture_output=True, timeout=60)
    assert piped.returncode == 0 and piped.stderr == b""


def test_hanim_export_shows_its_stages_on_a_terminal(tmp_path):
    truth = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--duration", "2", "--no-send", "--out", str(truth), "-q"]).returncode == 0
    code, shown = _on_a_terminal([str(BIN / "hanim-export"), str(truth), "-o", str(tmp_path / "a.bvh")])
    text = shown.decode()
    # the humanoid first: captured motion (BVH) is retargeted onto it as it is read
    assert code == 0 and "1/3 humanoid" in text and "2/3 read" in text and "3/3 write" in text, text


def test_a_long_truth_file_is_the_simulation_a_minute_at_a_time(tmp_path):
    """150 s: three pieces; the first minute is what simulate gives for it, and the rows run on."""
    out = tmp_path / "truth.npz"
    assert subprocess.run([str(BIN / "hanim-sim"), "--motion", "walk", "--duration", "150", "--no-send", "--out",
                           str(out), "-q"]).returncode == 0
    first = sim.simulate(sim.builtin_motion("walk"), duration=60.0, model=sim.SensorModel()).save()
    with np.load(out) as npz:
        assert npz["q_local"].shape == (15000, 15, 4) and npz["counts"].shape == (15000, 15, 9)
        np.testing.assert_allclose(np.diff(npz["t"]), 0.01, atol=1e-9)
        for name, value in first.items():
            got = npz[name]
            if got.ndim and got.shape[0] == 15000:
                got = got[:6000]
            assert np.array_equal(got, np.asarray(value)), name
        # Later pieces continue the motion: the truth at 120 s is the motion's own pose at 120 s.
        motion = sim.builtin_motion("walk")
        local, _ = motion.fn(np.array([120.0, 149.99]))
        np.testing.assert_allclose(npz["q_local"][[12000, 14999]], local, atol=1e-12)


@pytest.mark.parametrize("moment", ["after mkdir", "while simulating"])
def test_an_interrupt_at_any_moment_leaves_no_scratch_folder(tmp_path, monkeypatch, moment):
    """A Ctrl-C landed inside tempfile.mkdtemp, after the folder was made but before its name came back,
    and left a hanim-truth-* folder beside the output (seen once in the suite on a busy machine)."""
    from hanim_tools.marg import truth_file

    real_mkdir = os.mkdir

    def mkdir_then_interrupt(path, *args, **kwargs):
        real_mkdir(path, *args, **kwargs)
        raise KeyboardInterrupt

    def simulate_then_interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    if moment == "after mkdir":
        monkeypatch.setattr(os, "mkdir", mkdir_then_interrupt)
    else:
        monkeypatch.setattr(truth_file.sim, "simulate", simulate_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        truth_file.write_truth(io.BytesIO(), sim.builtin_motion("walk"), rate_hz=100.0, duration=1.0,
                               model=sim.SensorModel(), scratch=tmp_path)
    assert list(tmp_path.iterdir()) == []
