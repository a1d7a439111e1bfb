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

Limits hold across the whole embedding, not per file: a file is read once however many Inlines
name it (each Inline becomes a Group over the same nodes, as a USE would, so ten Inlines of a file
that holds ten more, six levels deep, are six files of content, not a million copies; the
humanoid's reader bounds the placements as it does for DEF/USE); the decompressed bytes of every
file read count against one limit (the main file's included), and so do the distinct shapes
(:data:`MAX_SHAPES`); only regular files are opened (a FIFO would wait for ever); and unless
``anywhere``, only files inside the model's folder (after symlinks: no ``../``, absolute paths or
``file:///`` outside it), with a warning for each url refused.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from urllib.parse import unquote, urlparse

from hanim_tools import scene
from hanim_tools.errors import HanimError

__all__ = ["embed", "MAX_DEPTH", "MAX_SHAPES"]

log = logging.getLogger(__name__)

MAX_DEPTH = 8  # Inlines inside inlined files, at most this deep
MAX_SHAPES = 200_000  # distinct Shape nodes in all the files an embedding reads
_SUFFIXES = (".wrl", ".wrl.gz", ".wrz", ".x3d", ".x3dv", ".x3dj", ".x3dz", ".x3dvz")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def shown(url: str) -> str:
    """A url as a log line may show it (escaped, cut)."""
    return ascii(url)[:80]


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
    def __init__(self, read_scene, budget: int, root: Path | None, used: int, shapes: int) -> None:
        self.read_scene = read_scene
        self.budget = budget  # decompressed bytes left for all the files still to be read
        self.root = root  # embed only files inside this folder (None: anywhere)
        self.left: dict[str, list[str]] = {}  # why an Inline stays -> "file:line" of each
        self.routes_left = 0
        self.embedded = 0
        self.used = used
        self.shapes = shapes
        self._files: dict[Path, list | None] = {}  # each file's root nodes, read once
        self._groups: dict[int, scene.Node | None] = {}
        self._uses: dict[Path, int] = {}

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
        cache = self._groups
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
        if self.root is not None and not path.is_relative_to(self.root):
            text = (f"{where}: Inline url {shown(urls[0])} reaches outside the model's folder ({path}); kept as "
                    "Inline (--inline embed-anywhere embeds it)")
            graph.warnings.append(text)
            log.warning(text)
            self.keep("reaching outside the model's folder", f"{where} ({path.name})")
            return None
        if not path.is_file():
            self.keep("naming something that is not a regular file", f"{where} ({path.name})")
            return None
        if path in chain:
            self.keep("that include themselves (a cycle)", f"{where} ({path.name})")
            return None
        if len(chain) > MAX_DEPTH:
            self.keep(f"nested deeper than {MAX_DEPTH}", f"{where} ({path.name})")
            return None
        if path not in self._files:
            self._files[path] = self._read(graph, path, where, chain)
        nodes = self._files[path]
        if nodes is None:
            return None
        self._uses[path] = uses = self._uses.get(path, 0) + 1
        if uses == 2:  # a second Inline of the file: its nodes are shared, so each needs a DEF name to be USEd
            stem = re.sub(r"\W", "_", path.name.split(".")[0]) or "inline"
            for k, n in enumerate(nodes):
                if not n.def_name:
                    n.def_name = f"{stem}_{k + 1}"
        group = scene.Node("Group", def_name=node.def_name, line=node.line, column=node.column)
        for k in ("bboxCenter", "bboxSize"):
            if k in node.fields:
                group.fields[k] = node.fields[k]
        group.fields["children"] = list(nodes)  # the same nodes for every Inline of the file: shared, as USE
        self.embedded += 1
        return group

    def _read(self, graph: scene.Scene, path: Path, where: str, chain: tuple[Path, ...]) -> list | None:
        """A file's root nodes, embedded in turn, within what is left of the embedding's limits."""
        if self.budget <= 0:
            self.keep("past the embedding's decompression limit", f"{where} ({path.name})")
            return None
        sizes: list[int] = []
        try:
            _, sub = self.read_scene(path, max_decompressed=self.budget, sizes=sizes)
        except HanimError as exc:
            self.keep("whose file cannot be read, or not within the embedding's limits", f"{where} ({exc})")
            return None
        self.budget -= sum(sizes)
        self.used += sum(sizes)
        shapes = sum(1 for n in sub.walk() if n.type == "Shape")
        if self.shapes + shapes > MAX_SHAPES:
            self.keep(f"past the embedding's {MAX_SHAPES:,} shapes", f"{where} ({path.name})")
            return None
        self.shapes += shapes
        self.walk(sub, path.parent, chain + (path,))
        self.merge(graph, sub)
        return list(sub.nodes)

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


def embed(graph: scene.Scene, path: Path, read_scene, *, max_decompressed: int, anywhere: bool = False,
          used: int = 0) -> int:
    """Put the content of local Inline files in place of the Inline nodes of ``graph`` (in place);
    ``path`` is the file it was read from (relative urls start from its folder), ``read_scene(path,
    max_decompressed=..., sizes=...)`` the function that reads a file into (format, scene) and
    appends the decompressed size it read to ``sizes``, as :func:`hanim_tools.files.read_scene`
    does (this module opens no path itself). ``max_decompressed`` bounds all the files read
    together, ``used`` of it taken by the main file; unless ``anywhere``, only files inside the
    model's folder are embedded. Returns how many Inlines were embedded."""
    path = Path(path).resolve()
    limit = max_decompressed
    shapes = sum(1 for n in graph.walk() if n.type == "Shape")
    e = _Embedder(read_scene, limit - used, None if anywhere else path.parent, used, shapes)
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
