"""Long motions into a USD crate (``.usdc``) file without holding their samples in usd-core.

usd-core keeps every time sample of a layer in memory (an hour's rotations and root translations of
a 15-joint skeleton are about 260 MB in its maps), and its crate writer adds as much again while it
saves. So a motion is written in two steps: usd-core writes the stage with two placeholder samples
on each animated attribute, and :func:`splice_samples` copies that file, streaming the real samples
into it. The crate format (OpenUSD's ``crateFile.cpp``; versions 0.7 to 0.14 are handled, usd-core
writes 0.8 by default):

- an 88-byte bootstrap (``PXR-USDC``, the version's three bytes, the table of contents' offset), the
  values, then the structural sections (TOKENS, STRINGS, FIELDS, FIELDSETS, PATHS, SPECS) and the
  table of contents (a count, then a 16-byte name, a start and a size per section);
- a value is referred to by a 64-bit *rep*: bit 63 array, 62 inlined, 61 compressed, bits 48-55
  its type, bits 0-47 the offset of its data in the file;
- the FIELDS section: the field count, the fields' token indexes (integer-compressed, copied as
  they are here), then the reps, LZ4 compressed (one leading byte counting chunks, 0 for one);
- a time-samples value: a forward offset over its nested data (the times, a ``double`` vector: a
  count and the values), the times' rep, a forward offset over the nested sample values (each an
  array 8-byte aligned: a 64-bit count and the elements), then the sample count and their reps.

Only the FIELDS section changes (each placeholder's rep points to the new samples); the other
sections hold indexes, not offsets, and are copied byte for byte after the new values. Equal samples
share their data, as usd-core's writer shares equal arrays.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from typing import BinaryIO

import numpy as np

from hanim_tools.errors import HanimError

__all__ = ["QUATF", "VEC3F", "CrateError", "splice_samples"]

QUATF, VEC3F = 17, 24  # the crate's type numbers of GfQuatf and GfVec3f
_TIME_SAMPLES, _DOUBLE_VECTOR = 46, 48
_ARRAY, _INLINED = 1 << 63, 1 << 62
_PAYLOAD = (1 << 48) - 1
_BOOTSTRAP = 88
_LZ4_MAX_INPUT = 0x7E000000


class CrateError(HanimError):
    """A crate file this module cannot splice (not one usd-core wrote, or of a version it does not know)."""


def _type(rep: int) -> int:
    return (rep >> 48) & 0xFF


def _lz4_decompress(buf: bytes, size: int) -> bytes:
    import lz4.block  # a dependency of the recording half; only a motion's crate needs it here

    chunks = buf[0]
    if chunks == 0:
        return lz4.block.decompress(buf[1:], uncompressed_size=size)
    out, p = [], 1
    for _ in range(chunks):
        (n,) = struct.unpack_from("<i", buf, p)
        out.append(lz4.block.decompress(buf[p + 4:p + 4 + n], uncompressed_size=min(_LZ4_MAX_INPUT, size)))
        size -= len(out[-1])
        p += 4 + n
    return b"".join(out)


def _lz4_compress(data: bytes) -> bytes:
    import lz4.block  # as above

    if len(data) > _LZ4_MAX_INPUT:  # a field table of 2^28 fields: never a humanoid's
        raise CrateError("too many fields for one compressed chunk")
    return b"\0" + lz4.block.compress(data, store_size=False)


class _Sections:
    """The table of contents and the FIELDS section of a crate file's bytes."""

    def __init__(self, data: bytes) -> None:
        if len(data) < _BOOTSTRAP or data[:8] != b"PXR-USDC":
            raise CrateError("not a USD crate file")
        major, minor = data[8], data[9]
        if major != 0 or not 7 <= minor <= 14:
            raise CrateError(f"crate version {major}.{minor} (0.7 to 0.14 are spliced)")
        (toc,) = struct.unpack_from("<q", data, 16)
        (count,) = struct.unpack_from("<Q", data, toc)
        self.sections = []
        for k in range(count):
            name, start, size = struct.unpack_from("<16sqq", data, toc + 8 + 32 * k)
            self.sections.append((name.rstrip(b"\0").decode("ascii"), start, size))
        self.values_end = min(start for _, start, _ in self.sections)
        fields = next((s for s in self.sections if s[0] == "FIELDS"), None)
        if fields is None:
            raise CrateError("a crate file without fields")
        p = fields[1]
        (n,) = struct.unpack_from("<Q", data, p)
        (tokens_size,) = struct.unpack_from("<Q", data, p + 8)
        self.field_tokens = data[p + 8:p + 16 + tokens_size]  # the size and the compressed indexes
        (reps_size,) = struct.unpack_from("<Q", data, p + 16 + tokens_size)
        raw = _lz4_decompress(data[p + 24 + tokens_size:p + 24 + tokens_size + reps_size], 8 * n)
        self.reps = np.frombuffer(raw, "<u8", n).copy()

    def fields_section(self) -> bytes:
        packed = _lz4_compress(self.reps.astype("<u8").tobytes())
        return struct.pack("<Q", len(self.reps)) + self.field_tokens + struct.pack("<Q", len(packed)) + packed


