"""Field values of the VRML97 classic encoding: numbers, strings, booleans, images, SF and MF fields.

A mixin of the parser (:mod:`.vrml`): it reads tokens through the parser's
``peek``/``next``/``error``. Large numeric MF arrays (``point``,
``coordIndex``) are cut out of the text and converted by numpy in one call;
only when that fast path fails does a token-by-token parse run, to say
exactly where and why. ISO/IEC 14772-1 clause 5 (field types).
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from hanim_tools.scene import VALUE_WIDTH, Node

__all__ = ["ValueParser", "describe_token"]

_HEX = re.compile(r"[+-]?0[xX]")
_NUMERIC_BYTES = np.zeros(256, dtype=bool)
_NUMERIC_BYTES[np.frombuffer(b"0123456789eE.+- \t\r\n\f\v,", dtype=np.uint8)] = True
_COMMENT = re.compile(r"#[^\r\n]*")
# The body of a numeric array up to its ']', stepping over comments (which may hold ']').
_ARRAY_BODY = re.compile(r"(?:[^\]#\"]+|#[^\r\n]*)*")
_UNESCAPE = re.compile(r"\\(.)", re.DOTALL)
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def _numeric_only(body: str) -> bool:
    """True when ``body`` holds only the characters of decimal numbers and separators.

    numpy's parser also takes 'nan', 'inf' and hex floats, which VRML does not;
    this check (vectorized: a regex over megabytes is slow) keeps them out.
    """
    if not body.isascii():
        return False
    return bool(_NUMERIC_BYTES[np.frombuffer(body.encode("ascii"), dtype=np.uint8)].all())


def describe_token(tok: tuple) -> str:
    kind, text = tok[0], tok[1]
    if kind == "eof":
        return "end of file"
    if len(text) > 40:
        text = text[:37] + "..."
    return f"'{text}'"


class ValueParser:
    """Value parsing for the VRML parser (needs its peek, next, accept, expect, error, expected)."""

    def value(self, ftype: str | None, what: str) -> Any:
        if ftype is None:
            return self.guess_value(what)
        kind = ftype[2:]
        mf = ftype.startswith("MF")
        if kind == "Node":
            return self.mf_nodes(what) if mf else self.sf_node(what)
        if kind == "String":
            return self.mf(self.sf_string, what) if mf else self.sf_string(what)
        if kind == "Bool":
            return self.mf(self.sf_bool, what) if mf else self.sf_bool(what)
        if kind == "Image":
            return self.image(what)
        width = VALUE_WIDTH[kind]
        integer = kind == "Int32"
        if mf:
            return self.mf_numbers(width, integer, what, ftype)
        values = self.numbers(width, integer, what, ftype)
        return values[0] if width == 1 else tuple(values)

    def sf_node(self, what: str) -> Node | None:
        tok = self.peek()
        if tok[0] == "id" and tok[1] == "NULL":
            self.next()
            return None
        if tok[0] != "id":
            raise self.expected(f"a node or NULL for {what}")
        return self.node_statement()

    def mf_nodes(self, what: str) -> list[Node]:
        if self.accept("["):
            nodes = []
            while not self.accept("]"):
                tok = self.peek()
                if tok[0] != "id" or tok[1] in ("TO", "IS", "TRUE", "FALSE"):
                    raise self.expected(f"a node or ']' in {what}")
                if tok[1] in ("PROTO", "EXTERNPROTO", "ROUTE"):
                    self.statement()
                    continue
                if tok[1] == "NULL":
                    self.next()
                    continue
                nodes.append(self.node_statement())
            return nodes
        node = self.sf_node(what)
        return [] if node is None else [node]

    def mf(self, one, what: str) -> list:
        if self.accept("["):
            out = []
            while not self.accept("]"):
                out.append(one(what))
            return out
        return [one(what)]

    def sf_string(self, what: str) -> str:
        tok = self.peek()
        if tok[0] != "str":
            raise self.expected(f"a string for {what}")
        self.next()
        return _UNESCAPE.sub(r"\1", tok[1][1:-1])

    def sf_bool(self, what: str) -> bool:
        tok = self.peek()
        if tok[0] == "id" and tok[1] in ("TRUE", "FALSE"):
            self.next()
            return tok[1] == "TRUE"
        raise self.expected(f"TRUE or FALSE for {what}")

    def number(self, integer: bool, what: str) -> float | int:
        tok = self.peek()
        if tok[0] != "num":
            raise self.expected(f"{'an integer' if integer else 'a number'} for {what}")
        text = tok[1]
        value: float | int
        if _HEX.match(text):
            value = int(text, 16)
        elif integer:
            try:
                value = int(text)
            except ValueError:
                raise self.error(f"{what} expects an integer, got '{text}'", tok[2],
                                 found=text, expected="an integer") from None
        else:
            value = float(text)
        if integer and not _INT32_MIN <= value <= _INT32_MAX:
            raise self.error(f"{what}: {text} is outside the 32-bit integer range", tok[2],
                             found=text, expected="a 32-bit integer")
        if not integer:
            value = float(value) if abs(value) < 1e308 else float("inf")
            if not math.isfinite(value):
                raise self.error(f"{what}: {text} is too large for a float", tok[2],
                                 found=text, expected="a finite number")
        self.next()
        return value

    def numbers(self, width: int, integer: bool, what: str, ftype: str) -> list:
        start = self.peek()[2]
        out = []
        for _ in range(width):
            if self.peek()[0] != "num":
                if out:
                    kind = "integers" if integer else "floats"
                    raise self.error(f"{what} expects {width} {kind}, got {len(out)}", start,
                                     found=describe_token(self.peek()), expected=f"{width} numbers")
                raise self.expected(f"{ftype} value for {what}")
            out.append(self.number(integer, what))
        return out

    def mf_numbers(self, width: int, integer: bool, what: str, ftype: str) -> np.ndarray:
        tok = self.peek()
        dtype = np.int64 if integer else np.float64
        if not (tok[0] == "punct" and tok[1] == "["):
            if tok[0] != "num":
                raise self.expected(f"'[' or a {ftype} value for {what}")
            arr = np.asarray(self.numbers(width, integer, what, ftype), dtype=dtype)
            return arr if width == 1 else arr.reshape(1, width)
        self.next()
        open_pos = tok[2]
        end = self.text.find("]", self.pos)
        if end >= 0 and "#" in self.text[self.pos:end]:
            # A comment may hold ']': find the real end stepping over comments.
            end = _ARRAY_BODY.match(self.text, self.pos).end()
        if 0 <= end < len(self.text) and self.text[end] == "]":
            body = self.text[self.pos:end]
            if "#" in body:
                body = _COMMENT.sub(" ", body)
            if _numeric_only(body):
                flat = body.replace(",", " ")
                try:
                    # fromstring stops with ValueError at the first bad number; an
                    # empty body would give one bogus value, so it is handled apart.
                    arr = np.fromstring(flat, dtype=dtype, sep=" ") if flat.strip() else np.zeros(0, dtype)
                except (ValueError, OverflowError):
                    arr = None
                if arr is not None and arr.size and (
                        (integer and (arr.min() < _INT32_MIN or arr.max() > _INT32_MAX))
                        or (not integer and not np.isfinite(arr).all())):
                    arr = None  # the slow path says which number is out of range
                if arr is not None and arr.size % width == 0:
                    self.pos = end + 1
                    self._tok = None
                    return arr if width == 1 else arr.reshape(-1, width)
        # Slow path: hex numbers, a bad token, or a count that does not divide.
        values: list = []
        while True:
            t = self.peek()
            if t[0] == "punct" and t[1] == "]":
                self.next()
                break
            if t[0] != "num":
                raise self.expected(f"a number or ']' in {what} (opened at line {self.where(open_pos)[0]})")
            values.append(self.number(integer, what))
        if len(values) % width:
            kind = "integers" if integer else "floats"
            raise self.error(f"{what} expects a multiple of {width} {kind}, got {len(values)}",
                             open_pos, found=str(len(values)), expected=f"a multiple of {width}")
        arr = np.asarray(values, dtype=dtype)
        return arr if width == 1 else arr.reshape(-1, width)

    def image(self, what: str) -> list[int]:
        w, h, c = (int(v) for v in self.numbers(3, True, what, "SFImage"))
        if w < 0 or h < 0 or not 0 <= c <= 4:
            raise self.error(f"{what}: bad SFImage size {w} {h} {c}", self.pos)
        return [w, h, c] + [int(v) for v in self.numbers(w * h, True, what, "SFImage")] if w * h else [w, h, c]

    def guess_value(self, what: str) -> Any:
        """Parse a value of unknown type (a field of an unknown node type)."""
        tok = self.peek()
        kind, text = tok[0], tok[1]
        if kind == "punct" and text == "[":
            # Look at the first element to decide.
            save_pos, save_tok = self.pos, self._tok
            self.next()
            first = self.peek()
            self.pos, self._tok = save_pos, save_tok
            if first[0] == "num":
                return self.mf_numbers(1, False, what, "MFFloat")
            if first[0] == "str":
                return self.mf(self.sf_string, what)
            if first[0] == "id" and first[1] in ("TRUE", "FALSE"):
                return self.mf(self.sf_bool, what)
            if first[0] == "punct" and first[1] == "]":
                self.next()
                self.next()
                return []
            return self.mf_nodes(what)
        if kind == "num":
            values = []
            while self.peek()[0] == "num":
                values.append(self.number(False, what))
            return values[0] if len(values) == 1 else tuple(values)
        if kind == "str":
            return self.sf_string(what)
        if kind == "id" and text in ("TRUE", "FALSE"):
            return self.sf_bool(what)
        if kind == "id":
            return self.sf_node(what)
        raise self.expected(f"a value for {what}")
