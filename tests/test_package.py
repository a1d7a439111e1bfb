"""The package outside the checkout: built as a wheel, installed into a fresh virtual environment,
every console script run from a temporary directory."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from .helpers import ANDYLOW

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ["hanim-rebase", "hanim-sim", "hanim-calibrate", "hanim-serve", "hanim-stream", "hanim-view", "hanim-demo"]


@pytest.mark.slow
def test_the_wheel_works_outside_the_checkout(tmp_path):
    pytest.importorskip("setuptools")
    wheels = tmp_path / "wheels"
    # Built from a copy of the sources: setuptools leaves a build/ folder behind, which must
    # neither land in the checkout nor feed stale modules into later wheels.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "node_modules", "build", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", ".hypothesis"))
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(wheels), str(src)], capture_output=True, text=True, timeout=300)
    if build.returncode and "No module named 'wheel'" in build.stderr + build.stdout:
        pytest.skip("the 'wheel' package is not installed here")
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("hanim_tools-*.whl")
    env_dir = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True, timeout=120)
    site = Path(subprocess.run([str(env_dir / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # The dependencies come from this environment's site-packages (a path line, so its .pth
    # files, among them the checkout's editable install, are not run); the package from the wheel.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--ignore-installed", "-q", "--prefix", str(env_dir), str(wheel)],
                   check=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "HOME": str(work), "LANG": "C.UTF-8"}
    py = str(env_dir / "bin" / "python")

    def run(*args, **kw):
        return subprocess.run(list(args), cwd=work, env={**env, **kw.pop("env", {})}, capture_output=True,
                              text=True, timeout=120)

    where = run(py, "-c", "import hanim_tools, hanim_tools.files as f; print(hanim_tools.__file__); "
                          "print(f.bundled_model())")
    assert where.returncode == 0, where.stderr
    pkg, model = where.stdout.split()
    assert str(ROOT) not in pkg and Path(model).is_file()  # the installed copy, with its bundled model
    for script in SCRIPTS:
        p = run(py, str(env_dir / "bin" / script), "--help")  # the venv's python, whatever the shebang
        assert p.returncode == 0 and "usage:" in p.stdout, (script, p.stderr)
    p = run(py, str(env_dir / "bin" / "hanim-rebase"), model, "-o", "Andy.x3d")
    assert p.returncode == 0 and (work / "Andy.x3d").read_bytes() == (ROOT / "tests" / "golden" / "Andy.x3d").read_bytes()
    p = run(py, str(env_dir / "bin" / "hanim-sim"), "--no-send", "--calibration-out", "cal.json", "-q")
    assert p.returncode == 0 and (work / "cal.json").exists()
    # Without X_ITE the viewer says in one line how to get it.
    p = run(py, str(env_dir / "bin" / "hanim-view"), "--http-port", "0")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "npm install --prefix ~/.local/share/hanim-tools x_ite" in lines[0]
    if (ROOT / "node_modules" / "x_ite" / "dist" / "x_ite.min.js").exists():
        code = ("import asyncio, types; from hanim_tools.cli.view import start_viewer\n"
                "async def m():\n"
                "    v = await start_viewer(None, 'view', types.SimpleNamespace(http_host='127.0.0.1', http_port=0,"
                " allow_origin=[]))\n"
                "    print(v.xite); await v.close()\n"
                "asyncio.run(m())")
        p = run(py, "-c", code, env={"HANIM_XITE_DIR": str(ROOT / "node_modules" / "x_ite" / "dist")})
        assert p.returncode == 0 and "x_ite" in p.stdout, p.stderr
    assert os.listdir(work)  # everything was written here, not in the checkout


def test_the_conversion_path_imports_no_scipy_asyncio_or_network_library(tmp_path):
    """hanim-rebase starts fast: converting (VRML97 to X3D, and X3D to its other encodings) imports neither
    scipy nor asyncio nor any network or recording library."""
    import subprocess
    import sys

    code = f"""
import sys
from hanim_tools.cli.rebase import main
assert main([{str(ANDYLOW)!r}, "-o", {str(tmp_path / 'a.x3d')!r}, "-q"]) == 0
assert main([{str(tmp_path / 'a.x3d')!r}, "-o", {str(tmp_path / 'a.x3dj')!r}, "-q"]) == 0
assert main([{str(tmp_path / 'a.x3dj')!r}, "-o", {str(tmp_path / 'b.x3dv')!r}, "-q"]) == 0
print(" ".join(sorted(m for m in sys.modules if m.split(".")[0] in {{
    "scipy", "asyncio", "socket", "ssl", "nats", "websockets", "mcap", "pythonosc", "vqf", "trimesh", "pxr"}})))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_no_wait_for_that_can_swallow_a_cancellation():
    """Python 3.11's asyncio.wait_for returns the inner result when a cancellation arrives as the inner
    await completes (CPython gh-86296): a SIGINT that lands as a datagram or a ping arrives is lost and
    the command never ends. The library waits with ``asyncio.timeout``, which passes it on."""
    found = [f"{p.relative_to(ROOT)}:{n}" for p in sorted((ROOT / "hanim_tools").rglob("*.py"))
             for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if "wait_for(" in line]
    assert found == []


