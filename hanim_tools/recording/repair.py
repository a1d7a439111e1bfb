"""A recording that ends early (a killed recorder, a full disk), rewritten as a complete MCAP file.

Such a file has no summary and its last chunk may be cut: the ``mcap`` package's default reader
refuses it (``RecordLengthLimitExceeded`` or an early end), though every complete chunk is there.
:func:`repair` reads it with the bounded reader (:mod:`.mcap_safe`), up to where it stops being
readable, and writes every message again, bytes and times as they were, with this project's own
writers, so any MCAP reader takes the result.
"""

from __future__ import annotations

from pathlib import Path

from hanim_tools import jsonin
from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.recording.mcap_io import (
    FRAMES_TOPIC,
    LAYOUT_TOPIC,
    RESETS_TOPIC,
    SENSOR_TOPIC,
    SENSORS_TOPIC,
    FrameRecorder,
    SensorRecorder,
)
from hanim_tools.recording.mcap_safe import Damage, messages

__all__ = ["repair"]


def repair(src: str | Path, dst: str | Path) -> tuple[int, str | None]:
    """Rewrite ``src`` into ``dst`` complete; (messages written, why the source stopped, or None)."""
    with files.open_binary(src, "recording") as f, files.atomic_writer(dst) as out:
        writer = None
        n, damage = 0, None
        for e in messages(f):
            if isinstance(e, Damage):
                damage = e.reason
                break
            if writer is None:
                if e.topic == SENSORS_TOPIC:
                    try:
                        setup = jsonin.loads(e.data)
                        writer = SensorRecorder(out, setup)
                    except (ValueError, TypeError, KeyError) as exc:
                        raise HanimError(f"{src}: its sensor set-up is not readable ({exc})") from None
                    n += 1
                    continue
                if e.topic != LAYOUT_TOPIC:
                    raise HanimError(f"{src}: not a hanim recording (it starts with {e.topic or 'no topic'!r}, not "
                                     f"{LAYOUT_TOPIC} or {SENSORS_TOPIC})")
                writer = FrameRecorder(out)
            if isinstance(writer, FrameRecorder):
                channel = {LAYOUT_TOPIC: writer.layout_channel, FRAMES_TOPIC: writer.frames_channel,
                           RESETS_TOPIC: writer.resets_channel}.get(e.topic)
                if channel is None:
                    continue
                writer.writer.add_message(channel, e.log_time, e.data, e.publish_time, n)
            else:
                if not e.topic.startswith(SENSOR_TOPIC) or not e.topic[len(SENSOR_TOPIC):].isdigit():
                    continue
                k = int(e.topic[len(SENSOR_TOPIC):])
                if k >= len(writer.channels):
                    continue
                writer.write(k, e.data, e.log_time)
            n += 1
        if writer is None:
            raise HanimError(f"{src}: no message could be read" + (f" ({damage})" if damage else ""))
        writer.finish()
    return n, damage
