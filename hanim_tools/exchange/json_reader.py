"""The X3D JSON encoding (ISO/IEC 19776-5, ``.x3dj``) read back: JSON to X3D XML for the XML reader."""

from __future__ import annotations

import json
from typing import Any

from lxml import etree

from hanim_tools.errors import X3DInputError
from hanim_tools.exchange.x3d_fields import quote
from hanim_tools.scene import default_container

__all__ = ["json_to_xml"]


def _attr_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        if all(isinstance(v, str) for v in value):
            return " ".join(quote(v) for v in value)
        return " ".join(_attr_text(v) for v in value)
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def _json_element(parent: etree._Element, tag: str, body: Any, container: str | None, where: str) -> None:
    if not isinstance(body, dict):
        raise X3DInputError(f"{where}: {tag} must be a JSON object")
    el = etree.SubElement(parent, tag)
    for key, value in body.items():
        if key.startswith("@"):
            name = key[1:]
            el.set(name, value if isinstance(value, str) and name in ("DEF", "USE", "name") else _attr_text(value))
    if container is not None and container != default_container(tag, parent.tag, el.get("USE") is not None):
        el.set("containerField", container)
    for key, value in body.items():
        if key == "#sourceCode":
            el.text = etree.CDATA("\n" + "\n".join(value if isinstance(value, list) else [str(value)]) + "\n")
        elif key == "IS":
            is_el = etree.SubElement(el, "IS")
            for c in value.get("connect", []):
                etree.SubElement(is_el, "connect", nodeField=str(c.get("@nodeField", "")),
                                 protoField=str(c.get("@protoField", "")))
        elif key in ("field", "fieldValue", "connect"):
            for f in value:
                _json_element(el, key, f, None, where)
        elif key in ("ProtoInterface", "ProtoBody"):
            _json_element(el, key, value, None, where)
        elif key.startswith("-"):
            field = key[1:]
            for child in (value if isinstance(value, list) else [value]):
                if not isinstance(child, dict) or len(child) != 1:
                    raise X3DInputError(f"{where}: each node of {tag}.{field} must be an object with one key")
                (ctag, cbody), = child.items()
                if ctag.startswith("#"):
                    continue  # comments
                _json_element(el, ctag, cbody, None if tag in ("field", "fieldValue", "ProtoBody", "Scene")
                              else field, where)


def json_to_xml(text: str, filename: str = "<x3dj>") -> bytes:
    """An X3D JSON document as X3D XML bytes, for the XML reader."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise X3DInputError(f"{filename}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
    x3d = doc.get("X3D") if isinstance(doc, dict) else None
    if not isinstance(x3d, dict):
        raise X3DInputError(f"{filename}: expected an X3D JSON document (an object with the key \"X3D\")")
    root = etree.Element("X3D", profile=str(x3d.get("@profile", "Immersive")), version=str(x3d.get("@version", "")))
    head = etree.SubElement(root, "head")
    for tag, items in (x3d.get("head") or {}).items():
        for item in items if isinstance(items, list) else [items]:
            etree.SubElement(head, tag, {k[1:]: _attr_text(v) for k, v in item.items() if k.startswith("@")})
    scene_el = etree.SubElement(root, "Scene")
    for child in (x3d.get("Scene") or {}).get("-children", []):
        if not isinstance(child, dict) or len(child) != 1:
            raise X3DInputError(f"{filename}: each node of the Scene must be an object with one key")
        (tag, body), = child.items()
        if not tag.startswith("#"):
            _json_element(scene_el, tag, body, None, filename)
    return etree.tostring(root, encoding="UTF-8")
