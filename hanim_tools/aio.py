"""asyncio helpers every layer may use (the packages, the adapters, the console scripts)."""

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
