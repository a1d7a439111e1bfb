#!/usr/bin/env python3
"""What the converter keeps of real scenes: per file, nodes in and out by type, ROUTEs, and the time.

Inputs: every humanoid of ../shared/data/hanim/corpus/, Nancy and the bundled AndyLow. Each is
converted to X3D in the default layout (``hanim-rebase FILE -o OUT.x3d``, in process); the source's
nodes are counted by their X3D type (each DEF'd node once; H-Anim 1.1 PROTO instances as the HAnim
nodes they become, other PROTOs' instances as ProtoInstance), and so are the output's. A type with
fewer nodes out than in is listed with the reason.

Run ``python bench/bench_corpus.py``; it prints the table and rewrites its section of
docs/benchmarks.md. Times are medians of several runs (read, rebase, write).
"""

from __future__ import annotations

import logging
import sys
from collections import Counter
from pathlib import Path

from lxml import etree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import ROOT, machine, median_time, write_section  # noqa: E402
from hanim_tools import files, scene  # noqa: E402
from hanim_tools.exchange import vrml_reader as vrml
from hanim_tools.exchange import x3d_writer as x3d  # noqa: E402
from hanim_tools.humanoid.model import SCRIPT_NAME  # noqa: E402
from hanim_tools.humanoid.rebase import rebase  # noqa: E402

CORPUS = ROOT.parent / "shared" / "data" / "hanim" / "corpus"
NANCY = ROOT.parent / "shared" / "data" / "hanim" / "nancy.wrl"
_NOT_NODES = {"ROUTE", "field", "fieldValue", "IS", "connect", "meta", "head", "component", "unit", "X3D", "Scene",
              "ProtoInterface", "ProtoBody", "ProtoDeclare", "ExternProtoDeclare", "IMPORT", "EXPORT"}
# Why a type can have fewer nodes in the output than in the source; a loss counts as explained only
# when it is no larger than the source's nodes of that type inside segments.
REASONS = {
    "Transform": "Transforms inside a segment are folded into its rebased point geometry",
    "Group": "Groups inside a segment are folded into its rebased point geometry",
}


def _in_segments(path: Path) -> Counter:
    """The source's Transforms and Groups inside segments (each once)."""
    text = files.read_text(path)
    out: Counter = Counter()
    if text.lstrip().startswith("<"):
        root = etree.fromstring(text.encode("utf-8"), etree.XMLParser(huge_tree=True))
        for el in root.iter("Transform", "Group"):
            if el.get("USE") is None and any(a.tag == "HAnimSegment" for a in el.iterancestors()):
                out[el.tag] += 1
        return out
    s = vrml.parse(text, path.name)
    seen: set[int] = set()
    stack = [c for n in s.walk() if n.type in ("Segment", "HAnimSegment") for c in (n.get("children") or [])
             if isinstance(c, scene.Node)]
    while stack:
        n = stack.pop()
        if id(n) in seen or n.type in ("Joint", "HAnimJoint"):
            continue
        seen.add(id(n))
        if n.type in ("Transform", "Group"):
            out[n.type] += 1
        stack.extend(c for c in (n.get("children") or []) if isinstance(c, scene.Node))
    return out


def _xml_counts(root) -> tuple[Counter, int, int]:
    counts: Counter = Counter()
    routes = protos = 0
    for el in root.iter():
        if not isinstance(el.tag, str):
            continue
        if el.tag == "ROUTE":
            routes += 1
        elif el.tag in ("ProtoDeclare", "ExternProtoDeclare"):
            protos += 1
        elif el.tag not in _NOT_NODES and el.get("USE") is None:
            counts[el.tag] += 1
    return counts, routes, protos


def source_counts(path: Path) -> tuple[Counter, int, int]:
    text = files.read_text(path)
    if text.lstrip().startswith("<"):
        return _xml_counts(etree.fromstring(text.encode("utf-8"), etree.XMLParser(huge_tree=True)))
    s = vrml.parse(text, path.name)
    counts: Counter = Counter()
    seen: set[int] = set()
    # The bodies of H-Anim 1.1 PROTOs are not content: their instances become the X3D HAnim nodes.
    stack = list(s.nodes) + [n for p in s.protos.values() if p.name not in scene.HANIM_PROTOS for n in p.body]
    while stack:
        n = stack.pop()
        if id(n) in seen:
            continue
        seen.add(id(n))
        if n.proto is not None:
            counts["HAnim" + n.type if n.type in scene.HANIM_PROTOS else "ProtoInstance"] += 1
        else:
            counts[n.type] += 1
        for v in list(n.fields.values()) + [d.default for d in n.interface]:
            stack.extend(x for x in (v if isinstance(v, list) else [v]) if isinstance(x, scene.Node))
    for p in s.protos.values():  # nodes in PROTO interface defaults
        if p.name in scene.HANIM_PROTOS:
            continue
        for d in p.interface:
            stack.extend(x for x in (d.default if isinstance(d.default, list) else [d.default])
                         if isinstance(x, scene.Node))
    routes = len(s.routes) + sum(len(p.routes) for p in s.protos.values())
    protos = sum(1 for p in s.protos.values() if p.name not in scene.HANIM_PROTOS)
    return counts, routes, protos


