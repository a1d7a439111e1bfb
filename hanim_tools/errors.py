"""One exception hierarchy for the whole toolkit.

Every error a user can provoke with bad input is a :class:`HanimError`; the
console scripts turn it into one line on stderr and exit status 2.
"""

from __future__ import annotations

__all__ = [
    "HanimError",
    "VRMLSyntaxError",
    "X3DInputError",
    "HumanoidError",
    "RebaseError",
    "CalibrationError",
    "ProtocolError",
]


class HanimError(Exception):
    """Base class of every error raised on purpose by hanim-tools."""


class VRMLSyntaxError(HanimError):
    """A VRML97 file that does not follow the classic-encoding grammar.

    Carries the file name, the 1-based line and column, what was found and
    what was expected, and formats them as ``file:line:col: message``.
    """

    def __init__(
        self,
        message: str,
        *,
        filename: str = "<string>",
        line: int = 0,
        column: int = 0,
        found: str | None = None,
        expected: str | None = None,
    ) -> None:
        self.message = message
        self.filename = filename
        self.line = line
        self.column = column
        self.found = found
        self.expected = expected
        super().__init__(f"{filename}:{line}:{column}: {message}")


class X3DInputError(HanimError):
    """An X3D XML file that cannot be read as an H-Anim humanoid."""


class HumanoidError(HanimError):
    """A scene that holds no usable H-Anim humanoid, or one that is inconsistent."""


class RebaseError(HanimError):
    """Options or a rig file that the rebase step cannot apply."""


class CalibrationError(HanimError):
    """A calibration file or recording that cannot be used."""


class ProtocolError(HanimError):
    """A MUTUP message that breaks the protocol."""
