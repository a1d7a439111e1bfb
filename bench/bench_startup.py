"""Start-up of every console script, the bundled conversion as a whole process, and Nancy against x3d-tidy.

    python bench/bench_startup.py [--repeat 9] [--x3d-tidy DIR]

Each row is the median over ``--repeat`` runs of a fresh process: wall time and CPU time (user +
system, from the child's rusage), with the package's bytecode compiled first (as pip does when it
installs a wheel, and ``make`` does for the checkout). ``--help`` measures what a command costs before it does anything:
its imports. x3d-tidy 3.0.10 (npm) converts Nancy as a reference: it is installed into DIR (default
a cache folder) with ``npm install --ignore-scripts x3d-tidy@3.0.10``; its canvas dependency
(skia-canvas, whose native part is a download from GitHub) is replaced by an empty class, which a
conversion never draws with, and Node 20 gets ``Float16Array`` as an alias (x3d-tidy's X_ITE names it
for GPU texture formats only). Without npm the comparison is left out.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import ROOT, machine, write_section  # noqa: E402

BIN = Path(sys.executable).parent
NANCY = ROOT.parent / "shared" / "data" / "hanim" / "nancy.wrl"
SCRIPTS = ["hanim-rebase", "hanim-sim", "hanim-calibrate", "hanim-serve", "hanim-stream", "hanim-view", "hanim-demo",
           "hanim-record", "hanim-replay", "hanim-export"]
TIDY_VERSION = "3.0.10"


def run(cmd: list[str], repeat: int, env=None) -> tuple[float, float]:
    """Median wall and CPU seconds of ``cmd`` as a fresh process."""
    walls, cpus = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        _, status, usage = os.wait4(p.pid, 0)
        walls.append(time.perf_counter() - t0)
        cpus.append(usage.ru_utime + usage.ru_stime)
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} exited with {p.returncode}")
    return statistics.median(walls), statistics.median(cpus)


def x3d_tidy(folder: Path) -> list[str] | None:
    """The command that runs x3d-tidy, installed into ``folder`` if it is not there yet (None without npm)."""
    main = folder / "node_modules" / "x3d-tidy" / "bin" / "x3d-tidy.js"
    if not main.exists():
        if shutil.which("npm") is None:
            return None
        folder.mkdir(parents=True, exist_ok=True)
        subprocess.run(["npm", "install", "--prefix", str(folder), "--ignore-scripts", "--no-audit", "--no-fund",
                        f"x3d-tidy@{TIDY_VERSION}"], check=True, stdout=subprocess.DEVNULL)
        canvas = folder / "node_modules" / "skia-canvas" / "lib" / "index.js"
        canvas.write_text("class Canvas { constructor () { this.width = 300; this.height = 150; }\n"
                          "  getContext () { return { canvas: this }; } toURLSync () { return ''; } }\n"
                          "module.exports = { Canvas };\n")
    shim = folder / "float16.js"
    shim.write_text("if (typeof globalThis.Float16Array === 'undefined') globalThis.Float16Array = Float32Array;\n")
    return ["node", "-r", str(shim), str(main)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--x3d-tidy", type=Path, default=Path(tempfile.gettempdir()) / "hanim-bench-x3d-tidy")
    args = ap.parse_args()
    out = tempfile.mkdtemp()
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "hanim_tools")], check=True)
    rows = []
    for s in SCRIPTS:
        wall, cpu = run([str(BIN / s), "--help"], args.repeat)
        rows.append(f"| `{s} --help` | {wall:.3f} | {cpu:.3f} |")
    andy_wall, andy_cpu = run([str(BIN / "hanim-rebase"), str(ROOT / "models" / "AndyLow.wrl"), "-o",
                               f"{out}/Andy.x3d"], args.repeat)
    rows.append(f"| `hanim-rebase models/AndyLow.wrl -o Andy.x3d` | {andy_wall:.3f} | {andy_cpu:.3f} |")
    lines = [f"Command: `python bench/bench_startup.py --repeat {args.repeat}` on {machine()}.",
             "Median of fresh processes: wall seconds, and CPU seconds (user + system of the process).", "",
             "| command | wall s | CPU s |", "| --- | ---: | ---: |", *rows, ""]
    verdict = f"Target: the bundled conversion at most 0.2 s as a whole process (got {andy_wall:.3f} s)."
    if NANCY.exists():
        ours = run([str(BIN / "hanim-rebase"), str(NANCY), "-o", f"{out}/nancy.x3d", "-q"], args.repeat)
        tidy = x3d_tidy(args.x3d_tidy)
        if tidy is not None:
            theirs = run([*tidy, "-i", str(NANCY), "-o", f"{out}/nancy-tidy.x3d"], args.repeat)
            ratio = theirs[1] / ours[1]
            lines += ["| Nancy (nancy.wrl to X3D) | wall s | CPU s |", "| --- | ---: | ---: |",
                      f"| hanim-rebase | {ours[0]:.3f} | {ours[1]:.3f} |",
                      f"| x3d-tidy {TIDY_VERSION} (Node {subprocess.run(['node', '--version'], capture_output=True, text=True).stdout.strip()}) | {theirs[0]:.3f} | {theirs[1]:.3f} |", "",
                      f"hanim-rebase converts Nancy in {1 / ratio:.3f} of x3d-tidy's CPU time: **{ratio:.1f} times "
                      f"faster** (target: at least 10).", ""]
        else:
            lines += ["x3d-tidy not measured: npm is not on this machine.", ""]
    lines.append(verdict)
    shutil.rmtree(out, ignore_errors=True)
    text = "\n".join(lines)
    print(text)
    write_section("bench_startup", "## Start-up\n\n" + text)


if __name__ == "__main__":
    main()
