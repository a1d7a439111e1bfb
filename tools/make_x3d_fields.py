"""Derive the X3D field-type table (hanim_tools/data/x3d_fields.json) from the official X3D XML Schema.

The table holds facts of the standard (ISO/IEC 19775-1 as its XML Schema states them): for each
node, the SF/MF type of every field written as an attribute, and its default containerField.
Run from the checkout with the schema beside it:

    python tools/make_x3d_fields.py ../shared/schemas/x3d/x3d-4.0.xsd
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lxml import etree

XS = "{http://www.w3.org/2001/XMLSchema}"
SKIP = {"DEF", "USE", "class", "id", "style", "containerField"}


def main(xsd: str) -> None:
    root = etree.parse(xsd).getroot()
    simple = {}
    for st in root.iter(f"{XS}simpleType"):
        r = st.find(f"{XS}restriction")
        if st.get("name") and r is not None:
            simple[st.get("name")] = r.get("base")

    def resolve(t: str | None) -> str | None:
        seen = 0
        while t is not None and not (t.startswith(("SF", "MF")) and t[2:3].isupper()) and seen < 10:
            if t not in simple:
                return None if not t.startswith("xs:") else None
            t = simple.get(t)
            seen += 1
        return t if t and t.startswith(("SF", "MF")) else None

    def own(ct):
        """(base type, {field: type}, default container) of a complexType element."""
        ext = ct.find(f"{XS}complexContent/{XS}extension")
        holder = ext if ext is not None else ct
        fields, container = {}, None
        for a in holder.findall(f"{XS}attribute"):
            name = a.get("name")
            if name == "containerField":
                container = a.get("default")
            elif name and name not in SKIP:
                inline = a.find(f"{XS}simpleType/{XS}restriction")
                wanted = a.get("type") or (inline.get("base") if inline is not None else None)
                t = resolve(wanted)
                if t is None and wanted and (wanted.startswith("xs:") or wanted.endswith("Choices")):
                    t = "SFString"  # enumerated and name-like strings
                if t:
                    fields[name] = t
        return (ext.get("base") if ext is not None else None), fields, container

    types = {ct.get("name"): own(ct) for ct in root.findall(f"{XS}complexType") if ct.get("name")}

    def all_fields(base):
        out = {}
        while base in types:
            base, f, _ = types[base]
            out = {**f, **out}
        return out

    nodes = {}
    for el in root.findall(f"{XS}element"):
        ct = el.find(f"{XS}complexType")
        if ct is None or not el.get("name") or not el.get("name")[0].isupper():
            continue
        base, fields, container = own(ct)
        fields = {**all_fields(base), **fields}
        nodes[el.get("name")] = {"fields": dict(sorted(fields.items())), "container": container or "children"}
    out = Path(__file__).resolve().parents[1] / "hanim_tools" / "data" / "x3d_fields.json"
    out.write_text(json.dumps({"source": Path(xsd).name, "nodes": dict(sorted(nodes.items()))}, indent=0,
                              sort_keys=False) + "\n", encoding="utf-8")
    print(f"{out}: {len(nodes)} nodes")


if __name__ == "__main__":
    main(sys.argv[1])
