"""hanim-rebase as a user runs it: files, stdout, report, exit codes, messages."""

from __future__ import annotations

import gzip
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from lxml import etree

from hanim_tools.cli import common
from hanim_tools.cli import rebase as rebase_cli
from hanim_tools.skeleton import ANDY15

from .helpers import ANDYLOW, ROOT, x3d_schema

BIN = Path(sys.executable).parent


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_console_script_writes_valid_x3d(tmp_path):
    out = tmp_path / "Andy.x3d"
    p = run(str(BIN / "hanim-rebase"), "models/AndyLow.wrl", "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert p.stdout == "" and p.stderr == ""
    assert x3d_schema("4.0").validate(etree.parse(str(out)))


def test_python_dash_m(tmp_path):
    out = tmp_path / "a.x3d"
    p = run(sys.executable, "-m", "hanim_tools", "models/AndyLow.wrl", "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert out.read_bytes().startswith(b"<?xml")


def test_stdout_and_report(capfdbinary):
    assert rebase_cli.main([str(ANDYLOW), "-o", "-", "--report"]) == 0
    out, err = capfdbinary.readouterr()
    assert out.startswith(b"<?xml") and b"</X3D>" in out
    lines = err.decode().splitlines()
    assert lines[0].split()[:3] == ["#", "joint", "parent"]
    rows = [line.split() for line in lines[1:]]
    assert [r[1] for r in rows] == [s.joint for s in ANDY15]
    assert [r[2] for r in rows] == [s.parent or "-" for s in ANDY15]
    assert [int(r[0]) for r in rows] == list(range(15))
    hip = rows[1]
    assert [float(v) for v in hip[3:6]] == pytest.approx([0.095, 0.874, 0.005])
    assert [float(v) for v in hip[6:9]] == pytest.approx([0.095, -0.046, 0.005])
    assert int(hip[9]) == 42


def test_gzipped_input_gives_the_same_output(tmp_path):
    # A gzipped file keeps its .wrl name here, so the recorded source name is the same too.
    (tmp_path / "gz").mkdir()
    (tmp_path / "plain").mkdir()
    gz = tmp_path / "gz" / "AndyLow.wrl"
    gz.write_bytes(gzip.compress(ANDYLOW.read_bytes()))
    a, b = tmp_path / "plain" / "Andy.x3d", tmp_path / "gz" / "Andy.x3d"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(a)]) == 0
    assert rebase_cli.main([str(gz), "-o", str(b)]) == 0
    assert a.read_bytes() == b.read_bytes()


def test_nancy_converts(nancy_path, tmp_path):
    out = tmp_path / "Nancy.x3d"
    p = run(str(BIN / "hanim-rebase"), str(nancy_path), "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert x3d_schema("4.0").validate(etree.parse(str(out)))


@pytest.mark.parametrize("content, message", [
    ("#VRML V2.0 utf8\nTransform { translation 1 2 }\n", "bad.wrl:2:25: field 'translation' of Transform expects 3 floats, got 2"),
    ("#VRML V2.0 utf8\nGroup {}\n", "bad.wrl: no H-Anim Humanoid found"),
    ("not vrml at all", "bad.wrl:1:1: expected the header '#VRML V2.0 utf8'"),
    ("#VRML V2.0 utf8\nHumanoid { humanoidBody [] }\n", "humanoid has no joints"),
])
def test_bad_input_exits_2_with_one_clear_line(tmp_path, content, message):
    bad = tmp_path / "bad.wrl"
    bad.write_text(content)
    p = run(str(BIN / "hanim-rebase"), str(bad), "-o", str(tmp_path / "out.x3d"))
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [f"hanim-rebase: error: {message}"] or (
        message in p.stderr and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1)
    assert not (tmp_path / "out.x3d").exists()


def test_missing_input_and_bad_output(tmp_path):
    p = run(str(BIN / "hanim-rebase"), "no/such.wrl", "-o", str(tmp_path / "o.x3d"))
    assert p.returncode == 2 and p.stderr.startswith("hanim-rebase: error: no/such.wrl: cannot read")
    p = run(str(BIN / "hanim-rebase"), "models/AndyLow.wrl", "-o", str(tmp_path / "o.obj"))
    assert p.returncode == 2 and "unknown output format '.obj'" in p.stderr
    p = run(str(BIN / "hanim-rebase"), "models/AndyLow.wrl", "-o", str(tmp_path / "nodir" / "o.x3d"))
    assert p.returncode == 2 and "cannot write" in p.stderr and "Traceback" not in p.stderr


def test_ratio_flags_and_rig_file(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[ratios]\nl_calf = 0.5\n")
    (tmp_path / "b").mkdir()
    a, b = tmp_path / "a.x3d", tmp_path / "b" / "a.x3d"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(a), "--rig", str(rig)]) == 0
    assert rebase_cli.main([str(ANDYLOW), "-o", str(b), "--ratio", "l_calf=0.5,0.5,0.5"]) == 0
    assert a.read_bytes() == b.read_bytes()
    knee = etree.parse(str(a)).find(".//HAnimJoint[@name='l_knee']")
    assert knee.get("translation") != etree.parse(str(ROOT / "tests/golden/Andy.x3d")).find(
        ".//HAnimJoint[@name='l_knee']").get("translation")
    assert rebase_cli.main([str(ANDYLOW), "-o", str(a), "--ratio", "l_tail=0.5"]) == 2
    with pytest.raises(SystemExit) as e:
        rebase_cli.main([str(ANDYLOW), "-o", str(a), "--ratio", "l_calf=x"])
    assert e.value.code == 2


