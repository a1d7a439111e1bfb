"""Live inputs and outputs beside MUTUP: one adapter module each (VMC out, SlimeVR trackers in, NATS).

Each adapter keeps a sans-I/O core (bytes in, values out, or the reverse) and leaves its
socket to the asyncio layer or the console script that uses it.
"""

from __future__ import annotations

import asyncio

__all__ = ["cancel_and_wait"]


async def cancel_and_wait(*tasks) -> None:
    """Cancel tasks (None skipped) and wait until each has ended; a cancellation of the caller itself
    is passed on, not taken for one of theirs."""
    for t in tasks:
        if t is not None:
            t.cancel()
    for t in tasks:
        if t is not None:
            try:
                await t
            except asyncio.CancelledError:
                if asyncio.current_task().cancelling():
                    raise
