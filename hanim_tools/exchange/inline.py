"""``--inline embed``: the content of local Inline files in place of the Inline nodes.

:func:`embed` walks a parsed scene and replaces every Inline whose url names a
local file (a relative path or ``file:``, in VRML97 ``.wrl``/``.wrl.gz``/``.wrz`` or
X3D ``.x3d``/``.x3dv``/``.x3dj``) by a Group (with the Inline's bounding box)
holding that file's root nodes, so a segment made of Inlines is rebased like any
other. Inlined files are read the way the main file is (decompression limited),
inside them again to :data:`MAX_DEPTH` levels; an Inline that would include a
file already being included (a cycle), one past the depth, one whose file is
missing or unreadable, and one with only remote urls stay Inline nodes, with one
warning per kind and a count. The inlined files' PROTOs join the scene's; their
ROUTEs are carried when the DEF names they use are not also the including
file's (each file has its own names); otherwise they are counted in the warning.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from urllib.parse import unquote, urlparse

from hanim_tools import scene
from hanim_tools.errors import HanimError

__all__ = ["embed", "MAX_DEPTH"]

log = logging.getLogger(__name__)

MAX_DEPTH = 8  # Inlines inside inlined files, at most this deep
_SUFFIXES = (".wrl", ".wrl.gz", ".wrz", ".x3d", ".x3dv", ".x3dj", ".x3dz", ".x3dvz")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def _local_path(url: str, base: Path) -> Path | None:
    """The local file a url names, relative to ``base``, or None for a remote url."""
    url = url.strip()
    if url.lower().startswith("file:"):
        return Path(unquote(urlparse(url).path))
    if _SCHEME.match(url) or url.startswith("//"):
        return None
    path = unquote(url.split("#", 1)[0].split("?", 1)[0])
    return (base / path) if path else None


class _Embedder:
    def __init__(self, read_scene, max_decompressed: int | None) -> None:
        self.read_scene = read_scene
        self.max_decompressed = max_decompressed
        self.left: dict[str, list[str]] = {}  # why an Inline stays -> "file:line" of each
        self.routes_left = 0
        self.embedded = 0

    def keep(self, why: str, where: str) -> None:
        self.left.setdefault(why, []).append(where)

    def walk(self, graph: scene.Scene, base: Path, chain: tuple[Path, ...]) -> None:
        seen: set[int] = set()
        stack = list(graph.nodes) + [n for p in graph.protos.values() for n in p.body]
        while stack:
            node = stack.pop()
            if id(node) in seen:
                continue
            seen.add(id(node))
            for key, value in node.fields.items():
                values = value if isinstance(value, list) else [value]
                for i, child in enumerate(values):
                    if not isinstance(child, scene.Node):
                        continue
                    if child.type == "Inline" and child.proto is None:
                        group = self.inline(graph, child, base, chain)
                        if group is not None:
                            if isinstance(value, list):
                                value[i] = group
                            else:
                                node.fields[key] = group
                            child = group
                    stack.append(child)
        graph.nodes[:] = [self.inline(graph, n, base, chain) or n if n.type == "Inline" else n for n in graph.nodes]

    def inline(self, graph: scene.Scene, node: scene.Node, base: Path, chain: tuple[Path, ...]) -> scene.Node | None:
        """The Group that replaces an Inline (made once per Inline node, so USEs share it), or None."""
        cache = self.__dict__.setdefault("_groups", {})
        if id(node) not in cache:  # once per Inline node, however often it is met or USEd
            cache[id(node)] = self._inline(graph, node, base, chain)
        return cache[id(node)]

    def _inline(self, graph: scene.Scene, node: scene.Node, base: Path, chain: tuple[Path, ...]) -> scene.Node | None:
        where = f"{graph.filename}:{node.line}"
        urls = [u for u in (node.get("url") or []) if isinstance(u, str)]
        paths = [p for p in (_local_path(u, base) for u in urls) if p is not None]
        if not paths:
            self.keep("with no local url", where)
            return None
        path = next((p for p in paths if p.exists()), None)
        if path is None:
            self.keep("whose file is missing", f"{where} ({paths[0].name})")
            return None
        path = path.resolve()
        if not path.name.lower().endswith(_SUFFIXES):
            self.keep("of a file that is not a scene (.wrl, .wrl.gz, .x3d, .x3dv, .x3dj)", f"{where} ({path.name})")
            return None
        if path in chain:
            self.keep("that include themselves (a cycle)", f"{where} ({path.name})")
            return None
        if len(chain) > MAX_DEPTH:
            self.keep(f"nested deeper than {MAX_DEPTH}", f"{where} ({path.name})")
            return None

        try:
            _, sub = self.read_scene(path, max_decompressed=self.max_decompressed)
        except HanimError as exc:
            self.keep("whose file cannot be read", f"{where} ({exc})")
            return None
        self.walk(sub, path.parent, chain + (path,))
        group = scene.Node("Group", def_name=node.def_name, line=node.line, column=node.column)
        for k in ("bboxCenter", "bboxSize"):
            if k in node.fields:
                group.fields[k] = node.fields[k]
        group.fields["children"] = list(sub.nodes)
        self.merge(graph, sub)
        self.embedded += 1
        return group

    def merge(self, graph: scene.Scene, sub: scene.Scene) -> None:
        """The inlined file's PROTOs and (where its names do not clash) ROUTEs join the scene's."""
        for name, proto in sub.protos.items():
            graph.protos.setdefault(name, proto)
        clash = set(sub.defs) & set(graph.defs)
        for r in sub.routes:
            if r.from_node in clash or r.to_node in clash:
                self.routes_left += 1
                continue
            graph.routes.append(r)
        for name, n in sub.defs.items():
            graph.defs.setdefault(name, n)
        graph.warnings.extend(sub.warnings)


def embed(graph: scene.Scene, path: Path, read_scene, *, max_decompressed: int | None = None) -> int:
    """Put the content of local Inline files in place of the Inline nodes of ``graph`` (in place);
    ``path`` is the file it was read from (relative urls start from its folder), ``read_scene(path,
    max_decompressed=...)`` the function that reads a file into (format, scene), as
    :func:`hanim_tools.files.read_scene` does (this module opens no path itself). Returns how many
    Inlines were embedded."""
    e = _Embedder(read_scene, max_decompressed)
    path = Path(path).resolve()
    e.walk(graph, path.parent, (path,))
    for why, where in e.left.items():
        text = f"{graph.filename}: {len(where)} Inline(s) {why} kept as Inline (the first: {where[0]})"
        graph.warnings.append(text)
        log.warning(text)
    if e.routes_left:
        text = (f"{graph.filename}: {e.routes_left} ROUTE(s) of inlined files not carried: their DEF names are "
                "also the including file's")
        graph.warnings.append(text)
        log.warning(text)
    return e.embedded