class _Said(logging.Handler):
    """The USD writer's warnings and notes of what it does not carry."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "not written to USD" in text or "textures are not written" in text:
            self.lines.append(text.split(": ", 1)[-1])


def usd_row(path: Path) -> str:
    """What USD carries of a file (prims by type, and the source's shapes of point geometry and
    primitives they came from) and what the writer names as not carried."""
    from pxr import UsdGeom

    from hanim_tools.exchange.usd_writer import stage_from_humanoid

    said = _Said()
    logger = logging.getLogger("hanim_tools.exchange.usd_writer")
    logger.addHandler(said)
    old, logger.level = logger.level, logging.INFO
    logging.disable(logging.NOTSET)
    try:
        stage = stage_from_humanoid(rebase(files.read_humanoid(path)))
    finally:
        logging.disable(logging.WARNING)
        logger.removeHandler(said)
        logger.setLevel(old)
    kinds = Counter()
    for prim in stage.Traverse():
        for name, schema in (("Mesh", UsdGeom.Mesh), ("BasisCurves", UsdGeom.BasisCurves), ("Points", UsdGeom.Points)):
            if prim.IsA(schema):
                kinds[name] += 1
    carried = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "nothing"
    named = "; ".join(said.lines) or "nothing"
    return f"| {path.name} | {carried} | {named} |"


def main() -> None:
    logging.disable(logging.WARNING)
    paths = sorted(p for p in CORPUS.glob("*") if p.suffix in (".wrl", ".x3d")) if CORPUS.exists() else []
    paths += [p for p in (NANCY, ROOT / "models" / "AndyLow.wrl") if p.exists()]
    rows = ["| file | nodes in | nodes out | ROUTEs in → out | PROTOs in → out | fewer out than in | more out (why) "
            "| time (median) |", "| --- | ---: | ---: | --- | --- | --- | --- | ---: |"]
    unexplained = []
    for path in paths:
        def convert(p=path):
            return x3d.to_x3d(rebase(files.read_humanoid(p)), x3d.X3DOptions(title="out.x3d"))

        out = convert()
        t = median_time(convert, 5)
        cin, rin, pin = source_counts(path)
        cout, rout, pout = _xml_counts(etree.fromstring(out, etree.XMLParser(huge_tree=True)))
        cout["Script"] -= 1  # hanim-rebase's own MotionUpdater, added
        rout -= sum(1 for line in out.split(b"\n") if f'fromNode="{SCRIPT_NAME}"'.encode() in line)
        fewer = {k: cin[k] - cout[k] for k in cin if cout[k] < cin[k]}
        more = {k: cout[k] - cin[k] for k in cout if cout[k] > cin[k]}
        inside = _in_segments(path)
        for k, lost in fewer.items():
            if k not in REASONS or lost > inside[k]:
                unexplained.append(f"{path.name}: {k} {cin[k]} → {cout[k]}")
        fewer_text = "; ".join(f"{k} −{v} ({REASONS.get(k, 'UNEXPLAINED')})" for k, v in sorted(fewer.items())) or "none"
        more_text = ", ".join(f"{k} +{v}" for k, v in sorted(more.items())) or "none"
        rows.append(f"| {path.name} | {sum(cin.values())} | {sum(cout.values())} | {rin} → {rout} | {pin} → {pout} "
                    f"| {fewer_text} | {more_text} | {t * 1000:.0f} ms |")
    body = "\n".join([
        "## Whole scenes: nodes in and out",
        "",
        f"`python bench/bench_corpus.py` on {machine()}. Each file of `../shared/data/hanim/corpus/`, Nancy and "
        "AndyLow converted to X3D (default layout, read + rebase + write in process, median of 5). Nodes counted "
        "by X3D type, each DEF'd node once; hanim-rebase's own MotionUpdater Script and its ROUTEs are left out "
        "of the output's counts. \"More out\" is content the rebase adds: a Transform per kept piece of segment "
        "content that carries the segment's shift (the lists of joints and segments are USEs, not "
        "counted), each humanoid viewpoint is written inside an HAnimSite (X3D's `viewpoints` field holds "
        "sites), and shapes of a shared group written per use. A loss of Transforms or Groups counts as "
        "explained only when it is no larger than the source's count of them inside segments.",
        "",
        *rows,
        "",
        ("Every type with fewer nodes out than in has its reason." if not unexplained
         else "UNEXPLAINED losses: " + "; ".join(unexplained)),
    ])
    usd = ["| file | USD carries (prims bound to joints) | named as not carried (one line each) |",
           "| --- | --- | --- |"] + [usd_row(path) for path in paths]
    body += "\n\n" + "\n".join([
        "The same files to USD (UsdSkel): the point-based prims written, and what the writer names as not",
        "carried (a warning per kind, or with -v for nodes that draw nothing).", "", *usd])
    print(body)
    write_section("bench_corpus", body)


if __name__ == "__main__":
    main()
