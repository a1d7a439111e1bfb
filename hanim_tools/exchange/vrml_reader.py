"""VRML97 classic-encoding parser (ISO/IEC 14772-1:1997, clauses 4 and 5).

Text in, scene graph out: :func:`parse` takes a ``str`` (the caller decodes
and, for ``.wrl.gz``, decompresses) and returns a :class:`Scene`. Nothing
here opens files.

What is covered: the ``#VRML V2.0 utf8`` header (and ``#X3D V3.x utf8`` with
its PROFILE/COMPONENT/META/UNIT statements), comments anywhere, CR/LF/CRLF,
commas as white space, strings over several lines with ``\\"`` and ``\\\\``
escapes, every number form (``.5``, ``-1e-3``, ``+2``, ``0x1F``), SF and MF
fields (an MF value may be written as a single SF value without brackets),
TRUE/FALSE/NULL, DEF/USE (a USEd node is the same Python object), PROTO
with field defaults and IS, EXTERNPROTO (interface only, never fetched),
ROUTE, Script nodes with their interface declarations, and node types the
parser does not know, kept as generic nodes whose field types are inferred.

Field types come from the built-in node table below (VRML97 plus the X3D
HAnim nodes), from PROTO/EXTERNPROTO interfaces, and from Script
declarations. Large numeric MF arrays (``point``, ``coordIndex``) are cut
out of the text and converted by numpy in one call; only when that fast
path fails does a token-by-token parse run, to say exactly where and why.
"""

from __future__ import annotations

import logging
import re

from hanim_tools.errors import VRMLSyntaxError
from hanim_tools.exchange.vrml_values import ValueParser, describe_token
from hanim_tools.scene import NODE_FIELDS, VALUE_WIDTH, FieldDecl, IsLink, Node, Proto, Route, Scene, field_type

__all__ = ["parse", "MAX_DEPTH"]

log = logging.getLogger(__name__)

_FIELD_TYPES = {p + t for p in ("SF", "MF") for t in (*VALUE_WIDTH, "Bool", "String", "Node")} | {"SFImage", "MFImage"}
_ACCESS = {
    "field": "field", "exposedField": "exposedField", "eventIn": "eventIn", "eventOut": "eventOut",
    # X3D names for the same access types, accepted in the classic encoding.
    "initializeOnly": "field", "inputOutput": "exposedField", "inputOnly": "eventIn", "outputOnly": "eventOut",
}
_KEYWORDS = {"DEF", "USE", "PROTO", "EXTERNPROTO", "ROUTE", "TO", "IS", "TRUE", "FALSE", "NULL",
             "PROFILE", "COMPONENT", "META", "UNIT", "IMPORT", "EXPORT", "AS"}


# --------------------------------------------------------------------------
# Lexer.

_SKIP = re.compile(r"(?:[ \t\r\n\f\v,]+|#[^\r\n]*)*")
_NUMBER = r"[+-]?(?:0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
_ID = r"[^\x00-\x20\x22\x23\x27\x2b\x2c\x2d\x2e\x30-\x39\x5b\x5c\x5d\x7b\x7d\x7f][^\x00-\x20\x22\x23\x27\x2c\x2e\x5b\x5c\x5d\x7b\x7d\x7f]*"
_TOKEN = re.compile(
    rf"(?P<num>{_NUMBER})|(?P<str>\"[^\"\\]*(?:\\.[^\"\\]*)*\")|(?P<punct>[{{}}\[\].])|(?P<id>{_ID})",
    re.DOTALL,
)



_HEADER = re.compile(r"#(VRML V2\.0|X3D V[34]\.\d+) utf8[^\r\n]*")
MAX_DEPTH = 100  # nested nodes; deeper is refused (real humanoids nest about 30 deep)




