#!/usr/bin/env python3
"""Benchmark hanim-rebase: parse, extract, rebase and write times, and whole runs.

Inputs: the bundled AndyLow, ../shared/data/hanim/nancy.wrl (if present), and
AndyLow subdivided (trimesh's midpoint subdivision, closed meshes stay closed)
to about 0.5 and 1 million vertices, written as VRML97 like the original.

Run ``python bench/bench_rebase.py`` (or ``make bench``); it prints a table
and rewrites its section of docs/benchmarks.md. Medians of several runs.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import ROOT, machine, median_time, write_section  # noqa: E402
from hanim_tools.cli import rebase as rebase_cli
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d  # noqa: E402
from hanim_tools.exchange.numfmt import format_floats, format_ints  # noqa: E402
from hanim_tools.humanoid import extract, rebase

ANDYLOW = ROOT / "models" / "AndyLow.wrl"
NANCY = ROOT.parent / "shared" / "data" / "hanim" / "nancy.wrl"


def subdivided_andylow(target: int) -> str:
    """AndyLow's text with every segment mesh subdivided to about ``target`` vertices in all."""
    text = ANDYLOW.read_text()
    scene = vrml.parse(text, "AndyLow.wrl")
    coords = [n for n in scene.walk() if n.type == "IndexedFaceSet"]
    meshes = []
    for ifs in coords:
        pts = ifs.fields["coord"].fields["point"]
        faces = ifs.fields["coordIndex"].reshape(-1, 4)[:, :3]
        meshes.append((pts, faces))
    total = sum(len(p) for p, _ in meshes)
    # Whole subdivision steps (x4 faces, about x4 vertices), then a part of the faces once more.
    while total * 4 <= target:
        meshes = [trimesh.remesh.subdivide(p, f) for p, f in meshes]
        total = sum(len(p) for p, _ in meshes)
    if total < target:
        frac = (target - total) / (3.0 * total)
        new = []
        for p, f in meshes:
            k = int(len(f) * frac)
            new.append(trimesh.remesh.subdivide(p, f, face_index=np.arange(k)) if k else (p, f))
        meshes = new
    out = []
    pos = 0
    # Replace each IndexedFaceSet's arrays in document order.
    for (pts, faces), ifs in zip(meshes, coords):
        start = text.index("coord Coordinate { point [", pos)
        end = text.index("]\n", text.index("coordIndex [", start)) + 1
        idx = np.hstack([faces, -np.ones((len(faces), 1), dtype=np.int64)])
        out.append(text[pos:start])
        out.append("coord Coordinate { point [ " + format_floats(pts, group=3) + " ] }\n"
                   "        coordIndex [ " + format_ints(idx) + " ]")
        pos = end
    out.append(text[pos:])
    return "".join(out)


def stage_times(text: str, name: str, repeat: int) -> dict[str, float]:
    scene = vrml.parse(text, name)
    h = extract.from_scene(scene)
    r = rebase.rebase(h)
    return {
        "parse": median_time(lambda: vrml.parse(text, name), repeat),
        "extract": median_time(lambda: extract.from_scene(scene), repeat),
        "rebase": median_time(lambda: rebase.rebase(h), repeat),
        "write": median_time(lambda: x3d.to_x3d(r), repeat),
        "vertices": sum(j.segment.vertex_count for j in h.root.walk() if j.segment),
    }


def end_to_end(path: Path, out: Path, repeat: int) -> float:
    return median_time(lambda: rebase_cli.main([str(path), "-o", str(out)]), repeat)


def process_time(path: Path, out: Path, repeat: int) -> float:
    exe = Path(sys.executable).parent / "hanim-rebase"
    cmd = [str(exe), str(path), "-o", str(out)]
    return median_time(lambda: subprocess.run(cmd, check=True), repeat)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        inputs = [("AndyLow", ANDYLOW)]
        if NANCY.exists():
            inputs.append(("nancy.wrl", NANCY))
        for label, target in (("AndyLow x0.5M", 500_000), ("AndyLow x1M", 1_000_000)):
            p = tmpd / f"big{target}.wrl"
            p.write_text(subdivided_andylow(target))
            inputs.append((label, p))
        for label, path in inputs:
            big = path.stat().st_size > 10_000_000
            rep = max(3, args.repeat // 2) if big else args.repeat
            st = stage_times(path.read_text(), path.name, rep)
            e2e = end_to_end(path, tmpd / "out.x3d", rep)
            proc = process_time(path, tmpd / "out.x3d", rep)
            rows.append((label, st, e2e, proc, path.stat().st_size))
            print(f"{label:15} {st['vertices']:>9} verts  parse {st['parse']:.3f}  extract {st['extract']:.3f}"
                  f"  rebase {st['rebase']:.3f}  write {st['write']:.3f}  in-process {e2e:.3f}  process {proc:.3f} s",
                  flush=True)
    by = {r[0]: r for r in rows}
    ratio = by["AndyLow x1M"][2] / by["AndyLow x0.5M"][2]
    vratio = by["AndyLow x1M"][1]["vertices"] / by["AndyLow x0.5M"][1]["vertices"]
    lines = [
        "## hanim-rebase",
        "",
        f"Command: `python bench/bench_rebase.py --repeat {args.repeat}` on {machine()}.",
        "Median wall times in seconds. *in-process* is `hanim-rebase` called as a function (read, parse,",
        "extract, rebase, write the file); *process* is the whole command, interpreter start included.",
        "",
        "| input | vertices | file MB | parse | extract | rebase | write | in-process | process |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for label, st, e2e, proc, size in rows:
        lines.append(f"| {label} | {st['vertices']:,} | {size / 1e6:.1f} | {st['parse']:.3f} | {st['extract']:.3f} | "
                     f"{st['rebase']:.3f} | {st['write']:.3f} | {e2e:.3f} | {proc:.3f} |")
    lines += [
        "",
        f"Scaling: {vratio:.2f}x the vertices took {ratio:.2f}x the in-process time (target: at most 2.2x for 2x).",
        f"Targets: the million-vertex humanoid end to end under 5 s (got {by['AndyLow x1M'][3]:.2f} s as a process);",
        f"AndyLow's whole process under 0.5 s (got {by['AndyLow'][3]:.3f} s).",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_rebase", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
