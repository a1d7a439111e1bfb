"""BVH (Biovision Hierarchy) in: text to a skeleton and its channels, and the joints' world motion.

The grammar read is the one motion-capture software writes: ``HIERARCHY``, one ``ROOT`` (several are
refused), nested ``JOINT`` blocks each with an ``OFFSET`` and a ``CHANNELS`` list of any of the six
channels in any order (none to six; three rotations or six are the usual), ``End Site`` blocks with
their ``OFFSET``, then ``MOTION``, ``Frames: N``, ``Frame Time: S`` and one row of numbers per frame.
Whitespace is any (tabs, CRLF), a joint's name is the rest of its line (names with spaces are kept),
braces may share a line with what they open.

What the channels mean (the rule of MotionBuilder's and Blender's readers): a joint's rotation is the
product of its rotation channels in the order listed (``Zrotation Xrotation Yrotation`` is
``Rz · Rx · Ry``, degrees), applied in its parent's frame after its place; its place in the parent's
frame is its ``OFFSET``, or the position channels where it has them (they replace the offset; six-channel
files repeat the offset there). With every channel zero the skeleton stands in its rest pose, every
joint's frame the file's world frame (Y up, as BVH is written).

Limits, each refused with the file, the line and what is wrong: at most :data:`MAX_JOINTS` joints,
:data:`MAX_FRAMES` frames and :data:`MAX_VALUES` numbers in the MOTION (8 bytes each once read), so a
hostile file costs bounded memory; a frame whose count of numbers is not the channels' count, a MOTION
that ends before ``Frames`` says, NaN or infinity anywhere, an offset that is not three numbers.

Lengths are in the file's unit, which BVH does not name: :func:`guess_unit` states the rule used when
the caller does not say (:data:`UNITS`).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.skeleton import children_of, world_pose

__all__ = ["Bvh", "BvhError", "parse_bvh", "looks_like_bvh", "guess_unit", "UNITS", "MAX_JOINTS", "MAX_FRAMES",
           "MAX_VALUES"]

MAX_JOINTS = 10_000
MAX_FRAMES = 2_000_000  # over 5 hours at 100 Hz
MAX_VALUES = 60_000_000  # numbers in the MOTION: 480 MB as float64

# metres per file unit
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}

_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_OF = {c.lower(): c for c in _CHANNELS}
_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}


class BvhError(HanimError):
    """A BVH file that cannot be read, with its file name and line."""

    def __init__(self, message: str, *, filename: str = "<bvh>", line: int = 0) -> None:
        self.filename, self.line = filename, line
        super().__init__(f"{filename}:{line}: {message}" if line else f"{filename}: {message}")


@dataclass
class Bvh:
    """A BVH skeleton and its motion, in the file's own units.

    ``names`` and ``parents`` (parents first, -1 for the root); ``offsets`` (J, 3) each joint's place in
    its parent's frame at rest; ``channels`` each joint's channel names in the file's order; ``ends`` the
    offset (3,) of each joint's first End Site, where it has one; ``frame_time`` seconds; ``motion``
    (T, C) the frames' numbers, C the sum of the channel counts in hierarchy order; ``lines`` each
    joint's line in the file (for messages)."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    ends: dict[int, np.ndarray]
    frame_time: float
    motion: np.ndarray
    filename: str = "<bvh>"
    lines: list[int] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def rate(self) -> float:
        return 1.0 / self.frame_time

    def children(self) -> list[list[int]]:
        return children_of(self.parents)

    def local(self, a: int = 0, b: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``a`` to ``b``: each joint's rotation (T, J, 4, w x y z, its parent's frame) and place
        (T, J, 3, file units, its parent's frame)."""
        m = self.motion[a:b]
        T, J = m.shape[0], len(self.names)
        rot = np.tile(quat.identity(), (T, J, 1))
        place = np.broadcast_to(self.offsets, (T, J, 3)).copy()
        col = 0
        for k, chans in enumerate(self.channels):
            q = None
            for c in chans:
                v = m[:, col]
                col += 1
                axis = c[0]
                if c.endswith("position"):
                    place[:, k, "XYZ".index(axis)] = v
                else:
                    r = quat.from_axis_angle(np.broadcast_to(_AXES[axis], (T, 3)), np.radians(v))
                    q = r if q is None else quat.multiply(q, r)
            if q is not None:
                rot[:, k] = q
        return rot, place

    def world(self, a: int = 0, b: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``a`` to ``b``: each joint's world orientation (T, J, 4; its frame to the world) and
        world place (T, J, 3, file units)."""
        G, P = world_pose(*self.local(a, b), self.parents)
        return quat.normalize(G), P

    def rest_places(self) -> np.ndarray:
        """Each joint's world place (J, 3, file units) in the rest pose (every channel zero)."""
        out = np.zeros((len(self.names), 3))
        for k, p in enumerate(self.parents):
            out[k] = self.offsets[k] + (out[p] if p >= 0 else 0.0)
        return out


def looks_like_bvh(head: bytes) -> bool:
    """Whether a file's first bytes are a BVH file's (``HIERARCHY`` after any BOM and whitespace)."""
    text = head.lstrip(b"\xef\xbb\xbf").lstrip()
    return text[:9].upper() == b"HIERARCHY"


class _Lines:
    """The hierarchy's tokens with their line numbers; a joint's name is the rest of its line."""

    def __init__(self, text: str, filename: str) -> None:
        self.filename = filename
        self.items: list[tuple[int, list[str]]] = []
        for n, raw in enumerate(text.split("\n"), 1):
            # a brace is a token of its own, wherever it sits on the line
            words = raw.replace("{", " { ").replace("}", " } ").split()
            if words:
                self.items.append((n, words))
        self.i = 0  # line
        self.j = 0  # word in it

    def error(self, message: str, line: int | None = None) -> BvhError:
        return BvhError(message, filename=self.filename, line=self.line if line is None else line)

    @property
    def line(self) -> int:
        if self.i < len(self.items):
            return self.items[self.i][0]
        return self.items[-1][0] if self.items else 0

    def peek(self) -> str | None:
        if self.i >= len(self.items):
            return None
        return self.items[self.i][1][self.j]

    def take(self, what: str) -> str:
        word = self.peek()
        if word is None:
            raise self.error(f"the file ends where {what} was expected")
        self._advance()
        return word

    def _advance(self) -> None:
        self.j += 1
        if self.j >= len(self.items[self.i][1]):
            self.i, self.j = self.i + 1, 0

    def rest_of_line(self, what: str) -> str:
        """The words left on this line, up to a brace, joined by one space (a joint's name)."""
        if self.i >= len(self.items):
            raise self.error(f"the file ends where {what} was expected")
        n, words = self.items[self.i]
        taken = []
        while self.i < len(self.items) and self.items[self.i][0] == n and self.peek() not in ("{", "}"):
            taken.append(self.take(what))
        if not taken:
            raise self.error(f"{what} expected")
        return " ".join(taken)

    def expect(self, word: str) -> None:
        got = self.take(f"'{word}'")
        if got != word:
            raise self.error(f"'{word}' expected, got {got[:40]!r}")

    def numbers(self, count: int, what: str) -> np.ndarray:
        line = self.line
        vals = []
        for _ in range(count):
            w = self.take(what)
            try:
                v = float(w)
            except ValueError:
                raise self.error(f"{what} expects {count} numbers, got {w[:40]!r}", line) from None
            if not np.isfinite(v):
                raise self.error(f"{what} must be finite, got {w[:40]!r}", line)
            vals.append(v)
        return np.array(vals)


def _hierarchy(lines: _Lines):
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    ends: dict[int, np.ndarray] = {}
    where: list[int] = []
    lines.expect("HIERARCHY")
    word = lines.peek()
    if word is None or word.upper() != "ROOT":
        raise lines.error(f"'ROOT' expected, got {word!r}" if word else "the file ends where 'ROOT' was expected")
    # An explicit stack, not recursion: a deep hierarchy is a limit, never a RecursionError.
    stack: list[int] = []  # open joint blocks (-2 marks an End Site)
    while True:
        word = lines.peek()
        if word is None:
            if stack:
                raise lines.error("the HIERARCHY ends with a joint still open (a '}' is missing)")
            break
        up = word.upper()
        if up == "MOTION":
            if stack:
                raise lines.error("MOTION inside an open joint (a '}' is missing)")
            break
        if up in ("ROOT", "JOINT"):
            line = lines.line
            lines.take("ROOT or JOINT")
            if up == "ROOT" and (stack or names):
                raise lines.error("only one ROOT is read (a second skeleton, or ROOT inside a joint)", line)
            if up == "JOINT" and not stack:
                raise lines.error("JOINT outside any joint", line)
            if stack and stack[-1] == -2:
                raise lines.error("a joint inside an End Site", line)
            name = lines.rest_of_line("a joint name")
            if len(names) >= MAX_JOINTS:
                raise lines.error(f"more than {MAX_JOINTS} joints", line)
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            where.append(line)
            lines.expect("{")
            k = len(names) - 1
            stack.append(k)
            lines.expect("OFFSET")
            offsets.append(lines.numbers(3, f"the OFFSET of {name!r}"))
            channels.append(())
            if (lines.peek() or "").upper() == "CHANNELS":
                channels[k] = _channels(lines, name)
        elif up == "END":
            line = lines.line
            lines.take("End Site")
            if not stack or stack[-1] == -2:
                raise lines.error("End Site outside a joint", line)
            site = lines.take("'Site'")
            if site.upper() != "SITE":
                raise lines.error(f"'End Site' expected, got 'End {site[:40]}'", line)
            lines.expect("{")
            lines.expect("OFFSET")
            off = lines.numbers(3, "an End Site's OFFSET")
            ends.setdefault(stack[-1], off)
            stack.append(-2)
        elif word == "}":
            lines.take("'}'")
            if not stack:
                raise lines.error("'}' closes nothing")
            stack.pop()
        else:
            raise lines.error(f"JOINT, End Site, '}}' or MOTION expected, got {word[:40]!r}")
    if not names:
        raise lines.error("no joints")
    return names, parents, np.array(offsets), channels, ends, where


def _channels(lines: _Lines, name: str) -> tuple[str, ...]:
    """A joint's CHANNELS line: a count of 0 to 6 and that many known channel names, none twice."""
    cline = lines.line
    lines.take("CHANNELS")
    w = lines.take("the channel count")
    if not w.isdigit() or int(w) > 6:
        raise lines.error(f"the CHANNELS of {name!r}: a count of 0 to 6 expected, got {w[:40]!r}", cline)
    chans: list[str] = []
    for _ in range(int(w)):
        c = lines.take("a channel name")
        canon = _CHANNEL_OF.get(c.lower())
        if canon is None:
            raise lines.error(f"the CHANNELS of {name!r}: unknown channel {c[:40]!r} (expected "
                              f"{', '.join(_CHANNELS)}; {w} were announced)", cline)
        if canon in chans:
            raise lines.error(f"the CHANNELS of {name!r} list {canon} twice", cline)
        chans.append(canon)
    return tuple(chans)


_HEADER = re.compile(r"\s*frames\s*:\s*(\S+)\s*\n\s*frame\s+time\s*:\s*(\S+)[ \t]*\r?(?:\n|$)", re.IGNORECASE)


def parse_bvh(text: str, filename: str = "<bvh>", *, max_frames: int = MAX_FRAMES) -> Bvh:
    """A BVH file's text as a :class:`Bvh`; :class:`BvhError` (file and line) when it is not one."""
    text = text.lstrip("\ufeff").replace("\r\n", "\n").replace("\r", "\n")
    m = re.search(r"^[ \t]*MOTION[ \t]*$", text, re.IGNORECASE | re.MULTILINE)
    head = text if m is None else text[:m.start()]
    lines = _Lines(head, filename)
    # the hierarchy first: its own faults are reported at their line, a missing MOTION after them
    names, parents, offsets, channels, ends, where = _hierarchy(lines)
    if m is None:
        raise BvhError("no MOTION section (it must stand on a line of its own)", filename=filename, line=lines.line)
    motion_line = head.count("\n") + 1
    rest = text[m.end():]
    h = _HEADER.match(rest)
    if h is None:
        raise BvhError("MOTION must be followed by 'Frames: N' and 'Frame Time: SECONDS' lines", filename=filename,
                       line=motion_line + 1)
    try:
        n = int(h.group(1))
    except ValueError:
        raise BvhError(f"'Frames:' expects a whole number, got {h.group(1)[:40]!r}", filename=filename,
                       line=motion_line + 1) from None
    try:
        frame_time = float(h.group(2))
    except ValueError:
        frame_time = float("nan")
    if n < 0:
        raise BvhError(f"'Frames:' must not be negative, got {n}", filename=filename, line=motion_line + 1)
    if n > max_frames:
        raise BvhError(f"{n} frames: more than the {max_frames} read", filename=filename, line=motion_line + 1)
    if not np.isfinite(frame_time) or frame_time <= 0 or frame_time > 3600:
        if n <= 1 and np.isfinite(frame_time) and frame_time == 0:
            frame_time = 1.0 / 30.0  # a single pose: a time step is never used
        else:
            raise BvhError(f"'Frame Time:' must be a positive number of seconds, got {h.group(2)[:40]!r}",
                           filename=filename, line=motion_line + 2)
    C = sum(len(c) for c in channels)
    if n * C > MAX_VALUES:
        raise BvhError(f"{n} frames of {C} channels: more than the {MAX_VALUES} numbers read", filename=filename,
                       line=motion_line + 1)
    data_line = motion_line + rest[:h.end()].count("\n")
    data = rest[h.end():]
    values = _numbers(data)
    if values is None or len(values) != n * C or (n and C == 0):
        _locate(data, n, C, filename, data_line)
        raise BvhError(f"the MOTION holds {0 if values is None else len(values)} numbers where {n} frames of {C} "
                       f"channels need {n * C}", filename=filename, line=data_line)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise BvhError(f"frame {bad // C + 1}: channel {bad % C + 1} is not a finite number", filename=filename,
                       line=_row_line(data, bad // C, data_line))
    return Bvh(names, parents, offsets, channels, ends, frame_time, values.reshape(n, C), filename, where)


def _numbers(data: str) -> np.ndarray | None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(data, dtype=float, sep=" ") if data.strip() else np.zeros(0)
        except (ValueError, DeprecationWarning):
            return None


def _row_line(data: str, row: int, first: int) -> int:
    k = 0
    for n, raw in enumerate(data.split("\n")):
        if raw.strip():
            if k == row:
                return first + n
            k += 1
    return first


def _locate(data: str, n: int, C: int, filename: str, first: int) -> None:
    """Raise the error of the first row that is not a frame of ``C`` numbers (or of the MOTION's end)."""
    rows = 0
    last = first
    for k, raw in enumerate(data.split("\n")):
        words = raw.split()
        if not words:
            continue
        last = first + k
        if rows >= n:
            raise BvhError(f"more frames than 'Frames: {n}' says", filename=filename, line=last)
        for w in words:
            try:
                float(w)
            except ValueError:
                raise BvhError(f"frame {rows + 1}: {w[:40]!r} is not a number", filename=filename, line=last) from None
        if len(words) != C:
            raise BvhError(f"frame {rows + 1} has {len(words)} numbers where the hierarchy's channels are {C}",
                           filename=filename, line=last)
        rows += 1
    if rows < n:
        raise BvhError(f"the MOTION ends after {rows} of the {n} frames 'Frames:' says (truncated)",
                       filename=filename, line=last)


def guess_unit(b: Bvh) -> str:
    """The unit of a BVH file's lengths by the rule: a person's two longest limbs from the root (a leg and
    the arm over the spine, together about 1.4 times the standing height) measure under 10 in metres,
    under 130 in inches, under 1,300 in centimetres, and more in millimetres. Files of other creatures
    or of children under a metre should say their unit (``--bvh-unit``)."""
    children = b.children()
    lengths = np.linalg.norm(b.offsets, axis=1)
    # the longest chain below each child of the root, summed over the two longest
    def longest(k: int) -> float:
        best, stack = 0.0, [(k, lengths[k])]
        while stack:
            j, d = stack.pop()
            best = max(best, d)
            stack.extend((c, d + lengths[c]) for c in children[j])
        return best

    root = 0
    while len(children[root]) == 1:  # a node above the hips (joint_Root)
        root = children[root][0]
    chains = sorted((longest(c) for c in children[root]), reverse=True)
    span = sum(chains[:2])
    if span < 10:
        return "m"
    if span < 130:
        return "in"
    if span < 1300:
        return "cm"
    return "mm"