class _Parser(ValueParser):
    def __init__(self, text: str, filename: str) -> None:
        self.text = text
        self.filename = filename
        self.pos = 0
        self._tok: tuple | None = None
        self._newline: str | None = None
        self._cursor = (0, 1)
        self.protos: dict[str, Proto] = {}
        self.routes: list[Route] = []
        self.warnings: list[str] = []
        self.def_stack: list[dict[str, Node]] = [{}]
        self.proto_depth = 0
        self.proto_stack: list[Proto] = []  # the PROTOs whose bodies are being read
        self.meta: list[tuple[str, str]] = []  # X3D META statements
        self.open_nodes: list[str | None] = []  # the DEF names (or None) of the nodes being parsed
        self.x3d = False

    # -- positions and errors ------------------------------------------
    def where(self, pos: int) -> tuple[int, int]:
        """1-based (line, column) of a text offset.

        Lines end at LF, CRLF or a lone CR. Offsets are asked for mostly in
        increasing order, so lines are counted from the last answer with
        str.count (C speed) rather than by indexing every line of a large file.
        """
        text = self.text
        nl = self._newline
        if nl is None:
            nl = self._newline = "\n" if "\n" in text or "\r" not in text else "\r"
        last_pos, last_line = self._cursor
        if pos >= last_pos:
            line = last_line + text.count(nl, last_pos, pos)
        else:
            line = 1 + text.count(nl, 0, pos)
        self._cursor = (pos, line)
        start = text.rfind(nl, 0, pos) + 1
        return line, pos - start + 1

    def error(self, message: str, pos: int, *, found: str | None = None,
              expected: str | None = None) -> VRMLSyntaxError:
        line, col = self.where(pos)
        return VRMLSyntaxError(message, filename=self.filename, line=line, column=col,
                               found=found, expected=expected)

    def expected(self, what: str, tok: tuple | None = None) -> VRMLSyntaxError:
        tok = tok or self.peek()
        found = describe_token(tok)
        return self.error(f"expected {what}, found {found}", tok[2], found=found, expected=what)

    # -- tokens ----------------------------------------------------------
    def peek(self) -> tuple:
        if self._tok is None:
            pos = _SKIP.match(self.text, self.pos).end()
            if pos >= len(self.text):
                self._tok = ("eof", "", pos, pos)
            else:
                m = _TOKEN.match(self.text, pos)
                if m is None:
                    ch = self.text[pos]
                    if ch == '"':
                        raise self.error("unterminated string", pos, found='"', expected='closing "')
                    raise self.error(f"unexpected character {ch!r}", pos, found=repr(ch),
                                     expected="a token")
                self._tok = (m.lastgroup, m.group(), pos, m.end())
        return self._tok

    def next(self) -> tuple:
        tok = self.peek()
        self.pos = tok[3]
        self._tok = None
        return tok

    def accept(self, text: str) -> bool:
        tok = self.peek()
        if tok[1] == text and tok[0] in ("punct", "id"):
            self.next()
            return True
        return False

    def expect(self, text: str, what: str | None = None) -> tuple:
        tok = self.peek()
        if tok[1] != text or tok[0] not in ("punct", "id"):
            raise self.expected(what or f"'{text}'")
        return self.next()

    def ident(self, what: str) -> tuple:
        tok = self.peek()
        if tok[0] != "id" or tok[1] in _KEYWORDS:
            raise self.expected(what)
        return self.next()

    # -- statements ------------------------------------------------------
    def parse_scene(self) -> Scene:
        m = _HEADER.match(self.text)
        if m is None:
            first = self.text.split("\n", 1)[0].strip()[:40]
            if first.startswith("#VRML V1.0"):
                raise self.error("VRML 1.0 files are not supported (VRML97 needs '#VRML V2.0 utf8')",
                                 0, found=first, expected="#VRML V2.0 utf8")
            raise self.error(f"expected the header '#VRML V2.0 utf8', found '{first}'", 0,
                             found=first, expected="#VRML V2.0 utf8")
        header = m.group()
        self.x3d = header.startswith("#X3D")
        self.pos = m.end()
        nodes: list[Node] = []
        while True:
            tok = self.peek()
            if tok[0] == "eof":
                break
            node = self.statement()
            if node is not None:
                nodes.append(node)
        return Scene(header=header, nodes=nodes, protos=self.protos, routes=self.routes,
                     defs=self.def_stack[0], filename=self.filename, warnings=self.warnings, meta=self.meta)

    def statement(self) -> Node | None:
        tok = self.peek()
        if tok[0] == "id":
            word = tok[1]
            if word == "PROTO":
                self.proto()
                return None
            if word == "EXTERNPROTO":
                self.externproto()
                return None
            if word == "ROUTE":
                self.route()
                return None
            if word in ("PROFILE", "COMPONENT", "META", "UNIT", "IMPORT", "EXPORT"):
                self.x3d_statement(word)
                return None
        return self.node_statement()

    def x3d_statement(self, word: str) -> None:
        self.next()
        counts = {"PROFILE": 1, "COMPONENT": 1, "UNIT": 3}
        if word == "META":
            self.meta.append((self.value("SFString", "META name"), self.value("SFString", "META content")))
        elif word in counts:
            for _ in range(counts[word]):
                tok = self.next()
                if tok[0] == "eof":
                    raise self.expected(f"the arguments of {word}", tok)
                if word == "COMPONENT" and self.accept(":"):
                    self.next()
        else:  # IMPORT a.b AS c / EXPORT a AS b
            self.ident("a node name")
            if word == "IMPORT":
                self.expect(".")
                self.ident("a node name")
            if self.accept("AS"):
                self.ident("a name")

    def route(self) -> None:
        start = self.next()[2]
        a = self.ident("a node name after ROUTE")[1]
        self.expect(".", "'.' between node and field in ROUTE")
        b = self.ident("a field name")[1]
        self.expect("TO", "'TO' in ROUTE")
        c = self.ident("a node name after TO")[1]
        self.expect(".", "'.' between node and field in ROUTE")
        d = self.ident("a field name")[1]
        route = Route(a, b, c, d, self.where(start)[0])
        (self.proto_stack[-1].routes if self.proto_stack else self.routes).append(route)

    def interface(self, *, external: bool, script: bool = False) -> list[FieldDecl]:
        decls: list[FieldDecl] = []
        while not self.accept("]"):
            decls.append(self.declaration(external=external, script=script))
        return decls

    def declaration(self, *, external: bool, script: bool = False) -> FieldDecl:
        tok = self.peek()
        access = _ACCESS.get(tok[1]) if tok[0] == "id" else None
        if access is None:
            raise self.expected("an interface declaration (field, exposedField, eventIn, eventOut) or ']'")
        self.next()
        ttok = self.peek()
        if ttok[0] != "id" or ttok[1] not in _FIELD_TYPES:
            raise self.expected("a field type such as SFVec3f")
        self.next()
        name = self.ident("a field name")[1]
        decl = FieldDecl(access, ttok[1], name)
        if script and self.peek()[1] == "IS":
            self.next()
            decl.is_link = self.ident("an interface field name after IS")[1]
            return decl
        if access in ("field", "exposedField") and not external:
            decl.default = self.value(ttok[1], f"field '{name}'")
        return decl

    def proto(self) -> None:
        start = self.next()[2]
        name = self.ident("a PROTO name")[1]
        self.expect("[", "'[' opening the PROTO interface")
        decls = self.interface(external=False)
        proto = Proto(name, decls, line=self.where(start)[0])
        self.expect("{", "'{' opening the PROTO body")
        self.def_stack.append({})
        self.proto_depth += 1
        self.proto_stack.append(proto)
        self.protos[name] = proto  # a PROTO may instantiate itself only after it is declared
        try:
            body: list[Node] = []
            while not self.accept("}"):
                if self.peek()[0] == "eof":
                    raise self.expected("'}' closing the PROTO body")
                node = self.statement()
                if node is not None:
                    body.append(node)
        finally:
            self.def_stack.pop()
            self.proto_depth -= 1
            self.proto_stack.pop()
        proto.body = body

    def externproto(self) -> None:
        start = self.next()[2]
        name = self.ident("an EXTERNPROTO name")[1]
        self.expect("[", "'[' opening the EXTERNPROTO interface")
        decls = self.interface(external=True)
        urls = self.value("MFString", "EXTERNPROTO url")
        line = self.where(start)[0]
        self.protos[name] = Proto(name, decls, external=True, urls=list(urls), line=line)
        msg = (f"{self.filename}:{line}: EXTERNPROTO {name} is not fetched "
               f"({', '.join(urls) or 'no url'}); its instances are kept as generic nodes")
        self.warnings.append(msg)
        log.warning(msg)

    def node_statement(self) -> Node | None:
        tok = self.peek()
        if tok[0] == "id" and tok[1] == "DEF":
            self.next()
            name = self.ident("a node name after DEF")[1]
            return self.node(def_name=name)
        if tok[0] == "id" and tok[1] == "USE":
            self.next()
            ntok = self.ident("a node name after USE")
            scope = self.def_stack[-1]
            if ntok[1] in scope:
                if ntok[1] in self.open_defs:
                    raise self.error(f"USE {ntok[1]} inside the node it names (a cycle)", ntok[2],
                                     found=ntok[1], expected="a node whose DEF is complete")
                return scope[ntok[1]]
            raise self.error(f"USE of undefined node name '{ntok[1]}'", ntok[2],
                             found=ntok[1], expected="a name given earlier with DEF")
        if tok[0] == "id" and tok[1] == "NULL":
            raise self.expected("a node")
        return self.node()

    def node(self, def_name: str | None = None) -> Node:
        tok = self.peek()
        if tok[0] != "id" or tok[1] in _KEYWORDS:
            raise self.expected("a node type")
        self.next()
        line, col = self.where(tok[2])
        if len(self.open_nodes) >= MAX_DEPTH:
            raise self.error(f"nodes are nested too deeply (more than {MAX_DEPTH})", tok[2],
                             expected=f"at most {MAX_DEPTH} nested nodes")
        ntype = tok[1]
        proto = self.protos.get(ntype)
        node = Node(ntype, def_name=def_name, line=line, column=col, proto=proto)
        if def_name is not None:
            # Registered first, so that a USE in its own body is reported as the cycle it is.
            self.def_stack[-1][def_name] = node
        self.open_nodes.append(def_name)
        try:
            return self._node_body(node, ntype, proto, line)
        finally:
            self.open_nodes.pop()

    @property
    def open_defs(self) -> set[str]:
        return {n for n in self.open_nodes if n is not None}

    def _node_body(self, node: Node, ntype: str, proto, line: int) -> Node:
        self.expect("{", f"'{{' after node type '{ntype}'")
        while True:
            ftok = self.peek()
            if ftok[0] == "punct" and ftok[1] == "}":
                self.next()
                break
            if ftok[0] == "eof":
                raise self.expected(f"'}}' closing {ntype} (opened at line {line})")
            if ftok[0] == "id" and ftok[1] in ("PROTO", "EXTERNPROTO", "ROUTE"):
                self.statement()
                continue
            if ntype == "Script" and ftok[0] == "id" and ftok[1] in _ACCESS:
                node.interface.append(self.declaration(external=False, script=True))
                continue
            if ftok[0] != "id" or ftok[1] in _KEYWORDS:
                raise self.expected(f"a field name of {ntype} or '}}'")
            self.next()
            fname = ftok[1]
            if self.peek()[1] == "IS" and self.peek()[0] == "id":
                # IS may bind eventIns and eventOuts too, which the field table omits.
                self.next()
                if self.proto_depth == 0:
                    raise self.error("IS is only allowed inside a PROTO body", ftok[2])
                node.fields[fname] = IsLink(self.ident("an interface field name after IS")[1])
                continue
            ftype = self.node_field_type(node, fname)
            if (ftype is None and proto is None and ntype in NODE_FIELDS and ntype != "Script"
                    and not self.x3d):
                raise self.error(f"{ntype} has no field '{fname}'", ftok[2], found=fname,
                                 expected=f"a field of {ntype}")
            if ftype is None and proto is not None and not proto.external:
                raise self.error(f"PROTO {ntype} declares no field '{fname}'", ftok[2],
                                 found=fname, expected=f"a field of {ntype}")
            node.fields[fname] = self.value(ftype, f"field '{fname}' of {ntype}")
        return node

    def node_field_type(self, node: Node, name: str) -> str | None:
        if node.proto is not None:
            d = node.proto.decl(name)
            return d.type if d is not None else None
        t = field_type(node.type, name)
        if t is None and node.type == "Script":
            for d in node.interface:
                if d.name == name:
                    return d.type
        return t

    # -- values ----------------------------------------------------------


def parse(text: str, filename: str = "<string>") -> Scene:
    """Parse VRML97 classic-encoding ``text`` into a :class:`Scene`.

    Raises :class:`~hanim_tools.errors.VRMLSyntaxError` (with file, line,
    column, what was found and what was expected) on any syntax error.
    """
    if text.startswith("\ufeff"):
        text = text[1:]
    parser = _Parser(text, filename)
    try:
        return parser.parse_scene()
    except RecursionError:
        raise parser.error("nodes are nested too deeply to parse", parser.pos,
                           expected="fewer nested nodes") from None