def test_no_module_is_over_500_lines():
    """Issue 19, item 8: a module a newcomer can read; past 500 lines it is split by concern (as
    mutup/protocol.py was into the connections and their framing)."""
    long = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / "hanim_tools").rglob("*.py"))
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 500}
    assert long == {}


def test_no_function_is_over_80_lines():
    """Issue 28, item 6: seven functions ran past 80 lines (stage_from_humanoid 228, RootTracker.update 114,
    write_gltf 103, reduce_to_andy15 101, ...); each is cut along its seams, and none grows back."""

    long = {f"{p.relative_to(ROOT)}:{n.name}": n.end_lineno - n.lineno + 1
            for p in sorted((ROOT / "hanim_tools").rglob("*.py"))
            for n in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80}
    assert long == {}


# The seven floors, read from docs/architecture.md's drawing (so the page and the code cannot part): a package
# imports only packages on floors below its own (the bottom floor's modules may import each other, without
# a circle). Every import counts, those inside functions too.
def _floors_of_the_page() -> dict[str, int]:
    import re

    pkg = ROOT / "hanim_tools"
    floors: dict[str, int] = {}
    for line in (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8").splitlines():
        m = re.match(r"\s*floor (\d)\s+(.*)", line)
        if not m:
            continue
        for token in m.group(2).split():  # the names, up to the words that say what the floor holds
            name = token.rstrip("/").removesuffix(".py")
            if not ((pkg / name).is_dir() or (pkg / f"{name}.py").is_file()):
                break
            floors[name] = int(m.group(1))
    return floors


FLOORS = {**_floors_of_the_page(), "__main__": 7, "__init__": 7}  # the entry points, above every floor


def test_the_page_draws_seven_floors():
    assert sorted(set(FLOORS.values()) - {7}) == list(range(7))
    assert {"cli", "adapters", "recording", "files", "motion", "humanoid", "errors", "formats"} <= set(FLOORS)


def _imports(path):

    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hanim_tools"):
            if node.module == "hanim_tools":
                yield from (a.name for a in node.names)
            else:
                yield node.module.split(".")[1]
        elif isinstance(node, ast.Import):
            yield from (a.name.split(".")[1] for a in node.names if a.name.startswith("hanim_tools."))


def test_every_import_keeps_to_the_seven_floors():
    pkg = ROOT / "hanim_tools"
    wrong = []
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(pkg)
        home = rel.parts[0][:-3] if len(rel.parts) == 1 else rel.parts[0]
        assert home in FLOORS, f"{rel}: a package the floors do not name; add it to docs/architecture.md and here"
        for target in _imports(path):
            if target == "__version__" or target == home:
                continue
            assert target in FLOORS, f"{rel} imports hanim_tools.{target}, which the floors do not name"
            if FLOORS[target] > FLOORS[home] or (FLOORS[target] == FLOORS[home] and FLOORS[home] != 0):
                wrong.append(f"{rel} (floor {FLOORS[home]}) imports {target} (floor {FLOORS[target]})")
    assert wrong == [], "\n".join(wrong)


# The server's core and what it owns (docs/architecture.md, "The server"): everything else may call the
# core's methods and read what it shows, never write its state.
_CORE_SIDE = {"core.py", "links.py", "performer.py", "hub.py", "resets.py", "config.py", "limits.py", "actions.py",
              "events.py", "protocol.py", "offline.py"}


def _written_chains(tree):
    """Each attribute chain an assignment writes through (``self._core.stats.x += 1``: self, _core, stats, x)."""
    for node in ast.walk(tree):
        targets = node.targets if isinstance(node, ast.Assign) else (
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else [])
        for t in targets:
            for sub in ast.walk(t):
                if isinstance(sub, ast.Attribute) and not isinstance(getattr(sub, "ctx", None), ast.Load):
                    chain, x = [sub.attr], sub.value
                    while isinstance(x, (ast.Attribute, ast.Subscript)):
                        chain.append(x.attr if isinstance(x, ast.Attribute) else "[]")
                        x = x.value
                    if isinstance(x, ast.Name):
                        chain.append(x.id)
                    yield node.lineno, list(reversed(chain))


def test_nothing_outside_the_core_writes_its_state():
    pkg = ROOT / "hanim_tools"
    wrong = []
    for path in sorted(pkg.rglob("*.py")):
        if path.parent.name == "mutup" and path.name in _CORE_SIDE:
            continue
        for line, chain in _written_chains(ast.parse(path.read_text())):
            if any(name in ("core", "_core") for name in chain[:-1]):
                wrong.append(f"{path.relative_to(pkg)}:{line} writes {'.'.join(chain)}")
    assert wrong == [], "\n".join(wrong)


def test_the_check_for_core_writes_sees_them():
    tree = ast.parse("self._core.stats.rejected += n\ncore.links.udp_port = 5\nself.core = c\nx = core.stats\n"
                     "self.core.performers[k].upstream = True\n")
    found = [chain for _, chain in _written_chains(tree) if any(n in ("core", "_core") for n in chain[:-1])]
    assert found == [["self", "_core", "stats", "rejected"], ["core", "links", "udp_port"],
                     ["self", "core", "performers", "[]", "upstream"]]
