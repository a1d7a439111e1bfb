"""The one place that turns paths into models and models into files.

Readers and writers are looked up in the scenes' registry, :data:`SCENES`
(:mod:`hanim_tools.formats`, the one kind of table motion's uses too): readers
by content (gzip, then X3D XML, JSON, ClassicVRML or VRML97, never trusting the
extension), writers by the output's extension.
:func:`read_humanoid` and :func:`write_humanoid` are what the commands call;
:func:`read_bytes`, :func:`read_text` and :func:`write_bytes` serve every
other path the package opens (calibrations, rigs, poses, motions, secrets).
Everything else in the package works on ``str``/``bytes``.

Writes are atomic: the data goes to a temporary file beside the target,
which is renamed over it only when complete, so a full disk or a killed run
never leaves a truncated output. Decompression is limited
(:data:`MAX_DECOMPRESSED`, ``HANIM_MAX_DECOMPRESSED`` to raise it) and
streamed, so a small hostile ``.wrl.gz`` cannot take the memory.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import secrets
import stat
import sys
import threading
import zlib
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from hanim_tools import jsonin
from hanim_tools.errors import HanimError
from hanim_tools.formats import Reader, Registry, Writer
from hanim_tools.exchange.classic_writer import xml_to_classic
from hanim_tools.exchange.inline import embed
from hanim_tools.exchange.json_reader import json_to_xml
from hanim_tools.exchange.json_writer import xml_to_json
from hanim_tools.exchange.vrml_reader import parse as parse_vrml
from hanim_tools.exchange.x3d_reader import humanoid_of_x3d, parse_x3d
from hanim_tools.exchange.x3d_writer import X3DOptions, to_x3d
from hanim_tools.humanoid.extract import from_scene

__all__ = [
    "read_bytes", "open_binary", "create_binary", "read_text", "decode", "read_humanoid", "read_scene", "write_bytes", "write_humanoid", "output_format",
    "SCENES", "MAX_DECOMPRESSED", "bundled_model", "atomic_writer",
    "display_name", "cancel_writes", "writes_cancelled", "read_config",
]

log = logging.getLogger(__name__)

MAX_DECOMPRESSED = int(os.environ.get("HANIM_MAX_DECOMPRESSED", 512 * 1024 * 1024))
_PACKAGE = Path(__file__).resolve().parent


def bundled_model() -> Path:
    """The bundled AndyLow.wrl, shipped as package data (so it works outside a checkout too)."""
    return _PACKAGE / "data" / "AndyLow.wrl"


def _gunzip(data: bytes, name: str, limit: int) -> bytes:
    """Decompress gzip data (several members allowed), refusing more than ``limit`` bytes of output."""
    out = bytearray()
    rest = data
    try:
        while rest:
            d = zlib.decompressobj(16 + zlib.MAX_WBITS)
            while rest:
                chunk = d.decompress(rest, 1 << 20)
                out += chunk
                if len(out) > limit:
                    raise HanimError(f"{name}: decompresses to more than {limit} bytes; refused (raise the "
                                     "limit with --max-decompressed or HANIM_MAX_DECOMPRESSED=bytes if the file "
                                     "is genuine)")
                rest = d.unconsumed_tail
                if d.eof:
                    break
            if not d.eof:
                raise HanimError(f"{name}: damaged gzip data: the stream ends early")
            rest = d.unused_data
            if rest[:2] != b"\x1f\x8b":
                break
    except zlib.error as exc:
        raise HanimError(f"{name}: damaged gzip data: {exc}") from exc
    return bytes(out)


def decode(data: bytes, name: str, limit: int | None = None) -> str:
    """Decompress (gzip, limited) and decode (UTF-8, else Latin-1 with a warning) file content."""
    if data[:2] == b"\x1f\x8b":
        data = _gunzip(data, name, MAX_DECOMPRESSED if limit is None else limit)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        log.warning("%s: not valid UTF-8 (byte %d); reading it as Latin-1", name, exc.start)
        return data.decode("latin-1")


def read_bytes(path: str | Path, what: str = "", limit: int | None = None) -> bytes:
    """A file's bytes ('-' is standard input); one clear error when it cannot be read. What is not a
    regular file (a pipe, a device such as /dev/zero) is read up to ``limit`` bytes (default
    MAX_DECOMPRESSED) and refused past it."""
    try:
        if str(path) == "-":
            return _read_bounded(sys.stdin.buffer, "<stdin>", limit)
        with open(path, "rb") as f:
            return _read_bounded(f, str(path), limit)
    except OSError as exc:
        raise HanimError(f"{path}: cannot read{' the ' + what if what else ''}: {exc.strerror or exc}") from exc


def _read_bounded(f: BinaryIO, name: str, limit: int | None) -> bytes:
    try:
        regular = stat.S_ISREG(os.fstat(f.fileno()).st_mode)
    except (OSError, ValueError, AttributeError):
        regular = False
    if regular:
        return f.read()
    limit = MAX_DECOMPRESSED if limit is None else limit
    chunks, n = [], 0
    while True:
        chunk = f.read(1 << 20)
        if not chunk:
            return b"".join(chunks)
        n += len(chunk)
        if n > limit:
            raise HanimError(f"{name}: not a regular file, and more than {limit} bytes; refused (raise the limit "
                             "with --max-decompressed or HANIM_MAX_DECOMPRESSED=bytes if the input is genuine)")
        chunks.append(chunk)


def open_binary(path: str | Path, what: str = "") -> BinaryIO:
    """A file opened for reading bytes; one clear error when it cannot be."""
    try:
        return open(path, "rb")
    except OSError as exc:
        raise HanimError(f"{path}: cannot read{' the ' + what if what else ''}: {exc.strerror}") from exc


def create_binary(path: str | Path, what: str = "") -> BinaryIO:
    """A new file written in place as it grows (a recording, readable up to its last complete chunk
    while it is written, unlike :func:`atomic_writer`'s); one clear error when it cannot be made."""
    try:
        return open(path, "wb")
    except OSError as exc:
        raise HanimError(f"{path}: cannot write{' the ' + what if what else ''}: {exc.strerror}") from exc


def read_text(path: str | Path, what: str = "", limit: int | None = None) -> str:
    """A file's text: read, decompressed (at most ``limit`` bytes, default MAX_DECOMPRESSED) and decoded."""
    return decode(read_bytes(path, what, limit), display_name(path), limit)


CONFIG_LIMIT = 16 * 1024 * 1024


def read_config(path: str | Path, what: str) -> str:
    """A settings file's text (a body, a calibration, a tracker table): a regular file of at most 16 MiB.
    A FIFO or a device is refused at once, in one line (one named by ``--body`` held hanim-serve for ever,
    waiting for a writer that never came)."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise HanimError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise HanimError(f"{path}: the {what} must be a regular file (this is a "
                         f"{'folder' if stat.S_ISDIR(st.st_mode) else 'FIFO, device or socket'})")
    if st.st_size > CONFIG_LIMIT:
        raise HanimError(f"{path}: the {what} is {st.st_size} bytes; at most {CONFIG_LIMIT} are read")
    return read_text(path, what, CONFIG_LIMIT)


def read_pose(path: str | Path) -> dict:
    """A pose file: JSON {joint name: [x, y, z, angle]} (SFRotation, radians), as hanim-rebase --pose reads."""
    try:
        data = jsonin.loads(read_text(path, "pose"))
    except ValueError as exc:
        raise HanimError(f"{path}: the pose is not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise HanimError(f"{path}: a pose is an object of joint names to [x, y, z, angle]")
    pose = {}
    for name, rot in data.items():
        if not (isinstance(rot, list) and len(rot) == 4 and all(isinstance(v, (int, float)) for v in rot)):
            raise HanimError(f"{path}: the rotation of {name} must be [x, y, z, angle], got {rot!r}")
        pose[name] = tuple(float(v) for v in rot)
    return pose


def shown_humanoid(path: str | Path | None = None) -> tuple[object, bool]:
    """The humanoid as the viewer shows it and VMC places its bones: X3D as it is, anything else (VRML97)
    rebased with the default options; ``None`` is the bundled Andy. Also whether it is the file as read."""
    from hanim_tools.humanoid.rebase import rebase

    h = read_humanoid(path or bundled_model())
    return (h, True) if h.source_format == "x3d" else (rebase(h), False)


def read_calibration(path: str | Path | None):
    """A sensors' calibration file (``None``: none given, the converters' nominal scale)."""
    if not path:
        return None
    from hanim_tools.marg.calibration import loads

    return loads(read_config(path, "calibration"), str(path))


def read_body(path: str | Path | None, height: float | None = None):
    """A body description file, its height replaced by ``height`` if given; without a file, Andy's ratios
    at ``height``; neither: ``None`` (the default body)."""
    from hanim_tools.motion.proportions import BodyDescription

    if path:
        desc = BodyDescription.loads(read_config(path, "body description"), str(path))
        return BodyDescription(height, desc.lengths) if height is not None else desc
    return BodyDescription(height) if height is not None else None


def display_name(path: str | Path) -> str:
    """A path as messages name it: its file name ('<stdin>' for '-')."""
    return "<stdin>" if str(path) == "-" else Path(path).name


def _parse_x3dj(text: str, name: str):
    return parse_x3d(json_to_xml(text, name).decode("utf-8"), name)


_SCENE_READERS = [  # read(text, name) -> Scene; finish(Scene) -> Humanoid; sniff on the text's head
    Reader("x3d", lambda path, head: head.startswith("<"), parse_x3d, humanoid_of_x3d),
    Reader("x3dj", lambda path, head: head.startswith("{"), _parse_x3dj, humanoid_of_x3d),
    Reader("x3dv", lambda path, head: head.startswith("#X3D"), parse_vrml, humanoid_of_x3d),
    Reader("vrml", lambda path, head: True, parse_vrml, from_scene),
]


def read_scene(path: str | Path, *, max_decompressed: int | None = None, sizes: list | None = None):
    """A scene file (VRML97, or X3D in any of its three encodings, by its content) as the generic
    scene graph, with the name of its format; ``sizes`` gets the length of the text read."""
    text = read_text(path, limit=max_decompressed)
    if sizes is not None:
        sizes.append(len(text))
    reader = SCENES.reader(str(path), text.lstrip("\ufeff \t\r\n")[:200])  # the last takes everything
    return reader.name, reader.read(text, display_name(path))


def read_humanoid(path: str | Path, *, max_decompressed: int | None = None, inline: str = "keep"):
    """Read a VRML97 (.wrl, .wrl.gz, .wrz) or X3D (XML, ClassicVRML or JSON) humanoid from a path,
    by its content. ``inline="embed"`` puts the content of local Inline files inside the model's
    folder in place of the Inline nodes first (:mod:`.inline`), so it is rebased with its segment;
    ``"embed-anywhere"`` also files outside it. The decompression limit holds for all files together."""
    sizes: list[int] = []
    fmt, graph = read_scene(path, max_decompressed=max_decompressed, sizes=sizes)
    if inline in ("embed", "embed-anywhere"):
        embed(graph, Path(path) if str(path) != "-" else Path.cwd() / "<stdin>", read_scene,
              max_decompressed=MAX_DECOMPRESSED if max_decompressed is None else max_decompressed,
              anywhere=inline == "embed-anywhere", used=sum(sizes))
    h = SCENES.reader_named(fmt).finish(graph)
    h.source_format = fmt
    return h


def _write_x3d(h, path: str, *, x3d_version: str = "4.0", script: bool = True, pose=None, **_) -> bytes:
    title = Path(path).name if path != "-" else f"{h.name}.x3d"
    if not pose:
        return to_x3d(h, X3DOptions(version=x3d_version, script=script, title=title))
    # --pose: each named joint's rotation set to it (it was silently ignored for X3D output)
    joints = {j.name: j for j in h.root.walk()}
    unknown = sorted(set(pose) - set(joints))
    if unknown:
        raise HanimError(f"the pose names joints the humanoid does not have: {', '.join(unknown[:5])}")
    kept = {n: joints[n].rotation for n in pose}
    try:
        for n, rot in pose.items():
            joints[n].rotation = tuple(float(v) for v in rot)
        return to_x3d(h, X3DOptions(version=x3d_version, script=script, title=title))
    finally:
        for n, rot in kept.items():
            joints[n].rotation = rot


def _write_x3dv(h, path: str, **options) -> bytes:
    return xml_to_classic(_write_x3d(h, path, **options))


def _write_x3dj(h, path: str, **options) -> bytes:
    return xml_to_json(_write_x3d(h, path, **options))


def _write_usd(h, path: str, *, pose=None, **_) -> bytes:
    # usd-core (pxr) takes 0.13 s to import (AMD EPYC, warm cache): only a USD output pays for it.
    from hanim_tools.exchange.usd_writer import to_usd

    return to_usd(h, Path(path).suffix.lower().lstrip(".") or "usda", pose=pose)


# The scenes' registry: readers by content (read_scene, read_humanoid), writers by extension
# (write(humanoid, path, **options) -> bytes). Motion's is hanim_tools.recording.load.MOTION.
SCENES = Registry("output", _SCENE_READERS, [
    Writer("x3d", (".x3d",), _write_x3d),
    Writer("x3dv", (".x3dv",), _write_x3dv),
    Writer("x3dj", (".x3dj",), _write_x3dj),
    Writer("usd", (".usda", ".usd", ".usdc"), _write_usd),
])


def output_format(path: str) -> str:
    """The format name ('x3d', 'usd') of an output path's extension; '-' is X3D on stdout."""
    return "x3d" if path == "-" else SCENES.writer(path).name


