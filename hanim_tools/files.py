"""The one place that turns paths into models and models into files.

:func:`read_humanoid` sniffs the content (gzip, X3D XML, VRML97) rather than
trusting the extension; :func:`write_output` picks the writer from the output
extension. Everything else in the package works on ``str``/``bytes``.
"""

from __future__ import annotations

import gzip
import logging
import sys
import zlib
from pathlib import Path

from . import humanoid, vrml
from .errors import HanimError

__all__ = ["read_text", "read_humanoid", "write_output", "output_format", "OUTPUT_FORMATS"]

log = logging.getLogger(__name__)

OUTPUT_FORMATS = {".x3d": "x3d", ".usda": "usd", ".usd": "usd", ".usdc": "usd"}


def decode(data: bytes, name: str) -> str:
    """Decompress (gzip) and decode (UTF-8, else Latin-1 with a warning) file content."""
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise HanimError(f"{name}: damaged gzip data: {exc}") from exc
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        log.warning("%s: not valid UTF-8 (byte %d); reading it as Latin-1", name, exc.start)
        return data.decode("latin-1")


def read_text(path: str | Path) -> str:
    p = Path(path)
    try:
        data = sys.stdin.buffer.read() if str(path) == "-" else p.read_bytes()
    except OSError as exc:
        raise HanimError(f"{p}: cannot read: {exc.strerror}") from exc
    return decode(data, p.name)


def read_humanoid(path: str | Path) -> humanoid.Humanoid:
    """Read a VRML97 (.wrl, .wrl.gz, .wrz) or X3D XML humanoid from a path."""
    text = read_text(path)
    name = Path(path).name if str(path) != "-" else "<stdin>"
    head = text.lstrip("\ufeff \t\r\n")[:200]
    if head.startswith("<"):
        from . import x3d_reader

        return x3d_reader.read_x3d(text, name)
    scene = vrml.parse(text, name)
    return humanoid.from_scene(scene)


def output_format(path: str) -> str:
    """'x3d' or 'usd' from an output path's extension; '-' is X3D on stdout."""
    if path == "-":
        return "x3d"
    fmt = OUTPUT_FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        known = ", ".join(sorted(OUTPUT_FORMATS))
        raise HanimError(f"{path}: unknown output format {Path(path).suffix or '(no extension)'!r}; "
                         f"expected one of {known}")
    return fmt


def write_output(path: str, data: bytes) -> None:
    if path == "-":
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise HanimError(f"{path}: cannot write: {exc.strerror}") from exc
