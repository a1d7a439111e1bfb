"""Fixed, deterministic number formatting for the writers, vectorized.

Every float is written with at most :data:`DECIMALS` decimals, trailing
zeros trimmed, no exponent and never ``-0``: the same input always gives
the same bytes, which is what makes golden-file tests meaningful, and nine
decimals keep a metre-scale coordinate within 5e-10 m of its value.

Formatting a million vertices one ``'%g' % x`` at a time costs seconds, so
the digits are computed with numpy integer arithmetic (three at a time,
through a 1000-entry table) into one character matrix, and a mask picks the
characters that are written. Long arrays go through in blocks of :data:`BLOCK` values, so the
work arrays stay a few megabytes whatever the input (a 3-million-point mesh would otherwise need
hundreds of megabytes of temporaries); the text is the same.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DECIMALS", "format_floats", "format_ints", "format_float"]

DECIMALS = 9
BLOCK = 1 << 16  # values formatted at once
_LIMIT = 9.0e9  # |x| * 10**DECIMALS must fit in an int64
# The ASCII digits of 0000..9999, four bytes each, as one uint32 per entry: a
# table lookup writes four digits at once.
_QUADS = np.frombuffer(b"".join(b"%04d" % i for i in range(10000)), dtype=np.uint32)


def _digit_block(values: np.ndarray, width: int) -> np.ndarray:
    """(N, width) uint8 ASCII digits of non-negative ``values``, zero padded.

    ``width`` is rounded up to whole groups of four digits internally and the
    leading groups cut off.
    """
    groups = -(-width // 4)
    out = np.empty((values.size, groups), dtype=np.uint32)
    tmp = values.astype(np.int64, copy=True)
    for g in range(groups - 1, -1, -1):
        if g:
            tmp, rem = np.divmod(tmp, 10000)
        else:
            rem = tmp
        np.take(_QUADS, rem, out=out[:, g])
    return out.view(np.uint8).reshape(values.size, groups * 4)[:, groups * 4 - width:]


def _put_digits(out: np.ndarray, values: np.ndarray) -> None:
    """Write the zero-padded digits of non-negative ``values`` into ``out`` (N, width)."""
    out[...] = _digit_block(values, out.shape[1])


def _count_digits(values: np.ndarray) -> np.ndarray:
    n = np.ones(values.size, dtype=np.int8)
    bound = 10
    top = int(values.max()) if values.size else 0
    while bound <= top:
        n += values >= bound
        bound *= 10
    return n


def _finish(chars: np.ndarray, keep: np.ndarray, sep: str, group: int, col: int) -> str:
    """Fill the separator columns from ``col`` on and join the kept characters."""
    n = chars.shape[0]
    sb = sep.encode()
    chars[:, col:col + len(sb)] = np.frombuffer(sb, dtype=np.uint8)
    keep[:, col:col + len(sb)] = True
    if group > 1:
        ends = np.arange(n) % group == group - 1
        chars[ends, col] = ord(",")
        chars[ends, col + 1] = ord(" ")
        keep[ends, col:] = False
        keep[ends, col:col + 2] = True
    keep[-1, col:] = False
    return chars[keep].tobytes().decode("ascii")


def _tail_width(sep: str, group: int) -> int:
    return max(len(sep), 2 if group > 1 else 0)


def _blocks(a: np.ndarray, fmt, sep: str, group: int) -> str | None:
    """``fmt`` over blocks of ``a`` (whole groups each), joined as one call would have; None if short."""
    if a.size <= BLOCK:
        return None
    step = BLOCK - BLOCK % group
    joint = ", " if group > 1 else sep
    return joint.join(fmt(a[k:k + step]) for k in range(0, a.size, step))


def format_ints(values, sep: str = " ") -> str:
    """Integers separated by ``sep``, e.g. a coordIndex."""
    a = np.asarray(values, dtype=np.int64).reshape(-1)
    if a.size == 0:
        return ""
    long = _blocks(a, lambda b: format_ints(b, sep), sep, 1)
    if long is not None:
        return long
    neg = a < 0
    mag = np.abs(a)
    nd = _count_digits(mag)
    width = int(nd.max())
    total = 1 + width + _tail_width(sep, 1)
    chars = np.zeros((a.size, total), dtype=np.uint8)
    keep = np.zeros((a.size, total), dtype=bool)
    chars[:, 0] = ord("-")
    keep[:, 0] = neg
    _put_digits(chars[:, 1:1 + width], mag)
    keep[:, 1:1 + width] = np.arange(width)[None, :] >= (width - nd)[:, None]
    return _finish(chars, keep, sep, 1, 1 + width)


def format_floats(values, sep: str = " ", group: int = 1) -> str:
    """Floats with at most :data:`DECIMALS` decimals, trailing zeros trimmed.

    ``group`` > 1 writes ``", "`` after every ``group`` values (MFVec3f
    readability); the result parses back to the same numbers either way.
    """
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size == 0:
        return ""
    long = _blocks(a, lambda b: format_floats(b, sep, group), sep, group)
    if long is not None:
        return long
    if not np.all(np.isfinite(a)):
        raise ValueError(f"cannot write the non-finite number {a[~np.isfinite(a)][0]}")
    if np.any(np.abs(a) >= _LIMIT):
        parts = [format_float(v) for v in a.tolist()]
        out = []
        for i, p in enumerate(parts):
            out.append(p)
            if i < len(parts) - 1:
                out.append(", " if group > 1 and i % group == group - 1 else sep)
        return "".join(out)
    scale = 10**DECIMALS
    scaled = np.rint(np.abs(a) * scale).astype(np.int64)
    neg = (a < 0) & (scaled != 0)
    ipart, fpart = np.divmod(scaled, scale)
    nd = _count_digits(ipart)
    width = int(nd.max())
    D = DECIMALS
    total = 1 + width + 1 + D + _tail_width(sep, group)
    chars = np.zeros((a.size, total), dtype=np.uint8)
    keep = np.zeros((a.size, total), dtype=bool)
    chars[:, 0] = ord("-")
    keep[:, 0] = neg
    _put_digits(chars[:, 1:1 + width], ipart)
    keep[:, 1:1 + width] = np.arange(width)[None, :] >= (width - nd)[:, None]
    f0 = 2 + width
    frac = chars[:, f0:f0 + D]
    _put_digits(frac, fpart)
    # Decimals kept: up to the last non-zero digit.
    nonzero = frac != 48
    last = np.where(nonzero.any(axis=1), D - np.argmax(nonzero[:, ::-1], axis=1), 0)
    keep[:, f0:f0 + D] = np.arange(D)[None, :] < last[:, None]
    chars[:, f0 - 1] = ord(".")
    keep[:, f0 - 1] = last > 0
    return _finish(chars, keep, sep, group, f0 + D)


def format_float(value: float) -> str:
    """One float in the same form as :func:`format_floats`."""
    v = float(value)
    if abs(v) < _LIMIT:
        return format_floats([v])
    return f"{v:.{DECIMALS}g}"
