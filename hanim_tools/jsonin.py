"""JSON in, bounded: every JSON the project reads (a peer's message, a NATS layout, a recording's layout,
a body or calibration file) goes through :func:`loads`.

Python's ``json`` reads a 401-digit integer as an int, which the first ``float()`` of it turns into an
OverflowError traceback, reads ``1e400`` as infinity, and nests as deep as the recursion limit, where a
RecursionError is raised instead of a parse error. Here an integer of more than :data:`MAX_DIGITS` digits,
a number beyond any float, a nesting deeper than the recursion limit, and a constant such as ``NaN`` or
``Infinity`` (not JSON) are the same
:class:`json.JSONDecodeError` as any other malformed text, which every reader already turns into one line.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["loads", "MAX_DIGITS"]

MAX_DIGITS = 30


def _int(text: str) -> int:
    if len(text) - text.startswith("-") > MAX_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits")
    return int(text)


def _float(text: str) -> float:
    v = float(text)
    if v in (float("inf"), float("-inf")):
        raise ValueError(f"{text[:20]} is beyond any float")
    return v


def _constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def loads(text: str | bytes | bytearray) -> Any:
    """``json.loads`` with the bounds of the module docstring; :class:`json.JSONDecodeError` on any fault."""
    try:
        return json.loads(text, parse_int=_int, parse_float=_float, parse_constant=_constant)
    except json.JSONDecodeError:
        raise
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", text if isinstance(text, str) else "", 0) from None
    except ValueError as exc:  # from parse_int / parse_constant
        raise json.JSONDecodeError(str(exc), text if isinstance(text, str) else "", 0) from None
