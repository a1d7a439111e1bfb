"""X3D XML to the ClassicVRML encoding (ISO/IEC 19776-2, ``.x3dv``).

The ClassicVRML encoding is read back by the VRML parser (:mod:`.vrml_reader`), which takes X3D's
statements and access names.
"""

from __future__ import annotations

from lxml import etree

from hanim_tools.exchange.x3d_fields import SKIP, SPECIAL, FieldTypes, document, guess_type, quote, strings

__all__ = ["xml_to_classic"]

_ACCESS_CLASSIC = {"initializeOnly": "initializeOnly", "inputOutput": "inputOutput", "inputOnly": "inputOnly",
                   "outputOnly": "outputOnly", "field": "initializeOnly", "exposedField": "inputOutput",
                   "eventIn": "inputOnly", "eventOut": "outputOnly"}


def _classic_value(ftype: str | None, text: str) -> str:
    t = ftype or guess_type(text)
    if t == "SFString":
        return quote(text)
    if t == "MFString":
        return "[ " + " ".join(quote(s) for s in strings(text)) + " ]"
    if t in ("SFBool", "MFBool"):
        words = ["TRUE" if w.lower() == "true" else "FALSE" for w in text.replace(",", " ").split()]
        return words[0] if t == "SFBool" and words else "[ " + " ".join(words) + " ]"
    if t.startswith("MF"):
        return "[ " + text.strip() + " ]"
    return text.strip()


class _Classic:
    def __init__(self) -> None:
        self.types = FieldTypes()
        self.lines: list[str] = []

    def emit(self, depth: int, text: str) -> None:
        self.lines.append("  " * depth + text)

    def statement(self, el: etree._Element, depth: int) -> None:
        tag = el.tag
        if not isinstance(tag, str):
            return
        if tag == "ROUTE":
            self.emit(depth, f"ROUTE {el.get('fromNode')}.{el.get('fromField')} TO {el.get('toNode')}."
                             f"{el.get('toField')}")
        elif tag == "ProtoDeclare":
            self.proto(el, depth)
        elif tag == "ExternProtoDeclare":
            self.types.declare(el)
            self.emit(depth, f"EXTERNPROTO {el.get('name')} [")
            for f in el.findall("field"):
                self.emit(depth + 1, f"{_ACCESS_CLASSIC.get(f.get('accessType', ''), 'inputOutput')} "
                                     f"{f.get('type')} {f.get('name')}")
            self.emit(depth, "] " + _classic_value("MFString", el.get("url", "")))
        elif tag not in SPECIAL:
            self.node(el, depth, prefix="")

    def proto(self, el: etree._Element, depth: int) -> None:
        self.types.declare(el)
        self.emit(depth, f"PROTO {el.get('name')} [")
        interface = el.find("ProtoInterface")
        for f in (interface.findall("field") if interface is not None else []):
            self.field_decl(f, depth + 1, None)
        self.emit(depth, "]")
        self.emit(depth, "{")
        body = el.find("ProtoBody")
        for c in (body if body is not None else []):
            self.statement(c, depth + 1)
        self.emit(depth, "}")

    def field_decl(self, f: etree._Element, depth: int, links: dict[str, str] | None) -> None:
        head = f"{_ACCESS_CLASSIC.get(f.get('accessType', ''), 'initializeOnly')} {f.get('type')} {f.get('name')}"
        if links and f.get("name") in links:
            self.emit(depth, f"{head} IS {links[f.get('name')]}")
            return
        self.value_of(f, f.get("type", ""), head, depth, f.get("value"))

    def value_of(self, holder: etree._Element, ftype: str, head: str, depth: int, value: str | None) -> None:
        """``head`` and the value a <field> or <fieldValue> holds: child nodes, or its value attribute."""
        nodes = [c for c in holder if isinstance(c.tag, str) and c.tag not in SPECIAL]
        if ftype in ("SFNode", "MFNode") or nodes:
            if ftype == "SFNode" or (not ftype and len(nodes) == 1):
                if nodes:
                    self.node(nodes[0], depth, prefix=head + " ")
                else:
                    self.emit(depth, head + " NULL")
            else:
                self.emit(depth, head + " [")
                for n in nodes:
                    self.node(n, depth + 1, prefix="")
                self.emit(depth, "]")
        elif value is not None:
            self.emit(depth, f"{head} {_classic_value(ftype or None, value)}")
        elif holder.tag == "field":
            self.emit(depth, head)

    def node(self, el: etree._Element, depth: int, prefix: str) -> None:
        tag = el.get("name") if el.tag == "ProtoInstance" else el.tag
        if el.get("USE"):
            self.emit(depth, f"{prefix}USE {el.get('USE')}")
            return
        d = f"DEF {el.get('DEF')} " if el.get("DEF") else ""
        self.emit(depth, f"{prefix}{d}{tag} {{")
        links = {c.get("nodeField"): c.get("protoField") for c in el.findall("IS/connect")}
        if el.tag == "Script":
            for f in el.findall("field"):
                self.field_decl(f, depth + 1, links)
            links = {k: v for k, v in links.items() if k not in {f.get("name") for f in el.findall("field")}}
            code = (el.text or "").strip()
            if code:
                self.emit(depth + 1, "url [ " + quote(code) + " ]")
        for attr, value in el.attrib.items():
            if attr in SKIP or attr.startswith("{") or (el.tag == "ProtoInstance" and attr == "name"):
                continue
            self.emit(depth + 1, f"{attr} {_classic_value(self.types.of(el, attr), value)}")
        for node_field, proto_field in links.items():
            self.emit(depth + 1, f"{node_field} IS {proto_field}")
        if el.tag == "ProtoInstance":
            types = self.types.protos.get(el.get("name", ""), {})
            for fv in el.findall("fieldValue"):
                name = fv.get("name", "")
                self.value_of(fv, types.get(name, ""), name, depth + 1, fv.get("value"))
        for field, kids in self.types.children_by_field(el):
            if self.types.single(el, field) and len(kids) == 1:
                self.node(kids[0], depth + 1, prefix=field + " ")
            else:
                self.emit(depth + 1, field + " [")
                for k in kids:
                    self.node(k, depth + 2, prefix="")
                self.emit(depth + 1, "]")
        self.emit(depth, "}")


def xml_to_classic(data: bytes) -> bytes:
    """An X3D XML document in the ClassicVRML encoding (UTF-8 bytes)."""
    root = document(data)
    w = _Classic()
    w.lines.append(f"#X3D V{root.get('version', '4.0')} utf8")
    w.lines.append(f"PROFILE {root.get('profile', 'Immersive')}")
    head = root.find("head")
    for c in (head if head is not None else []):
        if c.tag == "component":
            w.lines.append(f"COMPONENT {c.get('name')}:{c.get('level', '1')}")
        elif c.tag == "meta":
            w.lines.append(f"META {quote(c.get('name', ''))} {quote(c.get('content', ''))}")
    w.lines.append("")
    for el in root.find("Scene"):
        w.statement(el, 0)
    return ("\n".join(w.lines) + "\n").encode("utf-8")
