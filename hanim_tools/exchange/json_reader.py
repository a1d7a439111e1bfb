"""The X3D JSON encoding (ISO/IEC 19776-5, ``.x3dj``) read back: JSON to X3D XML for the XML reader.

Whatever the JSON holds, the result is X3D XML or one :class:`X3DInputError` naming the file and
the node: every member is checked for the type the encoding gives it (objects for nodes, lists
for child lists and field declarations, strings or numbers or their lists for attributes), names
are XML names, values are XML text, and nodes nest at most :data:`MAX_DEPTH` deep (the XML
reader's own limit), so no input reaches Python's recursion limit or lxml's own errors.
"""

from __future__ import annotations

import json
import re
from typing import Any

from lxml import etree

from hanim_tools import jsonin
from hanim_tools.errors import X3DInputError
from hanim_tools.exchange.vrml_reader import MAX_DEPTH
from hanim_tools.exchange.x3d_fields import quote
from hanim_tools.scene import default_container

__all__ = ["json_to_xml", "MAX_DEPTH"]

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")
_XML_TEXT = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def _text(value: str, where: str) -> str:
    if _XML_TEXT.search(value):
        raise X3DInputError(f"{where}: holds a character XML cannot carry "
                            f"(U+{ord(_XML_TEXT.search(value).group()):04X})")
    return value


def _attr_text(value: Any, where: str, depth: int = 0) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _text(value, where)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise X3DInputError(f"{where}: {value} is not a number X3D can carry")
        return str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)
    if isinstance(value, list) and depth < 2:
        if all(isinstance(v, str) for v in value):
            return " ".join(quote(_text(v, where)) for v in value)
        return " ".join(_attr_text(v, where, depth + 1) for v in value)
    raise X3DInputError(f"{where}: a field value must be a string, a number, a boolean or a list of them, "
                        f"not {'a list nested that deep' if isinstance(value, list) else _kind(value)}")


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", type(None): "null"}.get(type(value), type(value).__name__)


def _name(name: Any, where: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        shown = repr(name)[:40]
        raise X3DInputError(f"{where}: {shown} is not a valid {what} name")
    return name


def _list(value: Any, where: str, what: str) -> list:
    if not isinstance(value, list):
        raise X3DInputError(f"{where}: {what} must be a JSON list, not {_kind(value)}")
    return value


def _object(value: Any, where: str, what: str) -> dict:
    if not isinstance(value, dict):
        raise X3DInputError(f"{where}: {what} must be a JSON object, not {_kind(value)}")
    return value


def _json_element(parent: etree._Element, tag: str, body: Any, container: str | None, where: str,
                  depth: int) -> None:
    if depth > MAX_DEPTH:
        raise X3DInputError(f"{where}: nodes nest more than {MAX_DEPTH} deep")
    _object(body, where, _name(tag, where, "node"))
    el = etree.SubElement(parent, tag)
    here = f"{where}: {tag}" + (f" {body['@DEF']}" if isinstance(body.get("@DEF"), str) else "")
    for key, value in body.items():
        if key.startswith("@"):
            name = _name(key[1:], here, "field")
            el.set(name, _text(value, here) if isinstance(value, str) and name in ("DEF", "USE", "name")
                   else _attr_text(value, f"{here}.{name}"))
    if container is not None and container != default_container(tag, parent.tag, el.get("USE") is not None):
        el.set("containerField", container)
    for key, value in body.items():
        if key == "#sourceCode":
            lines = value if isinstance(value, list) else [value]
            if not all(isinstance(x, str) for x in lines):
                raise X3DInputError(f"{here}: #sourceCode must be a string or a list of strings")
            code = _text("\n".join(lines), here)
            if "]]>" in code:
                raise X3DInputError(f"{here}: #sourceCode holds ']]>', which the XML encoding cannot carry")
            el.text = etree.CDATA("\n" + code + "\n")
        elif key == "IS":
            is_el = etree.SubElement(el, "IS")
            for c in _list(_object(value, here, "IS").get("connect", []), here, "IS.connect"):
                c = _object(c, here, "a connect")
                etree.SubElement(is_el, "connect", nodeField=_attr_text(c.get("@nodeField", ""), here),
                                 protoField=_attr_text(c.get("@protoField", ""), here))
        elif key in ("field", "fieldValue", "connect"):
            for f in _list(value, here, key):
                _json_element(el, key, f, None, where, depth + 1)
        elif key in ("ProtoInterface", "ProtoBody"):
            _json_element(el, key, value, None, where, depth + 1)
        elif key.startswith("-"):
            field = _name(key[1:], here, "field")
            for child in (value if isinstance(value, list) else [value]):
                if not isinstance(child, dict) or len(child) != 1:
                    raise X3DInputError(f"{here}: each node of {tag}.{field} must be an object with one key")
                (ctag, cbody), = child.items()
                if ctag.startswith("#"):
                    continue  # comments
                _json_element(el, ctag, cbody, None if tag in ("field", "fieldValue", "ProtoBody", "Scene")
                              else field, where, depth + 1)


def json_to_xml(text: str, filename: str = "<x3dj>") -> bytes:
    """An X3D JSON document as X3D XML bytes, for the XML reader."""
    try:
        doc = jsonin.loads(text)
    except json.JSONDecodeError as exc:
        raise X3DInputError(f"{filename}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
    except ValueError as exc:  # an integer past Python's digit limit
        raise X3DInputError(f"{filename}: not valid JSON here: {str(exc)[:120]}") from None
    except RecursionError:
        raise X3DInputError(f"{filename}: JSON nested too deep") from None
    x3d = doc.get("X3D") if isinstance(doc, dict) else None
    if not isinstance(x3d, dict):
        raise X3DInputError(f"{filename}: expected an X3D JSON document (an object with the key \"X3D\")")
    root = etree.Element("X3D", profile=_attr_text(x3d.get("@profile", "Immersive"), filename),
                         version=_attr_text(x3d.get("@version", ""), filename))
    head = etree.SubElement(root, "head")
    for tag, items in _object(x3d.get("head") or {}, filename, "head").items():
        for item in items if isinstance(items, list) else [items]:
            item = _object(item, filename, f"head.{_name(tag, filename, 'head')}")
            etree.SubElement(head, tag, {_name(k[1:], filename, "field"): _attr_text(v, f"{filename}: {tag}")
                                         for k, v in item.items() if k.startswith("@")})
    scene_el = etree.SubElement(root, "Scene")
    scene = _object(x3d.get("Scene") or {}, filename, "Scene")
    for child in _list(scene.get("-children", []), filename, "Scene.-children"):
        if not isinstance(child, dict) or len(child) != 1:
            raise X3DInputError(f"{filename}: each node of the Scene must be an object with one key")
        (tag, body), = child.items()
        if not tag.startswith("#"):
            _json_element(scene_el, tag, body, None, filename, 1)
    return etree.tostring(root, encoding="UTF-8")
