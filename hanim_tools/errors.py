"""One exception hierarchy for the whole toolkit.

Every error a user can provoke with bad input is a :class:`HanimError`; the
console scripts turn it into one line on stderr and exit status 2.

The protocol errors follow h11's split: a :class:`LocalProtocolError` is our
own misuse of a state machine (a bug, or a caller asking for something the
state does not allow), a :class:`RemoteProtocolError` is the peer's fault and
is counted and survived by the servers. :class:`RefusedError` is a server's
deliberate refusal, with a machine-readable code.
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
    "LocalProtocolError",
    "RemoteProtocolError",
    "RefusedError",
    "REFUSAL_CODES",
    "FATAL_REFUSALS",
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
    """A MUTUP message or transition that breaks the protocol (docs/protocol.md).

    ``code`` is the refusal code sent to the peer (one of :data:`REFUSAL_CODES`).
    """

    def __init__(self, message: str, code: str = "protocol") -> None:
        super().__init__(message)
        self.code = code


class LocalProtocolError(ProtocolError):
    """We asked our own state machine for something its state does not allow."""


class RemoteProtocolError(ProtocolError):
    """The peer sent something the protocol does not allow; counted and survived by servers."""


# Codes of the ``error`` control message; the client acts on these, never on the text.
REFUSAL_CODES = ("busy", "auth", "version", "protocol", "timeout", "shutdown", "slow")
# Refusals that retrying will not fix.
FATAL_REFUSALS = frozenset({"auth", "version"})


class RefusedError(HanimError):
    """A server refused this client, with a code from :data:`REFUSAL_CODES` and its reason."""

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(f"the server refused us ({code}): {reason}")
        self.code = code
        self.reason = reason

    @property
    def fatal(self) -> bool:
        return self.code in FATAL_REFUSALS
