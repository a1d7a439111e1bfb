"""Live inputs and outputs beside MUTUP: one adapter module each (VMC out, SlimeVR trackers in, NATS).

Each adapter keeps a sans-I/O core (bytes in, values out, or the reverse) and leaves its
socket to the asyncio layer or the console script that uses it.
"""

from __future__ import annotations

# Its home is below every package (hanim_tools.aio); the adapters take it from here as before.
from hanim_tools.aio import cancel_and_wait

__all__ = ["cancel_and_wait"]