def test_x3d_33_and_centers_from_the_command_line(tmp_path):
    out = tmp_path / "a.x3d"
    assert rebase_cli.main([str(ANDYLOW), "-o", str(out), "--x3d-version", "3.3", "--layout", "centers"]) == 0
    doc = etree.parse(str(out))
    assert doc.getroot().get("version") == "3.3"
    assert x3d_schema("3.3").validate(doc)
    assert doc.find(".//HAnimJoint[@name='l_knee']").get("translation") is None


def test_progress_bar_only_on_a_terminal(capsys):
    p = common.Progress(["a", "b"], enabled=True)
    p.step("a")
    p.close()
    assert capsys.readouterr().err == ""  # pytest's stderr is not a terminal


@pytest.mark.parametrize("command", ["hanim-stream", "hanim-record"])
def test_a_server_name_that_does_not_resolve_is_one_error_not_a_retry_loop(command, tmp_path):
    """Issue 23, item 3: 'HOST:PORT' retried for ever ("127.0.0.1:7001:7000: Name or service not known")."""
    args = ["--server", "no-such-host.invalid:7001"] + (["-o", str(tmp_path / "x.mcap")] if command == "hanim-record"
                                                        else ["--count", "1"])
    done = subprocess.run([str(BIN / command), *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "cannot find the host 'no-such-host.invalid'" in done.stderr and ":7001:7000" not in done.stderr


@pytest.mark.parametrize("command, args", [
    ("hanim-sim", ["--no-send", "--rate", "0"]),
    ("hanim-sim", ["--no-send", "--rate", "-5"]),
    ("hanim-sim", ["--no-send", "--duration", "-1"]),
    ("hanim-serve", ["--rate", "0"]),
    ("hanim-export", ["x.mcap", "-o", "x.bvh", "--tolerance", "-1"]),
    ("hanim-stream", ["--server", "127.0.0.1", "--count", "0"]),
])
def test_out_of_range_values_are_refused_with_a_message(command, args):
    """Issue 23, item 6: --rate 0 was taken as 100 Hz, --rate -5 was a traceback, --tolerance -1 accepted."""
    done = subprocess.run([str(BIN / command), *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "out of range" in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_hanim_view_says_usd_is_not_a_viewer_input(tmp_path):
    """Issue 23, item 6: hanim-view x.usda said it expected a VRML header."""
    usd = tmp_path / "x.usda"
    usd.write_text("#usda 1.0\n")
    done = subprocess.run([str(BIN / "hanim-view"), str(usd)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "USD is not something the viewer shows" in done.stderr


def test_ctrl_c_on_a_long_export_exits_130_and_leaves_no_file(tmp_path):
    """Issue 23, item 6: Ctrl-C on a long hanim-export or hanim-sim --out exited 0."""
    from .helpers import Process

    out = tmp_path / "long.npz"
    proc = Process("hanim-sim", "--no-send", "--duration", "900", "--out", out, "-v")
    proc.wait_line("simulating 900 s")  # in the middle of the simulation
    rc, err = proc.stop(timeout=120)  # Ctrl-C lands when the numpy call under way returns
    assert rc == 130 and "Traceback" not in err, err
    assert not out.exists() and not list(tmp_path.iterdir())


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(x) for x in fh.read().split()]
    except OSError:
        return []


def test_ctrl_c_during_hanim_demo_start_up_stops_everything_without_a_traceback():
    """Issue 23, item 6: Ctrl-C during hanim-demo's start-up printed a traceback. At each step of the
    start-up (the calibration's hanim-sim, then hanim-serve starting) it ends cleanly, its children too."""
    from .helpers import free_ports, until_sync

    for steps in (1, 2):
        base = free_ports(18)
        demo = subprocess.Popen([str(BIN / "hanim-demo"), "--port", str(base + 15), "--sensor-port", str(base),
                                 "--http-port", str(base + 16)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        seen: set[int] = set()

        def started() -> bool:
            seen.update(_children(demo.pid))
            return len(seen) >= steps

        try:
            until_sync(started, 60, f"hanim-demo's child number {steps}")
            demo.send_signal(signal.SIGINT)
            out, err = demo.communicate(timeout=60)
        finally:  # a demo that did not end is killed here, its pipes closed (not left to the next test)
            if demo.poll() is None:
                demo.kill()
                demo.communicate()
        assert demo.returncode == 0 and "Traceback" not in err, err
        until_sync(lambda: not any(os.path.exists(f"/proc/{p}") and _alive(p) for p in seen), 15, "the children's end")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_stopping_a_command_at_any_moment_of_its_start_up_prints_no_traceback():
    """hanim-demo stops its children with stop_processes: with SIGINT, 18 of 20 hanim-serves stopped 0-95 ms
    after they started printed a KeyboardInterrupt traceback from their imports (the demo's Ctrl-C test
    failed so once). With SIGTERM a command still starting ends silently, and a started one cleanly."""
    import time

    from hanim_tools.processes import stop_processes

    for k in range(12):
        p = subprocess.Popen([str(BIN / "hanim-serve"), "--port", "0", "--sensor-port", "0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(0.008 * k)  # the signal lands in a different stage of the start-up each time
        stop_processes([p])
        err = p.stderr.read()
        p.stderr.close()
        assert "Traceback" not in err and "Fatal" not in err, (k, err)
    serve = subprocess.Popen([str(BIN / "hanim-serve"), "--port", "0", "--sensor-port", "0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    line = serve.stderr.readline()
    assert "listening" in line, line
    assert stop_processes([serve]) == [0]
    assert "Traceback" not in serve.stderr.read()
    serve.stderr.close()


def test_ctrl_c_stops_hanim_sim_whose_parent_ignored_sigint(tmp_path):
    """Issue 31: a script's background job inherits SIGINT ignored, and Python then never raised
    KeyboardInterrupt: Ctrl-C (SIGINT) during hanim-sim --out was ignored five times out of five, the
    whole 39 MB file written and exit 0. The command installs its own handler."""
    import signal as sig

    out = tmp_path / "long.npz"
    proc = subprocess.Popen([str(BIN / "hanim-sim"), "--no-send", "--duration", "900", "--out", str(out), "-v"],
                            stderr=subprocess.PIPE, text=True, preexec_fn=lambda: sig.signal(sig.SIGINT, sig.SIG_IGN))
    try:
        line = proc.stderr.readline()
        assert "simulating 900 s" in line, line
        proc.send_signal(sig.SIGINT)
        rc = proc.wait(timeout=120)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert rc == 130 and "Traceback" not in err, err
    assert not list(tmp_path.iterdir())


def test_an_interrupt_python_swallowed_still_leaves_no_file(tmp_path):
    """A KeyboardInterrupt raised in a weakref callback of an import is printed as "Exception ignored" and
    lost, and hanim-sim ran on and wrote its file (exit 0). The handler first holds back every file not yet
    committed: the atomic writer refuses to commit, and the command ends as interrupted."""
    from hanim_tools import files
    from hanim_tools.cli.common import run_command

    target = tmp_path / "out.bin"

    def body() -> int:
        with files.atomic_writer(target) as f:
            f.write(b"half")
            files.cancel_writes()  # what the SIGINT handler does before the KeyboardInterrupt that is lost
        return 0

    try:
        assert run_command("hanim-export", body) == 130
        assert not target.exists() and not list(tmp_path.iterdir())
    finally:
        files._cancelled.clear()
    with files.atomic_writer(target) as f:  # and, cleared, writes commit again
        f.write(b"whole")
    assert target.read_bytes() == b"whole"


def test_hanim_demo_refuses_a_port_in_use_instead_of_using_a_strangers_server():
    """Issue 32, item 3: with another hanim-serve on its port, hanim-demo logged "cannot listen", kept running,
    streamed from the other server and reset it. It now names the port in use and ends, exit 2."""
    import socket as sk

    from .helpers import free_ports

    base = free_ports(18)
    stranger = sk.socket(sk.AF_INET, sk.SOCK_STREAM)
    try:
        stranger.bind(("127.0.0.1", base + 15))
        stranger.listen()
        r = subprocess.run([str(BIN / "hanim-demo"), "--port", str(base + 15), "--sensor-port", str(base),
                            "--http-port", str(base + 16)], capture_output=True, text=True, timeout=60)
    finally:
        stranger.close()
    assert r.returncode == 2, r.stderr
    assert f"port {base + 15}, hanim-serve's client port (--port), is in use" in r.stderr


def test_the_help_agrees_with_itself_and_a_port_in_use_is_named():
    """Issue 32, item 8: hanim-sim's help listed 5 of its 8 motions; hanim-stream's NATS group named
    --publish and --source, which it has not; the sensor port was --port in hanim-sim, the client port in
    hanim-serve; hanim-serve's limits showed no defaults; "Address already in use" named no port."""
    import socket as sk

    from hanim_tools.marg.sim import MOTIONS

    from .helpers import free_ports

    sim_help = run(str(BIN / "hanim-sim"), "--help").stdout
    assert all(m in sim_help for m in MOTIONS) and "--sensor-port" in sim_help
    stream_help = run(str(BIN / "hanim-stream"), "--help").stdout
    assert "for --publish, --source" not in stream_help and "--source" not in stream_help
    serve_help = " ".join(run(str(BIN / "hanim-serve"), "--help").stdout.split())
    assert "(default 64)" in serve_help and "(default 16)" in serve_help and "(default 4)" in serve_help
    assert "--host" in run(str(BIN / "hanim-replay"), "--help").stdout
    base = free_ports(17)
    held = sk.socket(sk.AF_INET, sk.SOCK_DGRAM)
    try:
        held.bind(("0.0.0.0", base + 3))
        r = run(str(BIN / "hanim-serve"), "--port", str(base + 16), "--sensor-port", str(base))
    finally:
        held.close()
    assert r.returncode == 2 and f":{base + 3}: Address already in use" in r.stderr, r.stderr


def test_a_leg_fit_without_a_standing_start_says_what_to_record(tmp_path):
    """Issue 32, item 1: the documented leg fit (a walk with no standing start) exited 2 with "the fitted legs
    are not a person's (thigh 0.007 m...)": its first still second was the walk's end. It now says so, and
    what to record."""
    raw = tmp_path / "walk.raw"
    assert run(str(BIN / "hanim-sim"), "--motion", "walk", "--no-send", "--raw", str(raw), "-q").returncode == 0
    r = run(str(BIN / "hanim-calibrate"), str(raw), "--body-out", str(tmp_path / "body.json"))
    assert r.returncode == 2 and "--hold 3" in r.stderr, r.stderr
    cal = tmp_path / "cal.json"
    assert run(str(BIN / "hanim-sim"), "--motion", "walk", "--no-send", "--calibration-out", str(cal), "--count", "1",
               "-q").returncode == 0
    r = run(str(BIN / "hanim-calibrate"), str(raw), "--calibration", str(cal), "--body-out", str(tmp_path / "body.json"))
    assert r.returncode == 2 and "follow its reset" in r.stderr and "--hold 3" in r.stderr, r.stderr


def test_hanim_view_takes_the_reset_time_its_message_suggests(tmp_path):
    """Issue 32, item 7: hanim-view raw.mcap suggested --reset-at SECONDS, which hanim-view rejected."""
    view_help = run(str(BIN / "hanim-view"), "--help").stdout
    assert "--reset-at" in view_help and "--calibration" in view_help
    r = run(str(BIN / "hanim-view"), str(tmp_path / "x.raw"), "--reset-at", "inf")
    assert r.returncode == 2 and "--reset-at" in r.stderr and "Traceback" not in r.stderr


def test_a_pose_reaches_x3d_output_too(tmp_path):
    """Issue 32, item 10: --pose was silently ignored for X3D output (the unposed file was written)."""
    import json as js

    pose = tmp_path / "pose.json"
    pose.write_text(js.dumps({"l_elbow": [1, 0, 0, 1.2]}))
    out = tmp_path / "p.x3d"
    r = run(str(BIN / "hanim-rebase"), "models/AndyLow.wrl", "-o", str(out), "--pose", str(pose))
    assert r.returncode == 0, r.stderr
    el = etree.parse(str(out)).find(".//HAnimJoint[@name='l_elbow']")
    assert [float(v) for v in el.get("rotation").split()] == pytest.approx([1, 0, 0, 1.2])
    assert x3d_schema("4.0").validate(etree.parse(str(out)))
    pose.write_text(js.dumps({"l_tail": [1, 0, 0, 1.2]}))
    r = run(str(BIN / "hanim-rebase"), "models/AndyLow.wrl", "-o", str(out), "--pose", str(pose))
    assert r.returncode == 2 and "l_tail" in r.stderr
