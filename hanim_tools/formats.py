"""The one kind of format table: readers told by content, writers chosen by extension.

There are two registries of it: scenes (:data:`hanim_tools.files.SCENES`: VRML97 and X3D's three
encodings in, X3D's three and USD out) and motion (:data:`hanim_tools.recording.load.MOTION`: BVH,
recordings, IMU logs and ground truth in; BVH, X3D, USD and glTF out). Every entry has the same
names: a :class:`Reader` has ``name``, ``sniff(path, head)`` and ``read``; a :class:`Writer` has
``name``, ``extensions`` and ``write``. What ``read`` and ``write`` take is the registry's (each says).
Readers are tried in order, so the last may take anything (a raw byte stream has no signature).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import PurePath
from typing import Callable

from hanim_tools.errors import HanimError

__all__ = ["Reader", "Writer", "Registry"]


@dataclass(frozen=True)
class Reader:
    name: str  # as messages and help name it
    sniff: Callable[[str, object], bool]  # (path, the content's head) -> whether this reader takes it
    read: Callable  # the registry's reader
    finish: Callable | None = None  # a scene reader's second step: the humanoid found in the scene


@dataclass(frozen=True)
class Writer:
    name: str
    extensions: tuple[str, ...]  # lower case, with the dot
    write: Callable  # the registry's writer


class Registry:
    """Readers in the order they are tried, writers by extension."""

    def __init__(self, what: str, readers: list[Reader], writers: list[Writer]) -> None:
        self.what = what
        self.readers = tuple(readers)
        self.writers = tuple(writers)
        self._by_ext = {ext: w for w in writers for ext in w.extensions}

    def reader(self, path: str, head) -> Reader | None:
        """The first reader that takes this content (None: none does)."""
        return next((r for r in self.readers if r.sniff(path, head)), None)

    def reader_named(self, name: str) -> Reader:
        return next(r for r in self.readers if r.name == name)

    @property
    def extensions(self) -> list[str]:
        return sorted(self._by_ext)

    def writer(self, path: str) -> Writer:
        """The writer of ``path``'s extension, or a one-line error naming the ones there are."""
        w = self._by_ext.get(PurePath(path).suffix.lower())
        if w is None:
            raise HanimError(f"{path}: unknown {self.what} format {PurePath(path).suffix or '(no extension)'!r}; "
                             f"expected one of {', '.join(self.extensions)}")
        return w