def _sample_type(data: bytes, rep: int) -> int:
    """The element type of a time-samples value's first sample (its placeholder)."""
    p = rep & _PAYLOAD
    (jump,) = struct.unpack_from("<q", data, p)
    q = p + jump + 8
    (jump2,) = struct.unpack_from("<q", data, q)
    count, first = struct.unpack_from("<QQ", data, q + jump2)
    if not count or not first & _ARRAY:
        raise CrateError("a placeholder sample that is not an array")
    return _type(first)


class _Out:
    """The output stream and its position (the crate's offsets are from the file's start)."""

    def __init__(self, out: BinaryIO) -> None:
        self.out, self.pos, self.base = out, 0, out.tell()

    def write(self, b) -> None:
        self.out.write(b)
        self.pos += len(b) if isinstance(b, (bytes, bytearray)) else memoryview(b).nbytes

    def patch(self, at: int, b: bytes) -> None:
        """Overwrite bytes written before (at ``at``), then go on at the end."""
        self.out.seek(self.base + at)
        self.out.write(b)
        self.out.seek(self.base + self.pos)

    def align(self) -> None:
        if self.pos % 8:
            self.write(b"\0" * (8 - self.pos % 8))


class _Shared:
    """The samples written so far, by two 64-bit hashes of their bits: an equal sample shares the data
    of the first (as usd-core's writer shares equal arrays), for a few bytes per sample in memory."""

    def __init__(self, words: int) -> None:
        rng = np.random.default_rng(0x48414E)  # fixed multipliers: the same motion, the same file
        self.m1, self.m2 = (rng.integers(1, 1 << 62, size=words, dtype=np.uint64) * 2 + 1 for _ in range(2))
        self.h1 = np.zeros(0, np.uint64)  # sorted
        self.h2 = np.zeros(0, np.uint64)
        self.reps = np.zeros(0, np.uint64)

    def hashes(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = flat.view(np.uint32).astype(np.uint64)
        return (w * self.m1).sum(axis=1), (w * self.m2).sum(axis=1)  # modulo 2^64

    def find(self, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
        """Each sample's rep if one equal to it was written, else 0."""
        if not len(self.h1):
            return np.zeros(len(h1), np.uint64)
        pos = np.minimum(np.searchsorted(self.h1, h1), len(self.h1) - 1)
        hit = (self.h1[pos] == h1) & (self.h2[pos] == h2)
        return np.where(hit, self.reps[pos], np.uint64(0))

    def add(self, h1: np.ndarray, h2: np.ndarray, reps: np.ndarray) -> None:
        order = np.argsort(h1, kind="stable")
        at = np.searchsorted(self.h1, h1[order])
        self.h1 = np.insert(self.h1, at, h1[order])
        self.h2 = np.insert(self.h2, at, h2[order])
        self.reps = np.insert(self.reps, at, reps[order])


def _records(blocks: Iterable[np.ndarray], width: int, o: _Out) -> Iterator[np.ndarray]:
    """Write each block's samples ((n, joints, width) float32) as 8-aligned arrays, each sample equal to
    one before sharing its data; yield the samples' reps (their offsets)."""
    shared = None
    for block in blocks:
        block = np.ascontiguousarray(block, dtype="<f4")
        n, joints = block.shape[:2]
        flat = block.reshape(n, joints * width)
        if shared is None:
            shared = _Shared(joints * width)
        h1, h2 = shared.hashes(flat)
        _, first, inverse = np.unique(h1, return_index=True, return_inverse=True)
        if (h2 != h2[first[inverse]]).any():  # two samples of one first hash: both hashes, slower
            _, first, inverse = np.unique(np.stack([h1, h2], axis=1), axis=0, return_index=True,
                                          return_inverse=True)
        inverse = inverse.reshape(-1)
        reps = shared.find(h1[first], h2[first])  # per distinct sample of the block
        new = np.flatnonzero(reps == 0)
        new = new[np.argsort(first[new])]  # written in the order they come
        size = 8 + 4 * joints * width
        pad = -size % 8
        fields = [("n", "<u8"), ("v", "<f4", (joints * width,))] + ([("pad", f"V{pad}")] if pad else [])
        rec = np.zeros(len(new), dtype=fields)
        rec["n"] = joints
        rec["v"] = flat[first[new]]
        reps[new] = np.uint64(o.pos) + np.arange(len(new), dtype=np.uint64) * np.uint64(size + pad)
        o.write(rec.tobytes())
        shared.add(h1[first[new]], h2[first[new]], reps[new])
        yield reps[inverse]


def splice_samples(template: str | os.PathLike, out: BinaryIO, times: np.ndarray,
                   tracks: dict[int, Iterable[np.ndarray]]) -> None:
    """Copy the crate file ``template`` into ``out`` with the time samples of each attribute whose
    placeholder samples are of element type ``k`` (:data:`QUATF`, :data:`VEC3F`) replaced by
    ``tracks[k]``: blocks of (n, joints, 4 or 3) float32 values, one per time code of ``times``
    (increasing). Each such attribute's placeholder must be the only one of its type."""
    with open(template, "rb") as f:
        data = f.read()  # the stage without its motion: a few hundred KB
    s = _Sections(data)
    found: dict[int, int] = {}
    for i, rep in enumerate(s.reps.tolist()):
        if _type(rep) == _TIME_SAMPLES and not rep & _INLINED:
            kind = _sample_type(data, rep)
            if kind in tracks:
                if kind in found:
                    raise CrateError("two animated attributes of one type")
                found[kind] = i
    if set(found) != set(tracks):
        raise CrateError("the placeholder samples were not found")
    times = np.ascontiguousarray(times, dtype="<f8")
    o = _Out(out)
    o.write(memoryview(data)[:s.values_end])
    o.align()
    times_rep = None
    for kind, blocks in tracks.items():
        head = o.pos
        if times_rep is None:  # the times, once: every attribute shares them
            times_rep = (_DOUBLE_VECTOR << 48) | (o.pos + 8)
            o.write(struct.pack("<qQ", 8 + 8 + times.nbytes, len(times)))
            o.write(times.tobytes())
        else:
            o.write(struct.pack("<q", 8))
        o.write(struct.pack("<Q", times_rep))
        nested = o.pos
        o.write(struct.pack("<q", 0))  # the forward offset, known once the samples are written
        out_reps = list(_records(blocks, 4 if kind == QUATF else 3, o))
        reps = (np.concatenate(out_reps) if out_reps else np.zeros(0, np.uint64)) | np.uint64(_ARRAY | kind << 48)
        if len(reps) != len(times):  # the caller's mistake, not the file's: no fallback, half written
            raise ValueError(f"{len(reps)} samples for {len(times)} times")
        o.patch(nested, struct.pack("<q", o.pos - nested))
        o.write(struct.pack("<Q", len(reps)))
        o.write(reps.astype("<u8").tobytes())
        s.reps[found[kind]] = (_TIME_SAMPLES << 48) | head
    # The structural sections after the new values, FIELDS written anew, then the table of contents.
    toc = []
    for name, start, size in sorted(s.sections, key=lambda x: x[1]):
        body = s.fields_section() if name == "FIELDS" else data[start:start + size]
        toc.append((name, o.pos, len(body)))
        o.write(body)
    toc_at = o.pos
    o.write(struct.pack("<Q", len(toc)) + b"".join(struct.pack("<16sqq", n.encode("ascii"), a, b) for n, a, b in toc))
    o.patch(16, struct.pack("<q", toc_at))