def write_humanoid(h, path: str, **options) -> None:
    """Write a humanoid with the writer its extension names ('-': X3D on stdout), atomically."""
    writer = SCENES.writer("stdout.x3d" if path == "-" else path)
    write_bytes(path, writer.write(h, path, **options))


_cancelled = threading.Event()


def cancel_writes() -> None:
    """From now on no :func:`atomic_writer` commits its file (it raises KeyboardInterrupt instead): the
    console scripts call it on Ctrl-C, so an interrupt that Python swallowed (one that lands in a weakref
    callback of an import is printed as "Exception ignored" and lost) still leaves no file behind."""
    _cancelled.set()


def writes_cancelled() -> bool:
    return _cancelled.is_set()


@contextlib.contextmanager
def atomic_writer(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file that becomes ``path`` only when the ``with`` block ends without an error.

    It is a temporary file beside the target, synced and renamed over it at
    the end (keeping the target's permissions); on any error it is removed and
    the target is untouched. Errors of the file system are one clear HanimError.
    A path that names no regular file (a FIFO, a device, a terminal) is written into directly, never
    replaced; a symlink to a file keeps the link and replaces the file it names.
    """
    target = Path(path)
    try:
        st = os.stat(target)  # through symlinks: what the path names
    except OSError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        if stat.S_ISDIR(st.st_mode):
            raise HanimError(f"{path}: is a folder; give a file name")
        # a FIFO, a device, a terminal: written into as it is (never replaced: renaming over /dev/full as root
        # once made it a regular file)
        if _cancelled.is_set():
            raise KeyboardInterrupt
        try:
            with open(target, "wb") as f:
                yield f
        except OSError as exc:
            raise HanimError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        return
    if target.is_symlink():
        target = Path(os.path.realpath(target))  # the link stays; the file it names is written
    # The name is chosen before the file exists, so that a Ctrl-C at any moment after it is made (inside
    # mkstemp, before its name came back, left a .part file once) is cleaned up by the finally below.
    tmp: str | None = str(target.parent / f".{target.name}.{secrets.token_hex(6)}.part")
    try:
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            tmp = None  # not made, or not ours: nothing to remove
            raise HanimError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        if _cancelled.is_set():
            raise KeyboardInterrupt
        if target.exists():
            os.chmod(tmp, target.stat().st_mode & 0o777)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
        tmp = None
    except OSError as exc:
        raise HanimError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def write_streamed(path: str | Path, write: Callable[[BinaryIO, Path | None], None]) -> None:
    """``write(file, scratch)`` makes the file at ``path`` ('-': standard output, held in memory until it is
    whole), atomically; ``scratch`` is a folder beside the target for its temporary parts (None for stdout)."""
    if str(path) == "-":
        buf = io.BytesIO()
        write(buf, None)
        write_bytes("-", buf.getvalue())
        return
    with atomic_writer(path) as fh:
        write(fh, Path(path).resolve().parent)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` ('-' is standard output), atomically (:func:`atomic_writer`)."""
    if str(path) == "-":
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    with atomic_writer(path) as f:
        f.write(data)
