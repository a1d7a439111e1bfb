"""What the server's core (:mod:`.core`) returns for the asyncio layer to do, in order: one
:data:`Action` union, which the layer dispatches in one place (``MutupServer._run``).

A performer is its id (an int, byte 5 of a frame) everywhere inside the server; its name is for
what goes on the wire and in logs, through :class:`~.events.Roster`."""

from __future__ import annotations

from dataclasses import dataclass

from hanim_tools.mutup import events as E

__all__ = ["Action", "SendControl", "Refuse", "SendDatagram", "SendFrames", "Close", "Notify", "ForwardReset",
           "Assign"]


@dataclass(frozen=True)
class SendControl:
    """Write these bytes to the client's control link."""

    session: int
    data: bytes


@dataclass(frozen=True)
class Refuse:
    """A connection that was not admitted: write these bytes to it and close it."""

    session: int
    data: bytes


@dataclass(frozen=True)
class SendDatagram:
    """Send one datagram (a token) from the data socket to ``addr``."""

    addr: tuple
    data: bytes


@dataclass(frozen=True)
class SendFrames:
    """Send each frame to every address of ``targets`` (and to the multicast group, if any), and tell
    the listeners."""

    performer: int
    frames: tuple[bytes, ...]
    targets: tuple


@dataclass(frozen=True)
class Close:
    """Close the client's connection (after writing what came before)."""

    session: int
    reason: str


@dataclass(frozen=True)
class Notify:
    """Tell the listeners (a NATS publisher) of a reset taken or pending."""

    performer: int
    event: E.ResetNotice | E.ResetPending


@dataclass(frozen=True)
class ForwardReset:
    """This performer's resets are decided where its frames come from (an edge's origin): pass it on."""

    performer: int
    kind: str
    by: str


@dataclass(frozen=True)
class Assign:
    """Put a tracker on a joint (``joint`` empty: take it off), as the client ``session`` asked."""

    session: int
    tracker: str
    joint: str


Action = SendControl | Refuse | SendDatagram | SendFrames | Close | Notify | ForwardReset | Assign
